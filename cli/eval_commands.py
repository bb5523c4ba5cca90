"""`njf eval-depth-flow` and `njf visualize`: how good a trained run is, in numbers and pictures."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from njf_cli.common import AppContext, json_option, print_json

run_argument = click.argument("run", type=click.Path(path_type=Path, file_okay=False, exists=True))
dataset_option = click.option("--dataset", type=click.Path(path_type=Path, file_okay=False),
                              help="The dataset the run was trained on (default: the one model.json names).")


def _ratios(ctx, param, value: str | None):
    if value is None:
        return None
    try:
        ratios = tuple(float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not a comma-separated list of ratios, e.g. 0,0.2,0.4") from None
    if any(not 0 <= r <= 0.95 for r in ratios):
        raise click.BadParameter("mask ratios must lie in [0, 0.95]")
    return ratios


@click.command("eval-depth-flow")
@run_argument
@dataset_option
@click.option("--split", type=click.Choice(["test", "train"]), default="test", help="Which split to evaluate.")
@click.option("--views", type=click.Choice(["all", "input"]), default="all",
              help="Render each input view into every camera, or only into itself.")
@click.option("--max-samples", type=click.IntRange(min=1), help="Evaluate N samples spread evenly over the split.")
@click.option("--step", "checkpoint_step", type=click.IntRange(min=1),
              help="Evaluate the checkpoint saved at this step (default: the latest).")
@click.option("--occlusion-sweep", is_flag=True, help="Also measure depth error vs black-patch mask ratio "
              "(Extended Data Fig. 6) and plot it.")
@click.option("--ratios", callback=_ratios, help="Mask ratios of the sweep [default: 0,0.1,...,0.6].")
@click.option("--seed", type=int, default=0, help="Seed of the patch placement.")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False),
              help="Folder for metrics.json, metrics.md and the plot (default: RUN).")
@click.option("--quiet", is_flag=True, help="No progress output.")
@json_option
@click.pass_obj
def eval_depth_flow(app: AppContext, run: Path, dataset: Path | None, split: str, views: str, max_samples: int | None,
                    checkpoint_step: int | None, occlusion_sweep: bool, ratios, seed: int, out: Path | None, quiet: bool, as_json: bool) -> None:
    """Depth, flow and Jacobian errors of RUN on held-out data (Extended Data Table 2)."""
    from njf_model.evaluate import SWEEP_RATIOS, EvalOptions, evaluate
    from njf_model.evaluate_report import TABLE_HEADER, outside_box_line, precision_line, table_rows, write_report

    if ratios is not None and not occlusion_sweep:
        raise click.UsageError("--ratios needs --occlusion-sweep")
    options = EvalOptions(split=split, views=views, max_samples=max_samples, seed=seed,
                          occlusion_ratios=(ratios or SWEEP_RATIOS) if occlusion_sweep else None)

    def progress(done: int, total: int) -> None:
        if not quiet and not as_json:
            click.echo(f"eval: sample {done}/{total}", err=True)

    document = evaluate(run, dataset, options, progress=progress, checkpoint_step=checkpoint_step)
    paths = write_report(document, out or run)
    if as_json:
        print_json(document)
        return
    table = Table(title=f"{document['split']} split: {document['samples']} samples, {document['images']} images")
    for column in TABLE_HEADER:
        table.add_column(column)
    for row in table_rows(document):
        table.add_row(*row)
    console = app.console
    console.print(table)
    for line in (precision_line(document), outside_box_line(document)):
        if line:
            console.print(line)
    if document["jacobian"]:
        j = document["jacobian"]
        console.print(f"marker Jacobians ({j['markers']} markers): relative Frobenius error "
                      f"{j['relative_frobenius']['mean']:.3f}, cosine {j['cosine']['mean']:.3f}")
    for row in document["occlusion_sweep"] or []:
        console.print(f"mask ratio {row['ratio']:.2f}: depth {row['depth_all_mm']['mean']:.2f} mm all, "
                      f"{row['depth_robot_mm']['mean'] or float('nan'):.2f} mm robot")
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))


def _sample(ctx, param, value: str):
    episode, sep, step = value.rpartition(":")
    if not sep or not episode or not step.isdigit():
        raise click.BadParameter(f"{value!r} is not EPISODE:STEP, e.g. episode-0003:4")
    return episode, int(step)


@click.command()
@run_argument
@click.option("--sample", callback=_sample, required=True, metavar="EPISODE:STEP",
              help="The shard sample to show, e.g. episode-0003:4.")
@click.option("--camera", help="The input camera (default: the first).")
@dataset_option
@click.option("--out", type=click.Path(path_type=Path, file_okay=False),
              help="Folder for the pictures (default: RUN/visualize/EPISODE-STEP-CAMERA).")
@json_option
@click.pass_obj
def visualize(app: AppContext, run: Path, sample: tuple[str, int], camera: str | None, dataset: Path | None,
              out: Path | None, as_json: bool) -> None:
    """Pictures of one sample through RUN: Jacobian field, motion, depth, and a PLY point cloud."""
    from njf_model.visualize import visualize as make_pictures

    paths = make_pictures(run, sample[0], sample[1], camera, dataset, out)
    if as_json:
        print_json(paths)
    else:
        app.console.print("wrote " + ", ".join(paths.values()))


def register(group: click.Group) -> None:
    group.add_command(eval_depth_flow)
    group.add_command(visualize)
