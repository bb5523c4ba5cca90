"""The stage `njf track`, one unit per (robot episode, camera).

Reads the capture, the flow of extract-flow (to predict each step) and the masks of segment
(to sample query points on the robot), and writes ``tracks/<episode>/<camera>.npz``.
See docs/format.md and docs/motion.md.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.motion.flow import gray
from njf_data.motion.storage import camera_frames, episode_camera_units, flow_file, mask_file, read_flow, \
    read_masks, split_unit, tracks_file
from njf_data.motion.tracking import TrackParams, sample_queries, track_points
from njf_data.progress import Progress
from njf_data.stages import RunResult, Stage, UnitContext, register, run_stage


def read_queries(path: Path, camera_ids: list[str]) -> dict[str, list[list[float]]]:
    """A queries file: JSON ``{camera_id: [[t, x, y], ...]}``, or one list for every camera."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise NjfError(f"cannot read queries file {path} ({e}); give JSON {{camera: [[t, x, y], ...]}}") from None
    per_camera = raw if isinstance(raw, dict) else {c: raw for c in camera_ids}
    for camera, rows in per_camera.items():
        if camera not in camera_ids:
            raise NjfError(f"{path}: camera {camera!r} is not in the dataset ({', '.join(camera_ids)})")
        if not isinstance(rows, list) or not all(isinstance(r, list) and len(r) == 3 for r in rows):
            raise NjfError(f"{path}: queries of camera {camera!r} must be a list of [t, x, y]")
    return {c: [[int(r[0]), float(r[1]), float(r[2])] for r in rows] for c, rows in per_camera.items()}


def _unit_rng(params: Mapping[str, Any], unit: str) -> np.random.Generator:
    return np.random.default_rng([params["seed"], *unit.encode()])


def compute_track_unit(ctx: UnitContext) -> dict:
    episode, camera = split_unit(ctx.unit)
    params = ctx.params
    track_params = TrackParams(**{k: params[k] for k in TrackParams.__dataclass_fields__})
    frames = camera_frames(ctx.dataset_root, episode, camera)
    gray_frames = np.stack([gray(f.rgb) for f in frames])
    flow = read_flow(ctx.input(flow_file(episode, camera)))
    masks = read_masks(ctx.input(mask_file(episode, camera)))
    given = (params.get("queries") or {}).get(camera)
    if given is not None:
        queries = np.array(given, np.float64).reshape(-1, 3)
        if len(queries) and not ((queries[:, 0] >= 0) & (queries[:, 0] < len(frames))).all():
            raise NjfError(f"queries of camera {camera} name frames outside 0..{len(frames) - 1}")
        query_frame, query_xy = queries[:, 0].astype(np.int32), queries[:, 1:].astype(np.float32)
    else:
        query_xy = sample_queries(masks[0], track_params, _unit_rng(params, ctx.unit))
        query_frame = np.zeros(len(query_xy), np.int32)
    tracks = track_points(gray_frames, flow, query_frame, query_xy, track_params, masks)
    tracks.save(ctx.output(tracks_file(episode, camera)))
    return {"points": int(len(query_xy)), "queries": "given" if given is not None else "sampled on the mask",
            "visible_fraction": round(float(tracks.visible.mean()), 4) if len(query_xy) else 0.0}


TRACK = register(Stage("track", 1, ("capture", "extract-flow", "segment"), episode_camera_units,
                       compute_track_unit, "long-term point tracks per camera and episode", "njf track"))


def track_params(points: int = TrackParams.points, fb_px: float = TrackParams.fb_px,
                 queries: dict | None = None, seed: int = 0, method: str = TrackParams.method) -> dict[str, Any]:
    if points < 1:
        raise NjfError(f"--points must be at least 1, got {points}")
    if method not in ("flow", "lk"):
        raise NjfError(f"unknown tracking method {method!r}; choose flow or lk")
    params = {**TrackParams(method=method, points=points, fb_px=fb_px, seed=seed).to_json(), "queries": queries}
    return params


def run_track(dataset: Dataset, params: Mapping[str, Any], *, force: bool = False, workers: int = 1,
              progress: Progress | None = None) -> RunResult:
    return run_stage(dataset, TRACK, params, force=force, workers=workers, progress=progress)
