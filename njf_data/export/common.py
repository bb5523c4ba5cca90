"""What every export needs: the cameras (from a chosen source), the frames, an atomic output."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from njf_data.capture import EpisodeReader, Observation
from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.jsonio import read_json

CAMERA_SOURCES = ("calibration", "groundtruth")
EXPORTS_DIR = "exports"  # inside the dataset by default; not part of the format, no stage reads it


@dataclass(frozen=True)
class PosedCamera:
    """A camera's intrinsics and pose: OpenCV optical frame, pixel centres at integers."""

    camera_id: str
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    distortion: np.ndarray  # (5,) plumb_bob
    world_from_camera: np.ndarray  # (4, 4), metres


def posed_cameras(dataset: Dataset, source: str, episode: str) -> dict[str, PosedCamera]:
    """The cameras as `njf calibrate` solved them, or (sim only) as the sim placed them."""
    if source == "calibration":
        path = dataset.path("calibration/cameras.json")
        if not path.is_file():
            raise NjfError(f"{dataset.root} is not calibrated ({path} is missing): run `njf calibrate`, or for a sim "
                           "capture use --camera-source groundtruth")
        cameras = read_json(path, "cameras.schema.json")["cameras"]
    elif source == "groundtruth":
        path = dataset.path(f"groundtruth/{episode}/cameras.json")
        if not path.is_file():
            raise NjfError(f"{path} is missing: --camera-source groundtruth needs a sim capture with ground truth")
        cameras = read_json(path)["cameras"]
    else:
        raise NjfError(f"unknown camera source {source!r}; choose one of {', '.join(CAMERA_SOURCES)}")
    return {c["id"]: PosedCamera(c["id"], int(c["width"]), int(c["height"]), np.asarray(c["K"], dtype=np.float64),
                                 np.asarray(c.get("distortion", [0.0] * 5), dtype=np.float64),
                                 np.asarray(c["world_from_camera"], dtype=np.float64)) for c in cameras}


def robot_episode(dataset: Dataset, episode: str | None) -> str:
    """The named robot episode, or the first one."""
    episodes = [e.id for e in dataset.manifest.episodes_of("robot")]
    if not episodes:
        raise NjfError(f"{dataset.root} has no robot episodes to export")
    if episode is None:
        return episodes[0]
    if episode not in episodes:
        raise NjfError(f"{dataset.root} has no robot episode {episode!r} (it has {', '.join(episodes)})")
    return episode


def read_observations(dataset: Dataset, episode: str, steps: Sequence[int]) -> dict[int, Observation]:
    """The observations ``steps`` of ``episode`` (each 0..T)."""
    spec = next(e for e in dataset.manifest.episodes if e.id == episode)
    bad = [s for s in steps if not 0 <= s < spec.observations]
    if bad:
        raise NjfError(f"{episode} has observations 0..{spec.observations - 1}; step {bad[0]} is not one of them")
    wanted, found = set(steps), {}
    with EpisodeReader(dataset.path(spec.file)) as reader:
        for observation in reader.observations():
            if observation.index in wanted:
                found[observation.index] = observation
    return found


@contextmanager
def atomic_directory(out: Path, marker: str) -> Iterator[Path]:
    """A staging folder that replaces ``out`` when the block succeeds, and vanishes when it fails.

    An existing ``out`` is replaced only if it holds ``marker`` (an earlier export), so an
    export never deletes a folder it did not write.
    """
    out = Path(out)
    if out.exists() and not (out / marker).is_file():
        raise NjfError(f"{out} exists and is not an earlier export (no {marker}); choose another --out")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield staging
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out, old)
            os.replace(staging, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
