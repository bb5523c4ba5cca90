"""Where a shard's cameras, flow and masks come from.

Each source is named in the shard parameters and recorded in the index. ``groundtruth``
(sim only) is an explicit oracle: it reads ``groundtruth/``, which no training default
does. The estimated sources read the outputs of the calibrate, extract-flow and segment
stages.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from njf_data.errors import StageError

GROUNDTRUTH = "groundtruth"


class GroundTruthFrames:
    """Sim ground truth for one episode: true cameras, exact flow (NaN where occluded), true masks."""

    def __init__(self, root: Path, episode: str):
        self.root, self.episode = root, episode
        path = root / f"groundtruth/{episode}/cameras.json"
        if not path.is_file():
            raise StageError(f"{path} is missing: the groundtruth sources need a sim capture with ground truth")
        self._cameras = {c["id"]: c for c in json.loads(path.read_text())["cameras"]}

    def camera(self, camera_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(K (3, 3) at capture resolution, world_from_camera (4, 4))."""
        c = self._cameras[camera_id]
        return np.asarray(c["K"], dtype=np.float64), np.asarray(c["world_from_camera"], dtype=np.float64)

    @lru_cache(maxsize=2)
    def _observation(self, step: int) -> dict:
        with np.load(self.root / f"groundtruth/{self.episode}/obs-{step:06d}.npz") as data:
            return {k: data[k] for k in data.files}

    def _camera_index(self, obs: dict, camera_id: str) -> int:
        return list(obs["camera_ids"]).index(camera_id)

    def flow(self, camera_id: str, step: int) -> np.ndarray:
        """(H, W, 2) float32: the robot's exact flow, 0 on the static background, NaN where occluded at t+1."""
        obs = self._observation(step)
        c = self._camera_index(obs, camera_id)
        flow = obs["flow"][c].astype(np.float32)
        flow[obs["occluded"][c]] = np.nan
        return flow

    def mask(self, camera_id: str, step: int) -> np.ndarray:
        obs = self._observation(step)
        return obs["segmentation"][self._camera_index(obs, camera_id)] >= 0


CAMERA_SOURCES = {"calibration": "calibrate", GROUNDTRUTH: None}
FLOW_SOURCES = {"extract-flow": "extract-flow", GROUNDTRUTH: None}
MASK_SOURCES = {"segment": "segment", GROUNDTRUTH: None}


def source_stages(params) -> tuple[str, ...]:
    """The stages whose outputs the chosen sources read (ground truth comes with the capture)."""
    stages = []
    for table, key in ((CAMERA_SOURCES, "camera_source"), (FLOW_SOURCES, "flow_source"), (MASK_SOURCES, "mask_source")):
        if params[key] not in table:
            raise StageError(f"unknown {key.replace('_', ' ')} {params[key]!r}; choose one of {', '.join(table)}")
        if table[params[key]] is not None:
            stages.append(table[params[key]])
    return tuple(stages)


class EpisodeFrames:
    """Cameras, flow and masks of one episode, each from its chosen source."""

    def __init__(self, camera_from, flow_from, mask_from):
        self.camera, self.flow, self.mask = camera_from.camera, flow_from.flow, mask_from.mask


def open_frames(dataset, episode: str, params) -> EpisodeFrames:
    source_stages(params)  # validates the names
    opened = {}

    def source(name: str):
        if name not in opened:
            opened[name] = _open_source(dataset, episode, name)
        return opened[name]

    return EpisodeFrames(source(params["camera_source"]), source(params["flow_source"]), source(params["mask_source"]))


class CalibratedCameras:
    """Cameras as `njf calibrate` solved them (calibration/cameras.json)."""

    def __init__(self, root: Path):
        from njf_data.calibration.stage import CAMERAS_FILE, CAMERAS_SCHEMA  # the calibrate stage owns the file
        from njf_data.jsonio import read_json

        document = read_json(root / CAMERAS_FILE, CAMERAS_SCHEMA)
        self._cameras = {c["id"]: c for c in document["cameras"]}
        missing = [m["id"] for m in document.get("missing_cameras", [])]
        self._missing = missing
        for camera in document["cameras"]:
            if np.any(np.abs(camera["distortion"]) > 1e-6):
                raise StageError(f"camera {camera['id']} has lens distortion {camera['distortion']}; njf shard does "
                                 "not undistort yet: calibrate without --refine-intrinsics or undistort the capture")

    def camera(self, camera_id: str) -> tuple[np.ndarray, np.ndarray]:
        if camera_id not in self._cameras:
            raise StageError(f"camera {camera_id} was not calibrated (left out: {', '.join(self._missing) or 'none'}); "
                             "recalibrate with every camera, or capture without it")
        c = self._cameras[camera_id]
        return np.asarray(c["K"], dtype=np.float64), np.asarray(c["world_from_camera"], dtype=np.float64)


class EstimatedFrames:
    """Flow from `njf extract-flow` and masks from `njf segment`, loaded per camera on first use.

    Flow stays in its stored int16 units until a step is asked for, so an episode's flow for
    every camera takes half the memory of float32.
    """

    def __init__(self, root: Path, episode: str):
        self.root, self.episode = root, episode
        self._flow: dict[str, tuple[np.ndarray, float]] = {}
        self._masks: dict[str, np.ndarray] = {}

    def flow(self, camera_id: str, step: int) -> np.ndarray:
        from njf_data.motion.storage import flow_file, require_file

        if camera_id not in self._flow:
            path = require_file(self.root / flow_file(self.episode, camera_id), "optical flow", "njf extract-flow")
            with np.load(path) as f:
                self._flow[camera_id] = (f["flow"], float(f["px_per_unit"]))
        units, px_per_unit = self._flow[camera_id]
        return units[step].astype(np.float32) * np.float32(px_per_unit)

    def mask(self, camera_id: str, step: int) -> np.ndarray:
        from njf_data.motion.storage import mask_file, read_masks, require_file

        if camera_id not in self._masks:
            path = require_file(self.root / mask_file(self.episode, camera_id), "robot masks", "njf segment")
            self._masks[camera_id] = read_masks(path)
        return self._masks[camera_id][step]


def _open_source(dataset, episode: str, name: str):
    if name == GROUNDTRUTH:
        return GroundTruthFrames(dataset.root, episode)
    if name == "calibration":
        return CalibratedCameras(dataset.root)
    return EstimatedFrames(dataset.root, episode)  # "extract-flow" and "segment", validated by source_stages
