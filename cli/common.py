"""Pieces every command shares: the context object, common options, output helpers."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import click
from rich.console import Console


@dataclass
class AppContext:
    """Built by the root group and passed to every command."""

    debug: bool = False
    argv: tuple[str, ...] = ()

    @property
    def command_line(self) -> str:
        """The command as the user typed it, for provenance."""
        return " ".join(("njf",) + self.argv)

    @property
    def console(self) -> Console:
        return Console()


def dataset_argument(func: Callable) -> Callable:
    return click.argument("dataset", type=click.Path(path_type=Path, file_okay=False))(func)


def json_option(func: Callable) -> Callable:
    return click.option("--json", "as_json", is_flag=True, help="Print the report as JSON on stdout.")(func)


def stage_options(func: Callable) -> Callable:
    """--force, --workers and --quiet, for every command that runs a stage."""
    func = click.option("--quiet", is_flag=True, help="No progress output.")(func)
    func = click.option("--workers", type=click.IntRange(min=1), default=1,
                        help="Compute units in this many processes.")(func)
    func = click.option("--force", is_flag=True, help="Recompute every unit, even those already committed.")(func)
    return func


def print_json(value: Any) -> None:
    click.echo(json.dumps(value, indent=2))
