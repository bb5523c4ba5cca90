"""`njf train`: fit a Neural Jacobian Field to a dataset's shards."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from njf_cli.common import AppContext, dataset_argument, json_option, print_json


class TrainProgress:
    """A rich bar with loss, rays/s and ETA on a terminal; a line per log step otherwise."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.rich = sys.stdout.isatty() and not quiet

    def start(self, step: int, end: int) -> None:
        self.end = end
        if self.rich:
            self.bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rays]} rays/s"),
                                TextColumn("ETA"), TimeRemainingColumn(), console=Console(stderr=True))
            self.bar.start()
            self.task = self.bar.add_task("train", total=end, completed=step, loss="-", rays="-")
        elif not self.quiet:
            click.echo(f"train: from step {step} to {end}", err=True)
        self.last_line = time.monotonic()

    def update(self, step: int, record: dict) -> None:
        if self.rich:
            self.bar.update(self.task, completed=step, loss=f"{record['total']:.4f}", rays=f"{record['rays_per_s']:.0f}")
        elif not self.quiet and (time.monotonic() - self.last_line > 10 or step == self.end):
            self.last_line = time.monotonic()
            click.echo(f"train: step {step}/{self.end} loss {record['total']:.4f} (rgb {record['rgb']:.4f}, "
                       f"depth {record['depth']:.4f}, flow {record['flow']:.3f}) {record['rays_per_s']:.0f} rays/s",
                       err=True)

    def notice(self, text: str) -> None:
        """One line about the run that the user can act on (printed even in the middle of the bar)."""
        if self.rich:
            self.bar.console.print(f"train: {text}", markup=False, highlight=False)
        elif not self.quiet:
            click.echo(f"train: {text}", err=True)

    def finish(self) -> None:
        if self.rich:
            self.bar.stop()


@click.command()
@dataset_argument
@click.option("--out", "run", type=click.Path(path_type=Path, file_okay=False), required=True,
              help="Run folder: config, checkpoints, metrics.")
@click.option("--also", "also", multiple=True, type=click.Path(path_type=Path, file_okay=False), metavar="DATASET",
              help="Train on this dataset's shards too, pooled with DATASET's: another capture of the same robot "
                   "and rig, sharded alike (repeatable).")
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="A TOML, YAML or JSON file of settings, by its suffix (see njf_model/config.py).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override one setting, e.g. --set model.width=96 (repeatable).")
@click.option("--steps", type=click.IntRange(min=1), help="Training steps (overrides the config).")
@click.option("--seed", type=int, help="Seed of every random choice (overrides the config).")
@click.option("--resume", is_flag=True, help="Continue the run in --out exactly where it stopped.")
@click.option("--threads", type=click.IntRange(min=1),
              help="Torch threads for this invocation, also on --resume (overrides the config's `threads`).")
@click.option("--until", type=click.IntRange(min=1), help="Stop (with a checkpoint) at this step; resume later.")
@click.option("--allow-stale", is_flag=True, help="Train even if the shards are stale.")
@click.option("--quiet", is_flag=True, help="No progress output.")
@json_option
@click.pass_obj
def train(app: AppContext, dataset: Path, run: Path, also: tuple[Path, ...], config_file: Path | None,
          overrides: tuple[str, ...],
          steps: int | None, seed: int | None, resume: bool, threads: int | None, until: int | None,
          allow_stale: bool, quiet: bool, as_json: bool) -> None:
    """Train a Neural Jacobian Field on DATASET's shards (and any --also datasets') into the run folder --out."""
    from njf_model.config import load_config
    from njf_model.train import train as run_training

    if resume and (config_file or overrides or steps or seed is not None):
        raise click.UsageError("a resumed run keeps the configuration it was started with; drop "
                               "--config/--set/--steps/--seed (use --until to stop early, --threads for the machine)")
    settings = list(overrides) + ([f"steps={steps}"] if steps else []) + ([f"seed={seed}"] if seed is not None else [])
    config = load_config(config_file, settings)
    summary = run_training(dataset, run, config, resume=resume, until=until, allow_stale=allow_stale,
                           progress=TrainProgress(quiet or as_json), also=also, threads=threads)
    if as_json:
        print_json(summary)
    else:
        app.console.print(f"trained {summary['run']} to step {summary['steps']} in {summary['seconds']:.0f}s; "
                          f"final loss {summary['final_loss'].get('total', float('nan')):.4f}")


def register(group: click.Group) -> None:
    group.add_command(train)
