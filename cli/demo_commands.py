"""`njf demo`: the whole pipeline on a bundled sim robot, with a report (njf_model/demo.py)."""

from __future__ import annotations

from pathlib import Path

import click

from njf_cli.common import AppContext, json_option, print_json
from njf_cli.train_commands import TrainProgress
from njf_data.progress import make_progress


@click.command()
@click.option("--robot", type=click.Choice(["finger", "poppy-arm"]), default=None,
              help="The bundled robot  [default: poppy-arm; finger with --quick]")
@click.option("--quick", is_flag=True, help="A small run that finishes in under 10 minutes on two cores.")
@click.option("--out", type=click.Path(path_type=Path, file_okay=False), default=Path("runs/demo"),
              help="Folder for the dataset, the run, the evaluations and report.html; rerun to resume.")
@click.option("--workers", type=click.IntRange(min=1), default=2, help="Processes for the data stages.")
@click.option("--quiet", is_flag=True, help="No progress output.")
@json_option
@click.pass_obj
def demo(app: AppContext, robot: str | None, quick: bool, out: Path, workers: int, quiet: bool, as_json: bool) -> None:
    """Capture, calibrate, extract flow, segment, track, shard, train, evaluate and control a sim robot.

    Ends with OUT/report.html: calibration, motion quality, depth and flow, Jacobian pictures and
    control plots, each with the command that reproduces it. Interrupted? Rerun the same command.
    """
    from dataclasses import replace

    from njf_model.demo import DemoLog, demo_plan, run_demo

    silent = quiet or as_json
    plan = replace(demo_plan(robot, quick), workers=workers)
    log = DemoLog(line=(lambda _: None) if silent else (lambda text: click.echo(f"demo: {text}", err=True)),
                  stage_progress=lambda: make_progress(silent), train_progress=TrainProgress(silent))
    summary = run_demo(out, plan, log=log, command_line=app.command_line)
    if as_json:
        print_json(summary)
    else:
        app.console.print(f"demo finished in {summary['seconds']:.0f}s; open {summary['report']} in a browser")


def register(group: click.Group) -> None:
    group.add_command(demo)
