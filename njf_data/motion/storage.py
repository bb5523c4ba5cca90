"""Files of the motion and mask stages, and reading one camera's frames of an episode.

::

    flow/<episode>/<camera>.npz     flow (T, H, W, 2) int16, (dx, dy) t -> t+1 in units of
                                    px_per_unit (a float64 scalar, 1/32): pixels = flow * px_per_unit
    tracks/<episode>/<camera>.npz   positions (N, T+1, 2) float32 pixels (x, y), visible (N, T+1) bool,
                                    query_frame (N,) int32, query_xy (N, 2) float32
    masks/<episode>/<camera>.npz    mask (T+1, H, W) bool, the robot in every observation

Flow is quantised to 1/32 px (error at most 1/64 px, far below any estimator's; range
+-1024 px, beyond which it is clipped) because sub-1/64-px estimator noise on the static
background then stores as exact zeros: at 640x480 a 10-step file is ~0.2 MB instead of
5.6 MB as float16, and writes 20x faster.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from njf_data.capture import CameraFrame, EpisodeReader
from njf_data.dataset import FLOW_DIR, MASKS_DIR, TRACKS_DIR, Dataset
from njf_data.errors import NjfError
from njf_data.npz import save_npz


def flow_file(episode: str, camera: str) -> str:
    return f"{FLOW_DIR}/{episode}/{camera}.npz"


def tracks_file(episode: str, camera: str) -> str:
    return f"{TRACKS_DIR}/{episode}/{camera}.npz"


def mask_file(episode: str, camera: str) -> str:
    return f"{MASKS_DIR}/{episode}/{camera}.npz"


def episode_camera_units(dataset: Dataset, params: object = None) -> list[str]:
    """One unit per (robot episode, camera): ``episode-0000/cam00``, in manifest order."""
    manifest = dataset.manifest
    return [f"{e.id}/{c}" for e in manifest.episodes_of("robot") for c in manifest.camera_ids]


def split_unit(unit: str) -> tuple[str, str]:
    episode, camera = unit.split("/")
    return episode, camera


def camera_frames(dataset_root: Path, episode: str, camera: str) -> list[CameraFrame]:
    """Every observation's frame of one camera, in order."""
    spec = next(e for e in Dataset.open(dataset_root).manifest.episodes if e.id == episode)
    with EpisodeReader(Path(dataset_root) / spec.file) as reader:
        return [obs.frames[camera] for obs in reader.observations(cameras=[camera])]


FLOW_PX_PER_UNIT = 1.0 / 32
_INT16 = np.iinfo(np.int16)


def write_flow(path: Path, flow: np.ndarray) -> None:
    """Flow (T, H, W, 2) pixels, quantised to FLOW_PX_PER_UNIT."""
    units = np.clip(np.rint(np.asarray(flow, np.float64) / FLOW_PX_PER_UNIT), _INT16.min, _INT16.max)
    save_npz(path, level=1, flow=units.astype(np.int16), px_per_unit=np.float64(FLOW_PX_PER_UNIT))


def read_flow(path: Path) -> np.ndarray:
    """(T, H, W, 2) float32 pixels."""
    with np.load(path) as f:
        return (f["flow"].astype(np.float32) * np.float32(f["px_per_unit"]))


@dataclass
class Tracks:
    """positions (N, T, 2) float32 pixels (x, y); visible (N, T) bool; each point's query frame and position."""

    positions: np.ndarray
    visible: np.ndarray
    query_frame: np.ndarray
    query_xy: np.ndarray

    def save(self, path: Path) -> None:
        save_npz(path, level=1, positions=self.positions.astype(np.float32), visible=self.visible.astype(bool),
                 query_frame=self.query_frame.astype(np.int32), query_xy=self.query_xy.astype(np.float32))

    @classmethod
    def load(cls, path: Path) -> Tracks:
        with np.load(path) as f:
            return cls(f["positions"], f["visible"], f["query_frame"], f["query_xy"])


def write_masks(path: Path, masks: np.ndarray) -> None:
    save_npz(path, level=1, mask=np.asarray(masks, bool))


def read_masks(path: Path) -> np.ndarray:
    """(T+1, H, W) bool."""
    with np.load(path) as f:
        return f["mask"].astype(bool)


def require_file(path: Path, what: str, command: str) -> Path:
    if not path.is_file():
        raise NjfError(f"{path} is missing ({what}); run `{command}` to make it")
    return path
