"""The bundled sim as a capture driver: `njf capture sim` goes through the same protocol as a real rig.

Everything is deterministic given the unit's seed: the rig and textures are fixed by the
model, the servo jerk and the depth noise draw from generators seeded in :meth:`reset`,
and timestamps come from simulated time. So a capture resumed after a kill ends
byte-identical to an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from njf_data.capture.protocol import CaptureDriver, EpisodeObserver  # noqa: E402
from njf_data.capture.types import CameraInfo, metres_to_mm  # noqa: E402
from njf_data.dataset import CommandChannel  # noqa: E402
from njf_data.sim.calibration import calibration_board_poses, set_board_pose  # noqa: E402
from njf_data.sim.depth_noise import add_depth_noise  # noqa: E402
from njf_data.sim.groundtruth import Markers  # noqa: E402
from njf_data.sim.model import list_bundled_robots, resolve_robot_path, robot_info  # noqa: E402
from njf_data.sim.options import RobotOptionError  # noqa: E402
from njf_data.sim.render import SimRenderer  # noqa: E402
from njf_data.sim.rig import make_rig  # noqa: E402
from njf_data.sim.robot import SimRobot  # noqa: E402
from njf_data.sim.scene import load_scene  # noqa: E402
from njf_data.sim.truth_files import GroundTruthRecorder  # noqa: E402

EPOCH_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z: sim timestamps start here
CAPTURE_INTERVAL_S = 1 / 30  # the time one multi-camera capture takes, so timestamps increase
SETTLE_MAX_S = 3.0


def sim_driver_options(robot: str | None, mjcf: str | None, **rest) -> dict:
    """Driver options for a bundled robot or a user MJCF; the file's hash goes in, so editing it
    changes the capture's key. `robot_options` (names the model declares) only go in when given,
    so captures without options keep their keys."""
    if (robot is None) == (mjcf is None):
        raise ValueError("give exactly one of robot and mjcf")
    robot_options = list(rest.pop("robot_options", None) or ())
    if robot_options:
        known = robot_info(robot or mjcf)["options"]
        unknown = [o for o in robot_options if o not in known]
        if unknown:
            raise RobotOptionError(f"{robot or Path(mjcf).stem} has no option {unknown[0]!r}; "
                                   f"its options: {', '.join(known) or 'none'}")
        rest["robot_options"] = robot_options
    if mjcf is not None:
        path = resolve_robot_path(mjcf).resolve()
        return {"robot": str(path), "mjcf_sha256": hashlib.sha256(path.read_bytes()).hexdigest(), **rest}
    resolve_robot_path(robot)  # an unknown name fails here, with the list of bundled robots
    return {"robot": robot, **rest}


class SimDriver(CaptureDriver):
    """A MuJoCo robot in a textured scene, watched by ``cameras`` RGB-D cameras on a hemisphere."""

    source = "sim"

    def __init__(self, robot: str, cameras: int = 12, width: int = 640, height: int = 480,
                 depth_noise: bool = True, ground_truth: bool = True, jacobian_every: int = 1,
                 mjcf_sha256: str | None = None, robot_options: list[str] | None = None):
        # Options (a payload) change the robot in front of the same rig; see njf_data/sim/options.py.
        self.scene = load_scene(robot, options=tuple(robot_options or ()))
        self.robot_name = robot if robot in list_bundled_robots() else robot_info(robot)["name"] or Path(robot).stem
        self.board = self.scene.board_spec
        self.rig = make_rig(self.scene, count=cameras, width=width, height=height)
        self.depth_noise, self.ground_truth, self.jacobian_every = depth_noise, ground_truth, jacobian_every
        self.markers = Markers.for_scene(self.scene)
        self._renderer: SimRenderer | None = None
        self.reset(0)

    # -- what the manifest needs --------------------------------------------------------------
    def channels(self) -> list[CommandChannel]:
        return [CommandChannel(c.name, "rad" if c.joint_type == "hinge" else "m", c.low, c.high)
                for c in self.scene.channels]

    def cameras(self) -> list[CameraInfo]:
        return [CameraInfo(c.id, c.width, c.height, c.K, np.zeros(5)) for c in self.rig]

    # -- the protocol -------------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        jerk_seed, noise_seed, board_seed = np.random.SeedSequence(seed).generate_state(3)
        self.robot = SimRobot(self.scene, seed=int(jerk_seed))
        self.noise_rng = np.random.default_rng(int(noise_seed))
        self.board_seed = int(board_seed)
        self.sim_seconds = 0.0
        self.board_poses: np.ndarray | None = None
        self.board_pose = np.full((4, 4), np.nan)
        self.calibrating = False
        self.last_clean: list[tuple[np.ndarray, np.ndarray]] = []

    def send_command(self, command: np.ndarray) -> None:
        self.robot.set_command(command)

    def wait_until_settled(self) -> None:
        _, seconds = self.robot.settle(max_time=SETTLE_MAX_S)
        self.sim_seconds += seconds

    def present_calibration_view(self, index: int, total: int) -> None:
        if self.board_poses is None or len(self.board_poses) != total:
            self.board_poses = calibration_board_poses(self.scene, self.rig, count=total, seed=self.board_seed)
        self.calibrating = True
        self.board_pose = self.board_poses[index]
        set_board_pose(self.scene, self.robot.data, self.board_pose)

    def capture(self) -> dict:
        renderer = self._renderer or SimRenderer(self.scene)  # GL context made in the process that renders
        self._renderer = renderer
        want_segmentation = self.ground_truth and not self.calibrating
        images, clean = {}, []
        for camera in self.rig:
            frame = renderer.render(self.robot.data, camera, segmentation=want_segmentation,
                                    show_robot=not self.calibrating, show_board=self.calibrating)
            depth = frame.depth
            if self.depth_noise:
                depth = add_depth_noise(depth, self.noise_rng, focal_px=camera.K[0, 0])
            images[camera.id] = (frame.rgb, metres_to_mm(depth))
            segmentation = frame.segmentation if want_segmentation else np.full(frame.depth.shape, -1, np.int16)
            clean.append((frame.depth, segmentation))
        self.last_clean = clean
        self.sim_seconds += CAPTURE_INTERVAL_S
        return images

    def clock_ns(self) -> int:
        return EPOCH_NS + int(round(self.sim_seconds * 1e9))

    def observer(self, episode_id: str, phase: str, output) -> EpisodeObserver | None:
        if not self.ground_truth:
            return None
        return GroundTruthRecorder(episode_id, phase, self.robot, self.rig, self.markers, self.board,
                                   lambda: self.last_clean, output, lambda: self.board_pose, self.jacobian_every)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
