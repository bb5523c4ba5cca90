"""Ground-truth files of a sim capture (docs/format.md, "Ground truth"), written as it runs.

For every recording ``<unit>`` (``calibration``, ``episode-NNNN``)::

    groundtruth/<unit>/cameras.json      true intrinsics and world_from_camera of every camera
    groundtruth/<unit>/state.npz         per observation: commands, servo targets, joint positions,
                                         body poses, marker positions; marker Jacobians at sampled
                                         steps (robot episodes); board poses (calibration)
    groundtruth/<unit>/obs-NNNNNN.npz    per observation, every camera: clean depth, robot
                                         segmentation; and for t < T the exact flow t -> t+1 with
                                         its occlusion mask (robot episodes only)

Per-observation files are written as soon as they are complete (flow t -> t+1 needs
observation t+1), so memory stays flat however long the episode. These files are the
measuring instrument for evaluation; training never reads them unless an oracle option
says so.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from njf_data.jsonio import validate
from njf_data.npz import save_npz
from njf_data.sim.groundtruth import Markers, marker_jacobian, robot_flow
from njf_data.sim.rig import Camera
from njf_data.sim.robot import SimRobot

GROUNDTRUTH_CAMERAS_SCHEMA = "groundtruth-cameras.schema.json"
Output = Callable[[str], Path]


def observation_file(unit: str, index: int) -> str:
    return f"groundtruth/{unit}/obs-{index:06d}.npz"


def state_file(unit: str) -> str:
    return f"groundtruth/{unit}/state.npz"


def cameras_file(unit: str) -> str:
    return f"groundtruth/{unit}/cameras.json"


def cameras_json(cameras: list[Camera], board_spec: dict | None) -> dict:
    return {"world_frame": "board", "board": board_spec,
            "cameras": [{"id": c.id, "width": c.width, "height": c.height, "K": c.K.tolist(),
                         "world_from_camera": c.world_from_camera.tolist()} for c in cameras]}


class GroundTruthRecorder:
    """The sim's :class:`~njf_data.capture.protocol.EpisodeObserver`.

    ``clean_frames()`` returns the clean depth and segmentation of the capture just made,
    camera by camera, in rig order.
    """

    def __init__(self, unit: str, phase: str, robot: SimRobot, cameras: list[Camera], markers: Markers,
                 board_spec: dict | None, clean_frames: Callable[[], list[tuple[np.ndarray, np.ndarray]]],
                 output: Output, board_pose: Callable[[], np.ndarray], jacobian_every: int = 1):
        self.unit, self.phase, self.robot, self.cameras, self.markers = unit, phase, robot, cameras, markers
        self.clean_frames, self.board_pose, self.output = clean_frames, board_pose, output
        self.jacobian_every = jacobian_every
        self.camera_ids = np.array([c.id for c in cameras])
        self.rows: dict[str, list] = {k: [] for k in ("commands", "servo_targets", "joint_positions",
                                                      "world_from_body", "markers", "world_from_board")}
        self.jacobian_steps: list[int] = []
        self.jacobians: list[np.ndarray] = []
        self.previous: dict | None = None
        document = cameras_json(cameras, board_spec)
        validate(document, GROUNDTRUTH_CAMERAS_SCHEMA, cameras_file(unit))
        output(cameras_file(unit)).write_text(json.dumps(document, indent=2) + "\n")

    def observed(self, index: int, command: np.ndarray) -> None:
        names, world_from_body = self.robot.body_poses()
        self.body_names = names
        self.rows["commands"].append(np.asarray(command, float))
        self.rows["servo_targets"].append(self.robot.target)
        self.rows["joint_positions"].append(self.robot.joint_positions())
        self.rows["world_from_body"].append(world_from_body)
        self.rows["markers"].append(self.markers.positions(self.robot))
        if self.phase == "calibration":
            self.rows["world_from_board"].append(self.board_pose())
        elif self.jacobian_every and index % self.jacobian_every == 0:
            self.jacobian_steps.append(index)
            self.jacobians.append(marker_jacobian(self.robot, self.markers))
        frames = self.clean_frames()
        current = {"index": index, "world_from_body": world_from_body,
                   "depth": np.stack([d for d, _ in frames]).astype(np.float32),
                   "segmentation": np.stack([s for _, s in frames]).astype(np.int16)}
        if self.previous is not None:
            self._write_observation(self.previous, current)
        self.previous = current

    def _write_observation(self, obs: dict, following: dict | None) -> None:
        arrays = {"camera_ids": self.camera_ids, "depth": obs["depth"], "segmentation": obs["segmentation"]}
        if following is not None and self.phase == "robot":
            flows = [robot_flow(camera, obs["depth"][c], obs["segmentation"][c], obs["world_from_body"],
                                following["world_from_body"], following["depth"][c])
                     for c, camera in enumerate(self.cameras)]
            arrays["flow"] = np.stack([f.flow for f in flows])
            arrays["occluded"] = np.stack([f.occluded for f in flows])
        save_npz(self.output(observation_file(self.unit, obs["index"])), **arrays)

    def finish(self) -> dict:
        if self.previous is not None:
            self._write_observation(self.previous, None)
        n = len(self.robot.command_names)
        arrays = {"command_names": np.array(self.robot.command_names), "body_names": np.array(self.body_names),
                  "marker_names": np.array(self.markers.names),
                  "jacobian_steps": np.array(self.jacobian_steps, dtype=np.int64),
                  "marker_jacobians": (np.array(self.jacobians) if self.jacobians
                                       else np.zeros((0, len(self.markers.names), 3, n)))}
        for key, rows in self.rows.items():
            if rows:
                arrays[key] = np.array(rows)
        save_npz(self.output(state_file(self.unit)), **arrays)
        return {"ground_truth": True, "jacobian_steps": len(self.jacobian_steps)}
