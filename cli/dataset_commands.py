"""`njf info`, `njf status`, `njf validate`: look at a dataset without changing it."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from njf_cli.common import AppContext, dataset_argument, json_option, print_json
from njf_data import pipeline  # noqa: F401 - registers the pipeline's stages for `njf status`
from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.stages import dataset_status
from njf_data.validate import validate_dataset

_STATE_STYLE = {"done": "green", "partial": "yellow", "stale": "red", "missing": "dim"}


@click.command()
@dataset_argument
@json_option
@click.pass_obj
def info(app: AppContext, dataset: Path, as_json: bool) -> None:
    """Summarise a dataset's manifest: robot, commands, cameras, episodes."""
    summary = Dataset.open(dataset).summary()
    if as_json:
        print_json(summary)
        return
    console = app.console
    console.print(f"[bold]{summary['name']}[/bold]  ({summary['path']}, format {summary['format_version']}, "
                  f"created {summary['created_at']})")
    console.print(f"robot [bold]{summary['robot']}[/bold] ({summary['robot_source']}), "
                  f"{summary['episodes']} episodes, {summary['steps']} steps, "
                  f"{summary['calibration_views']} calibration views, world frame: {summary['world_frame']}")
    commands = Table("command", "unit", "safe min", "safe max", title="commands")
    for c in summary["commands"]:
        commands.add_row(c["name"], c["unit"], f"{c['safe_min']:.4g}", f"{c['safe_max']:.4g}")
    console.print(commands)
    cameras = Table("camera", "width", "height", title="cameras")
    for c in summary["cameras"]:
        cameras.add_row(c["id"], str(c["width"]), str(c["height"]))
    console.print(cameras)


@click.command()
@dataset_argument
@json_option
@click.pass_obj
def status(app: AppContext, dataset: Path, as_json: bool) -> None:
    """Show every stage as done, partial (n of m), stale or missing."""
    statuses = dataset_status(Dataset.open(dataset))
    if as_json:
        print_json([s.to_json() for s in statuses])
        return
    table = Table("stage", "state", "units", "why")
    for s in statuses:
        units = f"{s.done}/{s.total}" if s.state != "missing" else "-"
        table.add_row(s.name, f"[{_STATE_STYLE[s.state]}]{s.state}[/]", units, s.reason)
    app.console.print(table)


@click.command()
@dataset_argument
@json_option
@click.option("--no-hashes", is_flag=True, help="Check file sizes only, not their sha256.")
@click.option("--no-captures", is_flag=True, help="Do not decode the capture MCAP files.")
@click.pass_obj
def validate(app: AppContext, dataset: Path, as_json: bool, no_hashes: bool, no_captures: bool) -> None:
    """Check the manifest, stage records and files against their schemas and records."""
    report = validate_dataset(dataset, check_hashes=not no_hashes, read_captures=not no_captures)
    if as_json:
        print_json(report.to_json())
    else:
        for problem in report.problems:
            click.echo(f"problem: {problem}", err=True)
        checked = ", ".join(f"{n} {what.replace('_', ' ')}" for what, n in report.checked.items())
        if report.ok:
            app.console.print(f"[green]valid[/green]: {report.dataset} ({checked})")
    if not report.ok:
        raise NjfError(f"{report.dataset} has {len(report.problems)} problem(s); the first: {report.problems[0]}")


def register(group: click.Group) -> None:
    for command in (info, status, validate):
        group.add_command(command)
