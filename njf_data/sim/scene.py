"""A robot MJCF dressed for capture: table, background, lights, textures and the board.

`load_scene` takes a bundled robot's name or any MJCF path and adds, through `mujoco.MjSpec`,
what a bare model lacks: a textured table under the robot (unless the model has a floor
plane), a textured sky background, lights (unless the model has some), a procedural texture
on every robot geom that has no material (optical flow needs texture on the robot), and the
calibration board as a mocap body. Everything added is named `njf_*`.

MuJoCo frame vs world frame. MuJoCo keeps the model's own frame; every pose the sim reports
is in the world frame, which is the calibration board's first pose (see `board.py`). Here that
pose lies face-up on the table, centred under the robot's base, so `world_from_mujoco` is a
pure translation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import cv2
import mujoco
import numpy as np

from . import board as board_mod
from .model import (
    ActuatorChannel,
    SimOptions,
    body_label,
    find_command_channels,
    load_robot_spec,
    read_sim_options,
    resolve_robot_path,
    robot_body_ids,
)
from .options import add_scene_objects, apply_joint_couplings, apply_robot_options

OFFSCREEN_SAMPLES = 0  # no multisampling: 2-3x faster in software GL; edges alias a little
MAX_RENDER_SIZE = (1920, 1440)  # offscreen framebuffer; the largest image the sim renders
TEXTURE_TILE_M = 0.04  # one repeat of the 2D noise texture on boxes and the table, metres
# Where the rig may look: one pose per sample of the range of motion (plus home).
RANGE_OF_MOTION_SAMPLES = 64
BOARD_LIFT_M = 0.0015  # the first pose's printed face sits this far above the table
PALETTE = [(0.95, 0.55, 0.15), (0.3, 0.55, 0.85), (0.9, 0.9, 0.85), (0.45, 0.75, 0.4),
           (0.85, 0.35, 0.4), (0.7, 0.6, 0.9)]


@dataclass
class SimScene:
    """A compiled scene: the MuJoCo model plus what the sim knows about the robot in it."""

    path: str  # the robot's MJCF file
    model: mujoco.MjModel
    channels: list[ActuatorChannel]
    options: SimOptions
    robot_bodies: list[int]  # MuJoCo body ids; a body's robot index is its place in this list
    robot_body_names: list[str]
    robot_geoms: np.ndarray  # geom ids on robot bodies
    board_spec: dict
    board_body: int
    board_geoms: np.ndarray
    world_from_mujoco: np.ndarray  # 4x4
    bounds_min: np.ndarray = field(default_factory=lambda: np.zeros(3))  # world, metres
    bounds_max: np.ndarray = field(default_factory=lambda: np.zeros(3))  # over range of motion
    robot_options: tuple = ()  # the robot options attached (see options.py)
    objects: tuple = ()  # the scene objects added (dicts, world frame)

    @property
    def mujoco_from_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_from_mujoco)

    def geom_to_robot_body(self) -> np.ndarray:
        """(ngeom,) int: robot body index of each geom, -1 for geoms not on the robot."""
        lookup = np.full(self.model.nbody, -1, dtype=np.int32)
        lookup[self.robot_bodies] = np.arange(len(self.robot_bodies), dtype=np.int32)
        return lookup[self.model.geom_bodyid]

    def home_command(self) -> np.ndarray:
        """(n,) raw: the middle of every channel's safe range."""
        return np.array([(c.low + c.high) / 2 for c in self.channels])


def load_scene(robot: str | os.PathLike, *, board_spec: dict | None = None,
               texture_seed: int = 0, options=(), objects=()) -> SimScene:
    """Load a bundled robot (by name) or any MJCF file and dress it for capture.

    `board_spec=None` uses the default 5x7 board of 3 cm tags, scaled down for robots whose
    range of motion is smaller than the board. `options`: names of robot options the model
    declares (a payload, see options.py); `objects`: static scene objects in the world frame.
    Both are added after the rig's bounds, table and world frame are fixed from the bare
    robot, so the cameras and the world frame are the same with and without them.
    Raises SimModelError for unusable models, RobotOptionError for unknown options.
    """
    path = resolve_robot_path(robot)
    spec = load_robot_spec(path)
    bare_model = spec.compile()
    channels = find_command_channels(bare_model, path)  # fail early, before dressing it
    low, high, home_low, base_position = _range_of_motion_bounds(bare_model, channels)
    apply_robot_options(spec, path, options)
    radius = float(np.linalg.norm(high - low)) / 2
    if board_spec is None:
        board_spec = board_mod.scaled_board_spec(min(1.0, radius / 0.3))
    rng = np.random.default_rng(texture_seed)

    floor_z = _existing_floor_height(bare_model)
    table_z = floor_z if floor_z is not None else float(home_low[2])
    if floor_z is None:
        _add_table(spec, table_z, rng)
    _add_background(spec)
    if bare_model.nlight == 0:
        _add_lights(spec, (low + high) / 2, radius)
    # The board's first pose: face-up on the table, centred under the robot's base
    # (board +x = MuJoCo +x, board +y = MuJoCo -y, see board.py).
    grid_w, grid_h = board_mod.board_grid_size_m(board_spec)
    board_origin = np.array([base_position[0] - grid_w / 2, base_position[1] + grid_h / 2,
                             table_z + BOARD_LIFT_M])
    world_from_mujoco = np.eye(4)
    world_from_mujoco[:3, 3] = -board_origin
    add_scene_objects(spec, objects, np.linalg.inv(world_from_mujoco))
    _texture_robot_geoms(spec, rng)
    board_mod.add_board_body(spec, board_spec)
    spec.visual.quality.shadowsize = 0  # shadows are slow in software and not needed
    spec.visual.quality.offsamples = OFFSCREEN_SAMPLES
    spec.visual.global_.offwidth, spec.visual.global_.offheight = MAX_RENDER_SIZE
    model = spec.compile()

    robot_bodies = robot_body_ids(model)
    board_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "njf_board")
    scene = SimScene(
        path=str(path),
        model=model,
        channels=find_command_channels(model, path),
        options=read_sim_options(model),
        robot_bodies=robot_bodies,
        robot_body_names=[body_label(model, b) for b in robot_bodies],
        robot_geoms=np.flatnonzero(np.isin(model.geom_bodyid, robot_bodies)),
        board_spec=board_spec,
        board_body=board_body,
        board_geoms=np.flatnonzero(model.geom_bodyid == board_body),
        world_from_mujoco=world_from_mujoco,
        bounds_min=low - board_origin,
        bounds_max=high - board_origin,
        robot_options=tuple(options),
        objects=tuple(objects),
    )
    return scene


def _range_of_motion_bounds(model: mujoco.MjModel, channels: list[ActuatorChannel]):
    """Axis-aligned bounds of the robot's geoms over random poses of its safe range (MuJoCo frame).

    Returns (low (3,), high (3,), lowest point at home (3,), base position at home (3,)).
    Joint values are set directly (no dynamics), which is what the rig needs: where the
    robot can be.
    """
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1234)  # fixed: the rig must not depend on a capture seed
    lows = np.array([c.low for c in channels])
    highs = np.array([c.high for c in channels])
    addresses = [c.qpos_address for c in channels]
    robot_geoms = np.flatnonzero(np.isin(model.geom_bodyid, robot_body_ids(model)))
    poses = [(lows + highs) / 2] + [rng.uniform(lows, highs) for _ in range(RANGE_OF_MOTION_SAMPLES)]
    box_low, box_high = np.full(3, np.inf), np.full(3, -np.inf)
    home_low = base_position = None
    for pose in poses:
        data.qpos[:] = model.qpos0
        data.qpos[addresses] = pose
        apply_joint_couplings(model, data.qpos)
        mujoco.mj_kinematics(model, data)
        rotations = data.geom_xmat[robot_geoms].reshape(-1, 3, 3)
        centres = data.geom_xpos[robot_geoms] + np.einsum(
            "gij,gj->gi", rotations, model.geom_aabb[robot_geoms, :3])
        halves = np.einsum("gij,gj->gi", np.abs(rotations), model.geom_aabb[robot_geoms, 3:])
        pose_low, pose_high = (centres - halves).min(axis=0), (centres + halves).max(axis=0)
        box_low, box_high = np.minimum(box_low, pose_low), np.maximum(box_high, pose_high)
        if home_low is None:
            home_low = pose_low
            base_position = data.xpos[robot_body_ids(model)[0]].copy()
    return box_low, box_high, home_low, base_position


def _existing_floor_height(model: mujoco.MjModel) -> float | None:
    """Height of a horizontal plane geom on the world body, if the model has one."""
    for g in range(model.ngeom):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE and model.geom_bodyid[g] == 0:
            rotation = np.empty(9)
            mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
            if abs(rotation[8]) > 0.999:  # its normal is vertical
                return float(model.geom_pos[g, 2])
    return None


def noise_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Tileable multi-scale value noise with speckles: uint8 (size, size) grey, 40..255.

    Texture at every scale from a few texels to a quarter tile, so optical flow finds
    structure at any camera distance.
    """
    image = np.zeros((size, size), np.float32)
    for cells, weight in ((4, 0.25), (8, 0.3), (16, 0.3), (32, 0.25), (64, 0.2)):
        grid = np.tile(rng.random((cells, cells)).astype(np.float32), (3, 3))  # 3x3 for seams
        smooth = cv2.resize(grid, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
        image += weight * smooth[size:2 * size, size:2 * size]
    image = (image - image.min()) / max(float(np.ptp(image)), 1e-6)
    speckles = rng.random((size, size)) < 0.01
    image[speckles] = 1.0 - image[speckles]
    return np.round(40 + 215 * image).astype(np.uint8)


def _add_noise_texture(spec, name, rng, cube: bool) -> str:
    size = 128 if cube else 256
    if cube:  # one noise image per cube face, stacked vertically
        faces = np.concatenate([noise_texture(rng, size) for _ in range(6)], axis=0)
        texture = spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_CUBE,
                                   width=size, height=6 * size, nchannel=3)
    else:
        faces = noise_texture(rng, size)
        texture = spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D,
                                   width=size, height=size, nchannel=3)
    texture.data = np.repeat(faces[:, :, None], 3, axis=2).tobytes()
    return name


def _add_textured_material(spec, name, texture_name, rgba, uniform_repeat: bool):
    material = spec.add_material(name=name, rgba=list(rgba), specular=0.2, shininess=0.3)
    textures = list(material.textures)
    textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture_name
    material.textures = textures
    if uniform_repeat:  # repeats per metre, so the pattern's scale is the same on every geom
        material.texuniform = True
        material.texrepeat = [1 / TEXTURE_TILE_M, 1 / TEXTURE_TILE_M]
    return material.name


def _texture_robot_geoms(spec: mujoco.MjSpec, rng) -> None:
    """Give every geom without a material a noise-textured one in the geom's own colour.

    Boxes get a 2D texture (MuJoCo maps it per face); round geoms and meshes get a cube
    texture (mapped by direction), since a 2D texture would streak along their axis.
    """
    flat = _add_noise_texture(spec, "njf_noise_2d", rng, cube=False)
    cube = _add_noise_texture(spec, "njf_noise_cube", rng, cube=True)
    default_rgba = np.array([0.5, 0.5, 0.5, 1.0])
    body_colours: dict[str, int] = {}
    for index, geom in enumerate(spec.geoms):
        if geom.material or geom.type == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        rgba = np.array(geom.rgba, dtype=float)
        if np.allclose(rgba, default_rgba):  # uncoloured: pick from a palette by body
            colour = body_colours.setdefault(geom.parent.name, len(body_colours))
            rgba = np.array([*PALETTE[colour % len(PALETTE)], 1.0])
        # Very dark parts would hide the texture; lift them to a mid-dark grey.
        rgba[:3] = np.maximum(rgba[:3], 0.3)
        is_box = geom.type == mujoco.mjtGeom.mjGEOM_BOX
        geom.material = _add_textured_material(spec, f"njf_geom{index}", flat if is_box else cube,
                                               rgba, uniform_repeat=is_box)
        geom.rgba = rgba.tolist()


def _add_table(spec: mujoco.MjSpec, height: float, rng) -> None:
    texture = _add_noise_texture(spec, "njf_table_noise", rng, cube=False)
    material = _add_textured_material(spec, "njf_table", texture, (0.75, 0.65, 0.5, 1), True)
    spec.worldbody.add_geom(name="njf_table", type=mujoco.mjtGeom.mjGEOM_PLANE,
                            size=[3, 3, 0.05], pos=[0, 0, height], material=material)


def _add_background(spec: mujoco.MjSpec) -> None:
    """A sky box with a gradient and random marks: static texture behind everything."""
    if any(t.type == mujoco.mjtTexture.mjTEXTURE_SKYBOX for t in spec.textures):
        return
    spec.add_texture(name="njf_sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, width=512, height=512,
                     rgb1=[0.55, 0.65, 0.75], rgb2=[0.1, 0.12, 0.15],
                     mark=mujoco.mjtMark.mjMARK_RANDOM, random=0.03, markrgb=[0.9, 0.9, 0.9])


def _add_lights(spec: mujoco.MjSpec, centre: np.ndarray, radius: float) -> None:
    """A key light and a fill light from above, no shadows; plus a soft headlight."""
    for offset, strength in (((1.0, -0.6, 2.0), 0.6), ((-1.2, 0.9, 1.5), 0.35)):
        position = centre + radius * 3 * np.array(offset)
        direction = centre - position
        spec.worldbody.add_light(name=f"njf_light{len(spec.lights)}", pos=position.tolist(),
                                 dir=(direction / np.linalg.norm(direction)).tolist(),
                                 type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                                 diffuse=[strength] * 3, specular=[0.1] * 3, castshadow=False)
    spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
    spec.visual.headlight.diffuse = [0.3, 0.3, 0.3]
