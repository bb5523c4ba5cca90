"""`njf shard`: training tuples in WebDataset shards, with their index."""

from __future__ import annotations

from pathlib import Path

import click

from njf_cli.common import AppContext, dataset_argument, json_option, print_json, stage_options
from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.progress import make_progress
from njf_data.shards.stage import SHARD, SHARD_INDEX
from njf_data.stages import run_stage


def _resolution(ctx: click.Context, param: click.Parameter, value: str) -> list[int]:
    try:
        width, height = (int(v) for v in value.lower().split("x"))
        if width < 1 or height < 1:
            raise ValueError
    except ValueError:
        raise click.BadParameter(f"{value!r} is not WIDTHxHEIGHT, e.g. 128x96") from None
    return [width, height]


@click.command()
@dataset_argument
@click.option("--resolution", default="128x96", callback=_resolution,
              help="Training resolution WIDTHxHEIGHT (same aspect ratio as the capture).")
@click.option("--input-scale", type=click.FloatRange(1), default=1.0, show_default=True,
              help="Also keep every view at this times the resolution (at most the capture's), for the encoder's "
                   "crop of the input view to zoom into; 1 keeps none.")
@click.option("--test-fraction", type=click.FloatRange(0, 1, max_open=True), default=0.2,
              help="Fraction of episodes held out for testing (whole episodes).")
@click.option("--split-seed", type=int, default=0, help="Seed of the train/test split.")
@click.option("--shard-size-mb", type=click.FloatRange(0, min_open=True), default=256.0,
              help="Target size of one shard file.")
@click.option("--camera-source", type=click.Choice(["calibration", "groundtruth"]), default="calibration",
              help="Camera poses and intrinsics: `njf calibrate`'s, or the sim's truth (an oracle).")
@click.option("--flow-source", type=click.Choice(["extract-flow", "groundtruth"]), default="extract-flow",
              help="Flow: `njf extract-flow`'s, or the sim's exact flow (an oracle).")
@click.option("--mask-source", type=click.Choice(["segment", "groundtruth"]), default="segment",
              help="Robot masks: `njf segment`'s, or the sim's segmentation (an oracle).")
@stage_options
@json_option
@click.pass_obj
def shard(app: AppContext, dataset: Path, resolution: list[int], input_scale: float, test_fraction: float,
          split_seed: int, shard_size_mb: float, camera_source: str, flow_source: str, mask_source: str, force: bool,
          workers: int, quiet: bool, as_json: bool) -> None:
    """Write DATASET's training tuples (the paper's equation 1) into shards/ with shards/index.json."""
    opened = Dataset.open(dataset)
    if not opened.manifest.episodes_of("robot"):
        raise NjfError(f"{opened.root} has no robot episodes to shard; capture some first")
    params = {"resolution": resolution, "input_scale": input_scale, "test_fraction": test_fraction,
              "split_seed": split_seed, "shard_size_mb": shard_size_mb, "camera_source": camera_source,
              "flow_source": flow_source, "mask_source": mask_source}
    progress = make_progress(quiet or as_json)
    shards = run_stage(opened, SHARD, params, force=force, workers=workers, progress=progress)
    index = run_stage(opened, SHARD_INDEX, {}, force=force, progress=progress)
    if as_json:
        print_json({"dataset": str(opened.root), "shard": shards.to_json(), "index": index.to_json()})
    else:
        app.console.print(f"wrote {shards.computed} shards ({shards.skipped} already done) and "
                          f"{opened.root / 'shards/index.json'} in {shards.seconds + index.seconds:.1f}s")


def register(group: click.Group) -> None:
    group.add_command(shard)
