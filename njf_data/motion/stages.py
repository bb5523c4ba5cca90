"""The stage `njf extract-flow`, one unit per (robot episode, camera).

Reads the capture (or, for the ``groundtruth`` oracle, the sim's ground truth) and writes
``flow/<episode>/<camera>.npz``. See docs/format.md and docs/motion.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from njf_data.dataset import GROUNDTRUTH_DIR, Dataset
from njf_data.errors import NjfError
from njf_data.motion.flow import background_masks, make_estimator, masked_flow
from njf_data.motion.storage import camera_frames, episode_camera_units, flow_file, split_unit, write_flow
from njf_data.progress import Progress
from njf_data.stages import RunResult, Stage, UnitContext, register, run_stage


def groundtruth_flow(dataset_root: Path, episode: str, camera: str, steps: int) -> np.ndarray:
    """(T, H, W, 2) the sim's exact forward flow of one camera (0 off the robot)."""
    flows = []
    for t in range(steps):
        with np.load(Path(dataset_root) / GROUNDTRUTH_DIR / episode / f"obs-{t:06d}.npz") as truth:
            flows.append(truth["flow"][list(truth["camera_ids"]).index(camera)])
    return np.stack(flows).astype(np.float32)


def compute_flow_unit(ctx: UnitContext) -> dict:
    episode, camera = split_unit(ctx.unit)
    masks = None
    if ctx.params["method"] == "groundtruth":
        steps = next(e.steps for e in ctx.dataset().manifest.episodes if e.id == episode)
        flow = groundtruth_flow(ctx.dataset_root, episode, camera, steps)
    else:
        estimate = make_estimator(ctx.params)
        frames = camera_frames(ctx.dataset_root, episode, camera)
        rgb = [f.rgb for f in frames]
        if ctx.params.get("background") == "masked":
            masks = background_masks(np.stack([f.depth_m for f in frames]), frames[0].calibration.K,
                                     ctx.params["foreground_margin_px"])
        if masks is not None:
            painted, static = masks
            flow = np.stack([masked_flow(estimate, rgb[t], rgb[t + 1], painted[t], painted[t + 1], static[t])
                             for t in range(len(rgb) - 1)])
        else:
            flow = np.stack([estimate(a, b) for a, b in zip(rgb[:-1], rgb[1:])])
    write_flow(ctx.output(flow_file(episode, camera)), flow)
    magnitude = np.hypot(flow[..., 0], flow[..., 1])
    info = {"pairs": len(flow), "oracle": bool(ctx.params["oracle"]),
            "mean_flow_px": round(float(magnitude.mean()), 4), "max_flow_px": round(float(magnitude.max()), 3)}
    if ctx.params.get("background") == "masked":
        # False: nothing stood out of the background by depth in this camera, so its raw frames were used.
        info["background_masked"] = masks is not None
    return info


FLOW = register(Stage("extract-flow", 1, ("capture",), episode_camera_units, compute_flow_unit,
                      "dense optical flow t -> t+1 per camera and step", "njf extract-flow"))


def run_extract_flow(dataset: Dataset, params: Mapping[str, Any], *, force: bool = False, workers: int = 1,
                     progress: Progress | None = None) -> RunResult:
    """Run extract-flow with ``params`` from :func:`njf_data.motion.flow.flow_params`."""
    if params["method"] == "groundtruth" and not dataset.path(GROUNDTRUTH_DIR).is_dir():
        raise NjfError(f"--method groundtruth is an oracle for sim datasets, and {dataset.root} has no "
                       f"{GROUNDTRUTH_DIR}/; choose --method dis")
    return run_stage(dataset, FLOW, params, force=force, workers=workers, progress=progress)
