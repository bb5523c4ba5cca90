"""`njf export nerfstudio|ply`: a dataset in other tools' conventions (converted at the edge)."""

from __future__ import annotations

from pathlib import Path

import click

from njf_cli.common import AppContext, dataset_argument, json_option, print_json
from njf_data.dataset import Dataset

CAMERA_SOURCE = click.option("--camera-source", type=click.Choice(["calibration", "groundtruth"]),
                             default="calibration",
                             help="Camera poses from `njf calibrate`, or the sim's true ones (sim captures only).")
EPISODE = click.option("--episode", default=None, help="Robot episode to export (default: the first).")


@click.group("export")
def export() -> None:
    """Export a dataset for other tools: nerfstudio's transforms.json, PLY point clouds."""


@export.command("nerfstudio")
@dataset_argument
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=None,
              help="Output folder (default: DATASET/exports/nerfstudio); an earlier export there is replaced.")
@EPISODE
@click.option("--step", "steps", type=click.IntRange(min=0), multiple=True,
              help="Observation(s) to export, repeatable (default: 0). Each is another robot pose.")
@CAMERA_SOURCE
@click.option("--mask-source", type=click.Choice(["auto", "segment", "groundtruth", "none"]), default="auto",
              help="Robot masks as mask_path (255 = robot): auto uses `njf segment`'s when they exist.")
@json_option
@click.pass_obj
def export_nerfstudio_command(app: AppContext, dataset: Path, out: Path | None, episode: str | None,
                              steps: tuple[int, ...], camera_source: str, mask_source: str, as_json: bool) -> None:
    """Write transforms.json (OpenGL cameras), images, 16-bit mm depth and masks for nerfstudio."""
    from njf_data.export.nerfstudio import export_nerfstudio

    summary = export_nerfstudio(Dataset.open(dataset), out, episode=episode, steps=steps or (0,),
                                camera_source=camera_source, mask_source=mask_source)
    if as_json:
        print_json(summary)
    else:
        app.console.print(f"wrote {summary['frames']} frames of {summary['episode']} step(s) "
                          f"{', '.join(map(str, summary['steps']))} to {summary['out']}/transforms.json "
                          f"(masks: {summary['mask_source']})")


@export.command("ply")
@dataset_argument
@click.option("--step", type=click.IntRange(min=0), default=0, help="Observation to fuse.")
@click.option("--out", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help="Output file (default: DATASET/exports/<episode>-step-NNNN.ply).")
@EPISODE
@CAMERA_SOURCE
@click.option("--max-depth", type=click.FloatRange(min=0, min_open=True), default=10.0,
              help="Ignore depth beyond this, metres.")
@click.option("--voxel", type=click.FloatRange(min=0), default=0.0,
              help="Thin the cloud to one point per voxel of this size, metres (0: keep every point).")
@click.option("--robot-mask", type=click.Choice(["none", "segment", "groundtruth"]), default="none",
              help="Keep only robot pixels, by these masks.")
@json_option
@click.pass_obj
def export_ply_command(app: AppContext, dataset: Path, step: int, out: Path | None, episode: str | None,
                       camera_source: str, max_depth: float, voxel: float, robot_mask: str, as_json: bool) -> None:
    """Fuse one observation of every camera's depth and colour into a PLY point cloud (world frame, metres)."""
    from njf_data.export.ply import export_ply

    summary = export_ply(Dataset.open(dataset), out, episode=episode, step=step, camera_source=camera_source,
                         max_depth_m=max_depth, voxel_m=voxel, robot_mask=robot_mask)
    if as_json:
        print_json(summary)
    else:
        app.console.print(f"wrote {summary['points']} points of {summary['episode']} step {step} to {summary['out']}")


def register(group: click.Group) -> None:
    group.add_command(export)
