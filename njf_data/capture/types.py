"""Typed contents of a capture: camera intrinsics, frames and observations."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

MM_PER_M = 1000.0
MAX_DEPTH_MM = np.iinfo(np.uint16).max


@dataclass(frozen=True)
class CameraInfo:
    """A camera's intrinsics at its stored resolution (OpenCV pinhole, pixel centres at integers).

    ``K`` is 3x3 in pixels; ``distortion`` holds the coefficients of ``distortion_model``
    (``plumb_bob``: k1, k2, p1, p2, k3).
    """

    camera_id: str
    width: int
    height: int
    K: np.ndarray
    distortion: np.ndarray
    distortion_model: str = "plumb_bob"

    def to_json(self) -> dict:
        return {"camera_id": self.camera_id, "width": self.width, "height": self.height,
                "K": self.K.tolist(), "distortion": self.distortion.tolist(),
                "distortion_model": self.distortion_model}

    @classmethod
    def from_json(cls, d: Mapping) -> CameraInfo:
        return cls(d["camera_id"], int(d["width"]), int(d["height"]),
                   np.asarray(d["K"], dtype=np.float64).reshape(3, 3),
                   np.asarray(d["distortion"], dtype=np.float64), d.get("distortion_model", "plumb_bob"))

    def same_as(self, other: CameraInfo) -> bool:
        return (self.camera_id == other.camera_id and self.width == other.width and self.height == other.height
                and self.distortion_model == other.distortion_model and np.array_equal(self.K, other.K)
                and np.array_equal(self.distortion, other.distortion))


@dataclass(frozen=True)
class CameraFrame:
    """One camera's RGB-D capture of one observation.

    ``rgb``: (H, W, 3) uint8. ``depth_mm``: (H, W) uint16 millimetres along the optical
    axis, 0 where invalid (as stored; :attr:`depth_m` gives float metres).
    """

    camera_id: str
    timestamp_ns: int
    rgb: np.ndarray
    depth_mm: np.ndarray
    calibration: CameraInfo

    @property
    def depth_m(self) -> np.ndarray:
        """(H, W) float32 metres; 0 where invalid."""
        return self.depth_mm.astype(np.float32) / np.float32(MM_PER_M)


@dataclass(frozen=True)
class Observation:
    """Everything captured once the robot settled at command ``command`` (raw units)."""

    index: int
    timestamp_ns: int
    command: np.ndarray
    frames: Mapping[str, CameraFrame]


@dataclass(frozen=True)
class EpisodeInfo:
    """What an episode file declares about itself (its metadata records)."""

    path: str
    episode_id: str
    phase: str
    command_names: list[str]
    cameras: Mapping[str, CameraInfo]
    observations: int
    format_version: str

    @property
    def camera_ids(self) -> list[str]:
        return list(self.cameras)


def metres_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Float metres -> uint16 millimetres (rounded); NaN, <= 0 and beyond 65.535 m become 0 (invalid)."""
    depth = np.asarray(depth_m, dtype=np.float64) * MM_PER_M
    valid = np.isfinite(depth) & (depth > 0) & (depth <= MAX_DEPTH_MM)
    return np.where(valid, np.rint(np.where(valid, depth, 0)), 0).astype(np.uint16)
