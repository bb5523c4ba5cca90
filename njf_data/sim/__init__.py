"""Simulation core: MuJoCo robots, a camera rig, the paper's command protocol, ground truth.

Typical use (the capture stage does this for every step of an episode):

    scene = load_scene("poppy-arm")            # or any MJCF path
    robot = SimRobot(scene, seed=0)
    cameras = make_rig(scene, count=12, width=640, height=480)
    with SimRenderer(scene) as renderer:
        robot.set_command(robot.command_low); robot.settle()
        frame = renderer.render(robot.data, cameras[0])   # rgb, clean depth
        noisy = add_depth_noise(frame.depth, rng)

Everything is reported in the world frame (the calibration board's first pose, z up; see
board.py), in metres, radians and seconds.
"""

import os

# Headless rendering: MuJoCo picks its GL backend when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from .board import DEFAULT_BOARD_SPEC, WORLD_FROM_BOARD_FIRST_POSE, make_cv_board  # noqa: E402
from .calibration import calibration_board_poses, set_board_pose  # noqa: E402
from .depth_noise import add_depth_noise  # noqa: E402
from .groundtruth import Markers, marker_jacobian, robot_flow  # noqa: E402
from .model import (  # noqa: E402
    ActuatorChannel,
    SimModelError,
    list_bundled_robots,
    robot_info,
)
from .render import Frame, SimRenderer  # noqa: E402
from .rig import Camera, make_rig  # noqa: E402
from .robot import SimRobot  # noqa: E402
from .scene import SimScene, load_scene  # noqa: E402

__all__ = [
    "DEFAULT_BOARD_SPEC",
    "WORLD_FROM_BOARD_FIRST_POSE",
    "Camera",
    "ActuatorChannel",
    "Frame",
    "Markers",
    "SimModelError",
    "SimRenderer",
    "SimRobot",
    "SimScene",
    "add_depth_noise",
    "calibration_board_poses",
    "list_bundled_robots",
    "load_scene",
    "make_cv_board",
    "make_rig",
    "marker_jacobian",
    "robot_flow",
    "set_board_pose",
    "robot_info",
]
