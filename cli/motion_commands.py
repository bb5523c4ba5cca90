"""`njf extract-flow`, `njf segment`, `njf track` and `njf eval-motion`."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from njf_cli.common import AppContext, dataset_argument, json_option, print_json, stage_options
from njf_data.dataset import Dataset
from njf_data.masks.stage import run_segment, segment_params
from njf_data.masks.segment import SegmentParams
from njf_data.motion.flow import BACKGROUND_MODES, DEFAULT_BACKGROUND, DEFAULT_METHOD, DIS_PRESETS, FLOW_METHODS, \
    flow_params
from njf_data.motion.stages import run_extract_flow
from njf_data.motion.track_stage import read_queries, run_track, track_params
from njf_data.motion.tracking import TrackParams
from njf_data.progress import make_progress
from njf_data.stages import RunResult


def _report(app: AppContext, what: str, dataset: Dataset, result: RunResult, as_json: bool, extra: dict) -> None:
    if as_json:
        print_json({"dataset": str(dataset.root), **extra, **result.to_json()})
    else:
        app.console.print(f"{what}: {result.computed} units computed ({result.skipped} already done) in "
                          f"{dataset.root} in {result.seconds:.1f}s")


@click.command("extract-flow")
@dataset_argument
@click.option("--method", type=click.Choice(FLOW_METHODS), default=DEFAULT_METHOD,
              help="dis: OpenCV DIS; farneback; raft: torchvision RAFT with local weights; "
                   "groundtruth: the sim's exact flow (an oracle, marked so in the record).")
@click.option("--preset", type=click.Choice(list(DIS_PRESETS)), default=None,
              help="DIS preset (--method dis only)  [default: fine]")
@click.option("--raft-weights", type=click.Path(dir_okay=False), default=None,
              help="A local torchvision RAFT weights file (--method raft).")
@click.option("--raft-model", type=click.Choice(["large", "small"]), default="large",
              help="Which RAFT the weights are for (--method raft).")
@click.option("--background", type=click.Choice(BACKGROUND_MODES), default=DEFAULT_BACKGROUND, show_default=True,
              help="masked: paint black what depth shows to be static background before estimating the flow "
                   "(thin moving links are found far better); kept: the raw frames.")
@stage_options
@json_option
@click.pass_obj
def extract_flow(app: AppContext, dataset: Path, method: str, preset: str | None, raft_weights: str | None,
                 raft_model: str, background: str, force: bool, workers: int, quiet: bool, as_json: bool) -> None:
    """Dense optical flow t -> t+1 for every camera and step of DATASET, at capture resolution."""
    params = flow_params(method, preset, raft_weights, raft_model, background)
    ds = Dataset.open(dataset)
    result = run_extract_flow(ds, params, force=force, workers=workers, progress=make_progress(quiet or as_json))
    _report(app, "extract-flow", ds, result, as_json, {"params": params})


@click.command("segment")
@dataset_argument
@click.option("--motion-px", type=click.FloatRange(min=0), default=SegmentParams.motion_px,
              help="Flow magnitude (px) that makes a pixel a motion seed.")
@click.option("--height-m", type=click.FloatRange(min=0), default=SegmentParams.height_m,
              help="Height above the support plane (m) that counts as robot, at least.")
@stage_options
@json_option
@click.pass_obj
def segment(app: AppContext, dataset: Path, motion_px: float, height_m: float, force: bool, workers: int,
            quiet: bool, as_json: bool) -> None:
    """A robot mask for every observation of DATASET, from its motion (extract-flow) and depth."""
    params = segment_params(motion_px=motion_px, height_m=height_m)
    ds = Dataset.open(dataset)
    result = run_segment(ds, params, force=force, workers=workers, progress=make_progress(quiet or as_json))
    _report(app, "segment", ds, result, as_json, {"params": params})


@click.command("track")
@dataset_argument
@click.option("--method", "track_method", type=click.Choice(["flow", "lk"]), default=TrackParams.method,
              help="flow: chain the extract-flow flow; lk: refine it with Lucas-Kanade and a forward-backward check.")
@click.option("--points", type=click.IntRange(min=1), default=TrackParams.points,
              help="Query points sampled on the robot mask of the first frame, per camera and episode.")
@click.option("--queries", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="JSON {camera: [[t, x, y], ...]} (or one list for every camera) instead of sampled points.")
@click.option("--fb-threshold", type=click.FloatRange(min=0, min_open=True), default=TrackParams.fb_px,
              help="Forward-backward error (px) above which a point is not visible (--method lk).")
@click.option("--seed", type=int, default=0, help="Seed of the query sampling.")
@stage_options
@json_option
@click.pass_obj
def track(app: AppContext, dataset: Path, track_method: str, points: int, queries: Path | None, fb_threshold: float, seed: int,
          force: bool, workers: int, quiet: bool, as_json: bool) -> None:
    """Long-term point tracks with visibility for every camera and episode of DATASET."""
    ds = Dataset.open(dataset)
    given = read_queries(queries, ds.manifest.camera_ids) if queries else None
    params = track_params(points, fb_threshold, given, seed, track_method)
    result = run_track(ds, params, force=force, workers=workers, progress=make_progress(quiet or as_json))
    _report(app, "track", ds, result, as_json, {"points": points, "queries": str(queries) if queries else None})


def _fmt(value: object, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


@click.command("eval-motion")
@dataset_argument
@json_option
@click.pass_obj
def eval_motion(app: AppContext, dataset: Path, as_json: bool) -> None:
    """Score DATASET's flow, tracks and masks against the sim's ground truth (sim datasets only)."""
    from njf_data.motion.evaluate import evaluate_motion

    report = evaluate_motion(dataset)
    if as_json:
        print_json(report)
        return
    oracle = " (ORACLE: ground-truth flow)" if report["flow_oracle"] else ""
    table = Table("camera", "flow EPE robot px", "EPE all px", ">3px robot", "track PA", "occl. acc.", "AJ",
                  "mask IoU", title=f"motion vs ground truth, flow method {report['flow_method']}{oracle}")
    rows = list(report["per_camera"].items()) + [("all", report)]
    for name, r in rows:
        table.add_row(name, _fmt(r["flow_epe_robot_px"]), _fmt(r["flow_epe_all_px"], 4),
                      _fmt(r["flow_outlier_rate_robot"]), _fmt(r["track_position_accuracy"]),
                      _fmt(r["track_occlusion_accuracy"]), _fmt(r["track_average_jaccard"]), _fmt(r["mask_iou"]))
    app.console.print(table)


def register(group: click.Group) -> None:
    for command in (extract_flow, segment, track, eval_motion):
        group.add_command(command)
