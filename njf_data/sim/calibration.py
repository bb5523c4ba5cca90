"""A simulated calibration session: the board waved through the rig's view.

The session is a list of board poses (world_from_board, board = OpenCV board object frame).
Pose 0 is the world frame's definition: the board face-up on the table, centred under the
robot's base (world_from_board = WORLD_FROM_BOARD_FIRST_POSE, see board.py). The other poses
are what a person waving the board does: near the robot's workspace, tilted up to ~50 degrees
towards various sides and turned in its plane. They are picked from many random candidates so
that every camera sees the whole board, face on enough to read it, in several poses.
The robot rests at home and is hidden while the board is captured (render with
show_robot=False, show_board=True), as if the board were held in front of it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .board import WORLD_FROM_BOARD_FIRST_POSE, board_outline_m
from .rig import Camera
from .scene import SimScene

MAX_VIEW_ANGLE_DEG = 60.0  # a camera reads the board if it sees the face within this angle
IMAGE_MARGIN_FRACTION = 0.03  # the whole board must lie this far inside the image
MAX_TILT_DEG = 50.0
CANDIDATES = 400


def set_board_pose(scene: SimScene, data: mujoco.MjData, world_from_board: np.ndarray) -> None:
    """Move the board (mocap body) to `world_from_board` (4, 4) and update positions."""
    mujoco_from_board = scene.mujoco_from_world @ world_from_board
    mocap = scene.model.body_mocapid[scene.board_body]
    quaternion = np.empty(4)
    mujoco.mju_mat2Quat(quaternion, mujoco_from_board[:3, :3].ravel())
    data.mocap_pos[mocap] = mujoco_from_board[:3, 3]
    data.mocap_quat[mocap] = quaternion
    mujoco.mj_kinematics(scene.model, data)


def board_fully_visible(camera: Camera, world_from_board: np.ndarray, board_spec: dict) -> bool:
    """Whether the whole printed board lies inside the image, facing the camera enough."""
    corners_board = board_outline_m(board_spec)
    corners = corners_board @ world_from_board[:3, :3].T + world_from_board[:3, 3]
    pixels, z = camera.project(corners)
    margin_x, margin_y = IMAGE_MARGIN_FRACTION * camera.width, IMAGE_MARGIN_FRACTION * camera.height
    inside = (np.all(z > 0) and np.all(pixels[:, 0] > margin_x)
              and np.all(pixels[:, 0] < camera.width - 1 - margin_x)
              and np.all(pixels[:, 1] > margin_y) and np.all(pixels[:, 1] < camera.height - 1 - margin_y))
    if not inside:
        return False
    face_normal = -world_from_board[:3, 2]  # the printed side faces board -z
    to_camera = camera.world_from_camera[:3, 3] - corners.mean(axis=0)
    cosine = face_normal @ to_camera / np.linalg.norm(to_camera)
    return bool(cosine > np.cos(np.radians(MAX_VIEW_ANGLE_DEG)))


def _random_board_pose(scene: SimScene, rng: np.random.Generator) -> np.ndarray:
    """A board pose near the workspace: centre within the middle of the robot's bounds."""
    corners = board_outline_m(scene.board_spec)
    centre_board = corners.mean(axis=0)
    low, high = scene.bounds_min, scene.bounds_max
    middle, half = (low + high) / 2, (high - low) / 2
    centre = middle + rng.uniform(-0.35, 0.35, 3) * half
    centre[2] = low[2] + rng.uniform(0.25, 0.75) * (high[2] - low[2])
    # Face normal tilted from straight up, then the board turned about it.
    tilt = np.radians(rng.uniform(0, MAX_TILT_DEG))
    azimuth, spin = rng.uniform(0, 2 * np.pi, 2)
    normal = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    helper = np.array([np.cos(spin), np.sin(spin), 0.0])
    x_axis = helper - (helper @ normal) * normal
    x_axis /= np.linalg.norm(x_axis)
    z_axis = -normal
    y_axis = np.cross(z_axis, x_axis)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x_axis, y_axis, z_axis], axis=1)
    pose[:3, 3] = centre - pose[:3, :3] @ centre_board
    return pose


def calibration_board_poses(scene: SimScene, cameras: list[Camera], count: int = 9, *,
                            seed: int = 0, min_views_per_camera: int = 3) -> np.ndarray:
    """(count, 4, 4) world_from_board poses of a calibration session; pose 0 is the world frame.

    Poses 1.. are chosen greedily from random candidates to bring every camera to at least
    `min_views_per_camera` full, readable views (counting pose 0), then for the most views.
    """
    rng = np.random.default_rng(seed)
    first = WORLD_FROM_BOARD_FIRST_POSE.copy()
    views = np.array([board_fully_visible(c, first, scene.board_spec) for c in cameras], int)
    candidates = [_random_board_pose(scene, rng) for _ in range(CANDIDATES)]
    seen = np.array([[board_fully_visible(c, pose, scene.board_spec) for c in cameras]
                     for pose in candidates], int)
    chosen = [first]
    for _ in range(count - 1):
        # Views that bring a camera towards the minimum count most; others break ties.
        gain = (np.minimum(views + seen, min_views_per_camera) - np.minimum(views, min_views_per_camera)).sum(axis=1)
        best = int(np.argmax(gain * 1000 + seen.sum(axis=1)))
        chosen.append(candidates[best])
        views += seen[best]
        seen[best] = -1000  # never pick the same candidate twice
    return np.array(chosen)
