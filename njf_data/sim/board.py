"""The AprilTag calibration board: its spec, its image, and its place in the scene.

The board is an OpenCV aruco `GridBoard` of AprilTag 36h11 tags (the paper calibrates with
3 cm AprilTags). Its object frame is OpenCV's (`board.getObjPoints()`): origin at the outer
top-left corner of tag 0, +x along the first row of tags, +y down the columns, and therefore
+z pointing *into* the board, away from anyone who can read it.

World frame. The world frame is the board's frame in its first calibration pose. In that
pose the board lies flat and face-up on the table, so OpenCV's board z points down; to keep
the world's z up (docs/conventions) the world frame is the board's object frame turned 180
degrees about its x axis:

    world_from_board_at_first_pose = WORLD_FROM_BOARD_FIRST_POSE = diag(1, -1, -1, 1)

i.e. same origin (tag 0's outer corner) and x axis, world y = -board y, world z = -board z
(up, out of the printed face). A calibration stage that solves poses in the board frame maps
them to the world with this fixed matrix; the spec carries it as `world_from_board_first_pose`.
"""

from __future__ import annotations

import cv2
import mujoco
import numpy as np

WORLD_FROM_BOARD_FIRST_POSE = np.diag([1.0, -1.0, -1.0, 1.0])

DEFAULT_BOARD_SPEC = {
    "kind": "aruco_grid",
    "dictionary": "DICT_APRILTAG_36h11",
    "rows": 7,
    "cols": 5,
    "tag_size_m": 0.03,
    "spacing_m": 0.006,
    "margin_m": 0.0075,  # white quiet zone printed around the grid
    "first_tag_id": 0,
    "legacy_pattern": False,  # only meaningful for ChArUco; kept for a uniform spec
    "world_from_board_first_pose": WORLD_FROM_BOARD_FIRST_POSE.tolist(),
}

CELLS_PER_TAG = 8  # AprilTag 36h11 in OpenCV: 6x6 data bits plus a one-cell black border
PIXELS_PER_CELL = 20  # texture resolution: 20 texels per tag cell is plenty for 640x480
BOARD_THICKNESS_M = 0.003


def scaled_board_spec(scale: float) -> dict:
    """The default board with tags, spacing and margin scaled (e.g. for a tiny robot)."""
    spec = dict(DEFAULT_BOARD_SPEC)
    for key in ("tag_size_m", "spacing_m", "margin_m"):
        spec[key] = round(DEFAULT_BOARD_SPEC[key] * scale, 5)
    return spec


def make_cv_board(spec: dict) -> cv2.aruco.GridBoard:
    """The OpenCV board object for a spec (for detection and object points)."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec["dictionary"]))
    count = spec["rows"] * spec["cols"]
    ids = np.arange(spec["first_tag_id"], spec["first_tag_id"] + count, dtype=np.int32)
    return cv2.aruco.GridBoard(
        (spec["cols"], spec["rows"]), spec["tag_size_m"], spec["spacing_m"], dictionary, ids
    )


def board_grid_size_m(spec: dict) -> tuple[float, float]:
    """(width along x, height along y) of the tag grid without its margin, metres."""
    width = spec["cols"] * spec["tag_size_m"] + (spec["cols"] - 1) * spec["spacing_m"]
    height = spec["rows"] * spec["tag_size_m"] + (spec["rows"] - 1) * spec["spacing_m"]
    return width, height


def board_image(spec: dict) -> tuple[np.ndarray, float]:
    """The printed board, margin included: (uint8 grey image (H, W), pixels per metre).

    Texel (row r, col c) covers board points x in [c, c+1]/ppm - margin,
    y in [r, r+1]/ppm - margin (board object frame).
    """
    pixels_per_m = CELLS_PER_TAG * PIXELS_PER_CELL / spec["tag_size_m"]
    width_m, height_m = board_grid_size_m(spec)
    grid_size = (round(width_m * pixels_per_m), round(height_m * pixels_per_m))
    # OpenCV wants exactly the board's aspect ratio and margin 0; we add our own margin.
    grid = make_cv_board(spec).generateImage(grid_size, marginSize=0, borderBits=1)
    margin_px = round(spec["margin_m"] * pixels_per_m)
    image = cv2.copyMakeBorder(grid, margin_px, margin_px, margin_px, margin_px,
                               cv2.BORDER_CONSTANT, value=255)
    return image, pixels_per_m


def board_outline_m(spec: dict) -> np.ndarray:
    """The four outer corners of the printed board (margin included) in the board frame.

    (4, 3) metres, z = 0, ordered (x-, y-), (x+, y-), (x+, y+), (x-, y+).
    """
    width_m, height_m = board_grid_size_m(spec)
    m = spec["margin_m"]
    return np.array([[-m, -m, 0], [width_m + m, -m, 0], [width_m + m, height_m + m, 0],
                     [-m, height_m + m, 0]], dtype=float)


def add_board_body(spec: mujoco.MjSpec, board_spec: dict, name: str = "njf_board") -> None:
    """Add the board as a mocap body whose frame is the board's OpenCV object frame.

    The printed face is a textured quad at z = 0 facing -z (the reader's side); a thin grey
    box behind it (+z) gives it thickness. It never collides with anything.
    """
    image, pixels_per_m = board_image(board_spec)
    height_px, width_px = image.shape
    texture = spec.add_texture(name=f"{name}_print", type=mujoco.mjtTexture.mjTEXTURE_2D,
                               width=width_px, height=height_px, nchannel=3)
    texture.data = np.repeat(image[:, :, None], 3, axis=2).tobytes()
    material = spec.add_material(name=f"{name}_print", rgba=[1, 1, 1, 1], specular=0.1)
    textures = list(material.textures)
    textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture.name
    material.textures = textures

    corners = board_outline_m(board_spec)
    mesh = spec.add_mesh(name=f"{name}_face")
    mesh.uservert = corners.ravel().tolist()
    # MuJoCo's texture v runs from the first image row (v = 0) down, matching board +y.
    mesh.usertexcoord = [0, 0, 1, 0, 1, 1, 0, 1]
    mesh.userface = [0, 2, 1, 0, 3, 2]  # wound so the face normal is -z (towards the reader)
    mesh.userfacetexcoord = [0, 2, 1, 0, 3, 2]
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL

    body = spec.worldbody.add_body(name=name, mocap=True)
    body.explicitinertial = True  # a flat quad has no volume; the mass is irrelevant (mocap)
    body.mass = 0.05
    body.inertia = [1e-4, 1e-4, 1e-4]
    body.add_geom(name=f"{name}_face", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh.name,
                  material=material.name, contype=0, conaffinity=0)
    centre = corners.mean(axis=0)
    half_x, half_y = (corners[2, :2] - corners[0, :2]) / 2
    body.add_geom(name=f"{name}_backing", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=[half_x, half_y, BOARD_THICKNESS_M / 2],
                  pos=[centre[0], centre[1], BOARD_THICKNESS_M / 2 + 0.0002],
                  rgba=[0.55, 0.55, 0.55, 1], contype=0, conaffinity=0)
