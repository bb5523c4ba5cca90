"""`njf calibrate` and `njf eval-calibration`: the rig's cameras from the calibration session."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from njf_cli.common import AppContext, dataset_argument, json_option, print_json, stage_options
from njf_data.calibration.report import TABLE_HEADER, table_rows
from njf_data.calibration.stage import CAMERAS_FILE, run_calibration
from njf_data.dataset import Dataset
from njf_data.progress import make_progress


@click.command("calibrate")
@dataset_argument
@click.option("--board", "board_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="A JSON board spec to use instead of the manifest's (see docs/calibration.md).")
@click.option("--refine-intrinsics", is_flag=True,
              help="Estimate K and distortion from the board views instead of trusting the capture's.")
@click.option("--allow-missing", is_flag=True,
              help="Leave out cameras that see the board too little, instead of failing.")
@stage_options
@json_option
@click.pass_obj
def calibrate(app: AppContext, dataset: Path, board_file: Path | None, refine_intrinsics: bool,
              allow_missing: bool, force: bool, workers: int, quiet: bool, as_json: bool) -> None:
    """Calibrate DATASET's cameras from its calibration session: board detection, PnP, bundle adjustment.

    Writes calibration/cameras.json (per camera K, distortion, world_from_camera and
    reprojection errors), a reprojection picture per camera and pictures of the rig.
    """
    opened = Dataset.open(dataset)
    detected, solved, document = run_calibration(
        opened, board_file=board_file, refine_intrinsics=refine_intrinsics, allow_missing=allow_missing,
        force=force, workers=workers, progress=make_progress(quiet or as_json))
    if as_json:
        print_json({"dataset": str(opened.root), "stages": [detected.to_json(), solved.to_json()],
                    "summary": document["summary"], "missing_cameras": document["missing_cameras"],
                    "cameras": [{k: c[k] for k in ("id", "views_used", "corners_used", "outliers_rejected",
                                                   "reprojection_error_px")} for c in document["cameras"]]})
        return
    table = Table(*TABLE_HEADER, title=f"calibration of {opened.root}")
    for row in table_rows(document):
        table.add_row(*row)
    app.console.print(table)
    for missing in document["missing_cameras"]:
        app.console.print(f"left out {missing['id']}: {missing['reason']}")
    summary = document["summary"]
    scale = summary["board_scale_from_depth"]
    app.console.print(f"worst camera {summary['worst_camera']}: RMS {summary['rms_reprojection_px']:.3f} px; "
                      f"{summary['board_poses']} board poses, {summary['outliers_rejected']} outliers rejected"
                      + (f"; depth agrees with the board's size to {abs(scale - 1) * 100:.2f}%" if scale else ""))
    skipped = " (unchanged, not recomputed)" if solved.computed == 0 else ""
    app.console.print(f"wrote {opened.path(CAMERAS_FILE)}{skipped}")


@click.command("eval-calibration")
@dataset_argument
@json_option
@click.pass_obj
def eval_calibration(app: AppContext, dataset: Path, as_json: bool) -> None:
    """Compare DATASET's calibration with the sim's ground truth: centre (mm) and rotation (deg) errors."""
    from njf_data.calibration.evaluate import evaluate_calibration

    report = evaluate_calibration(Dataset.open(dataset))
    if as_json:
        print_json(report)
        return
    table = Table("camera", "centre mm", "rotation deg", "focal px", "rms px", title="calibration vs ground truth")
    for c in report["cameras"]:
        table.add_row(c["id"], f"{c['center_error_mm']:.3f}", f"{c['rotation_error_deg']:.4f}",
                      f"{c['focal_error_px']:.3f}", f"{c['rms_reprojection_px']:.3f}")
    app.console.print(table)
    app.console.print(f"median centre error {report['median_center_error_mm']:.3f} mm, median rotation error "
                      f"{report['median_rotation_error_deg']:.4f} deg, worst RMS {report['rms_reprojection_px']:.3f} px")


def register(group: click.Group) -> None:
    group.add_command(calibrate)
    group.add_command(eval_calibration)
