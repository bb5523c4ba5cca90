"""The stage `njf segment`: a robot mask for every observation, one unit per (episode, camera).

Reads the capture (depth, intrinsics, colour) and the flow of extract-flow; writes
``masks/<episode>/<camera>.npz`` (docs/format.md). No human input, no model weights.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.masks.segment import SegmentParams, segment_episode
from njf_data.motion.storage import camera_frames, episode_camera_units, flow_file, mask_file, read_flow, \
    split_unit, write_masks
from njf_data.progress import Progress
from njf_data.stages import RunResult, Stage, UnitContext, register, run_stage


def compute_segment_unit(ctx: UnitContext) -> dict:
    episode, camera = split_unit(ctx.unit)
    frames = camera_frames(ctx.dataset_root, episode, camera)
    flow = read_flow(ctx.input(flow_file(episode, camera)))
    params = SegmentParams(**{k: ctx.params[k] for k in SegmentParams.__dataclass_fields__})
    masks, info = segment_episode(np.stack([f.rgb for f in frames]), np.stack([f.depth_m for f in frames]),
                                  frames[0].calibration.K, flow, params)
    write_masks(ctx.output(mask_file(episode, camera)), masks)
    return info


SEGMENT = register(Stage("segment", 1, ("capture", "extract-flow"), episode_camera_units, compute_segment_unit,
                         "robot masks of every observation, from motion and depth", "njf segment"))


def segment_params(**overrides: Any) -> dict[str, Any]:
    try:
        return SegmentParams(**{k: v for k, v in overrides.items() if v is not None}).to_json()
    except TypeError as e:
        raise NjfError(f"bad segment parameter: {e}") from None


def run_segment(dataset: Dataset, params: Mapping[str, Any], *, force: bool = False, workers: int = 1,
                progress: Progress | None = None) -> RunResult:
    return run_stage(dataset, SEGMENT, params, force=force, workers=workers, progress=progress)
