"""`njf capture sim|record|import` and `njf sim robots`.

`sim` and `record` run the same capture protocol (njf_data.capture.protocol) through the
same stage; `sim` only fills in the bundled sim's driver. `import` turns a recording made
by another tool into the same kind of capture.
"""

from __future__ import annotations

import json
from pathlib import Path

import click
from rich.table import Table

from njf_cli.common import AppContext, dataset_argument, json_option, print_json, stage_options
from njf_data.capture.stage import run_capture
from njf_data.errors import NjfError
from njf_data.progress import make_progress

SIM_DRIVER = "njf_data.sim.driver:SimDriver"


@click.group()
def capture() -> None:
    """Record multi-camera RGB-D captures of a robot executing random commands."""


@capture.command("sim")
@dataset_argument
@click.option("--robot", help="A bundled robot (see `njf sim robots`).")
@click.option("--mjcf", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Any MuJoCo MJCF model instead: its actuated joints become the command channels.")
@click.option("--cameras", type=click.IntRange(1, 64), default=12, help="Cameras on the hemisphere rig.")
@click.option("--episodes", type=click.IntRange(min=1), default=10, help="Robot episodes to record.")
@click.option("--steps", type=click.IntRange(min=1), default=20, help="Random command changes per episode.")
@click.option("--width", type=click.IntRange(8, 1920), default=640, help="Image width, pixels.")
@click.option("--height", type=click.IntRange(6, 1440), default=480, help="Image height, pixels.")
@click.option("--seed", type=int, default=0, help="Seed of every random choice; the same seed gives the same bytes.")
@click.option("--calibration-views", type=click.IntRange(min=0), default=10,
              help="Board poses in the calibration session (0: none).")
@click.option("--delta-fraction", type=click.FloatRange(0, 1, min_open=True), default=0.1,
              help="Bound of each random command change, as a fraction of the channel's safe range.")
@click.option("--channels-per-step", type=click.IntRange(min=1), default=None,
              help="Move only this many channels, drawn at random, per command change (default: all).")
@click.option("--depth-noise/--no-depth-noise", default=True, help="RealSense D415-like noise on captured depth.")
@click.option("--jacobian-every", type=click.IntRange(min=0), default=1,
              help="Record ground-truth marker Jacobians every N steps (0: never).")
@click.option("--robot-option", "robot_options", multiple=True, metavar="NAME",
              help="Attach an option the robot's MJCF declares (e.g. payload on hsa-platform); repeatable.")
@stage_options
@json_option
@click.pass_obj
def capture_sim(app: AppContext, dataset: Path, robot: str | None, mjcf: Path | None, cameras: int, episodes: int,
                steps: int, width: int, height: int, seed: int, calibration_views: int, delta_fraction: float,
                channels_per_step: int | None, depth_noise: bool, jacobian_every: int, robot_options: tuple[str, ...],
                force: bool, workers: int, quiet: bool, as_json: bool) -> None:
    """Capture DATASET from the bundled sim, with ground truth for evaluating every later stage."""
    if (robot is None) == (mjcf is None):
        raise click.UsageError("give exactly one of --robot NAME and --mjcf PATH")
    from njf_data.sim.driver import sim_driver_options  # imports MuJoCo; only this command needs it

    options = sim_driver_options(robot, str(mjcf) if mjcf else None, cameras=cameras, width=width, height=height,
                                 depth_noise=depth_noise, jacobian_every=jacobian_every,
                                 robot_options=list(robot_options))
    params = {"driver": SIM_DRIVER, "driver_options": options, "episodes": episodes, "steps": steps, "seed": seed,
              "calibration_views": calibration_views, "delta_fraction": delta_fraction,
              **_channels_per_step(channels_per_step)}
    result_dataset, result = run_capture(dataset, params, command_line=app.command_line, force=force,
                                         workers=workers, progress=make_progress(quiet or as_json))
    summary = {"dataset": str(result_dataset.root), **result.to_json()}
    if as_json:
        print_json(summary)
    else:
        app.console.print(f"captured {result.computed} recordings ({result.skipped} already done) into "
                          f"{result_dataset.root} in {result.seconds:.1f}s")


def _channels_per_step(k: int | None) -> dict:
    """The stage parameter only when asked for: captures made without it keep their parameters."""
    return {} if k is None else {"channels_per_step": k}


def _driver_options(text: str) -> dict:
    """--driver-options: a JSON object, or the path of a JSON file holding one."""
    source = "--driver-options"
    if not text.lstrip().startswith(("{", "[")):
        path = Path(text)
        if not path.is_file():
            raise NjfError(f"--driver-options {text!r} is neither a JSON object nor an existing JSON file")
        text, source = path.read_text(), str(path)
    try:
        options = json.loads(text)
    except json.JSONDecodeError as e:
        raise NjfError(f"{source} is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    if not isinstance(options, dict):
        raise NjfError(f"{source} must be a JSON object of keyword arguments for the driver")
    return options


@capture.command("record")
@dataset_argument
@click.option("--driver", required=True, metavar="MODULE:CLASS",
              help="The rig: a njf_data.capture.CaptureDriver subclass (docs/real-rigs.md).")
@click.option("--driver-options", default="{}", metavar="JSON|FILE",
              help="Keyword arguments for the driver: a JSON object or a JSON file.")
@click.option("--episodes", type=click.IntRange(min=1), default=10, help="Robot episodes to record.")
@click.option("--steps", type=click.IntRange(min=1), default=20, help="Random command changes per episode.")
@click.option("--seed", type=int, default=0, help="Seed of the random commands.")
@click.option("--calibration-views", type=click.IntRange(min=0), default=10,
              help="Board poses in the calibration session (0: none; the driver must define a board).")
@click.option("--delta-fraction", type=click.FloatRange(0, 1, min_open=True), default=0.1,
              help="Bound of each random command change, as a fraction of the channel's safe range.")
@click.option("--channels-per-step", type=click.IntRange(min=1), default=None,
              help="Move only this many channels, drawn at random, per command change (default: all).")
@stage_options
@json_option
@click.pass_obj
def capture_record(app: AppContext, dataset: Path, driver: str, driver_options: str, episodes: int, steps: int,
                   seed: int, calibration_views: int, delta_fraction: float, channels_per_step: int | None,
                   force: bool, workers: int, quiet: bool, as_json: bool) -> None:
    """Capture DATASET from any rig: the protocol drives your CaptureDriver class."""
    params = {"driver": driver, "driver_options": _driver_options(driver_options), "episodes": episodes,
              "steps": steps, "seed": seed, "calibration_views": calibration_views, "delta_fraction": delta_fraction,
              **_channels_per_step(channels_per_step)}
    result_dataset, result = run_capture(dataset, params, command_line=app.command_line, force=force,
                                         workers=workers, progress=make_progress(quiet or as_json))
    if as_json:
        print_json({"dataset": str(result_dataset.root), **result.to_json()})
    else:
        app.console.print(f"recorded {result.computed} recordings ({result.skipped} already done) with {driver} "
                          f"into {result_dataset.root} in {result.seconds:.1f}s")


@capture.command("import")
@click.argument("recordings", nargs=-1, required=True, type=click.Path(path_type=Path, dir_okay=False))
@dataset_argument
@click.option("--mapping", "mapping_file", required=True, type=click.Path(path_type=Path, dir_okay=False),
              help="Topic mapping (JSON, or TOML for a .toml file, YAML for .yaml/.yml; schemas/import-mapping.schema.json).")
@stage_options
@json_option
@click.pass_obj
def capture_import(app: AppContext, recordings: tuple[Path, ...], dataset: Path, mapping_file: Path, force: bool,
                   workers: int, quiet: bool, as_json: bool) -> None:
    """Import RECORDINGS (ROS 2 bags in MCAP or Foxglove MCAP), one robot episode each, into DATASET."""
    from njf_data.capture.importer import run_import
    from njf_data.capture.mapping import read_mapping_document

    result_dataset, result, reports = run_import(
        dataset, recordings, read_mapping_document(mapping_file), mapping_source=str(mapping_file),
        command_line=app.command_line, force=force, workers=workers, progress=make_progress(quiet or as_json))
    if as_json:
        print_json({"dataset": str(result_dataset.root), **result.to_json(), "recordings": reports})
        return
    for report in reports:
        app.console.print(f"{report['recording']}: {report['observations']} observations of "
                          f"{report['settled_states']} settled states ({report['dropped_states']} dropped)")
        for reason in report["dropped_reasons"]:
            app.console.print(f"  dropped: {reason}")
        for camera_id, streams in report["frames"].items():
            counts = ", ".join(f"{name} {c['matched']}/{c['total']} matched, {c['unmatched']} unmatched"
                               for name, c in streams.items())
            app.console.print(f"  {camera_id}: {counts}")
    app.console.print(f"imported {result.computed} recordings ({result.skipped} already done) into "
                      f"{result_dataset.root} in {result.seconds:.1f}s")


@click.group()
def sim() -> None:
    """The bundled MuJoCo sim."""


@sim.command("robots")
@json_option
@click.pass_obj
def sim_robots(app: AppContext, as_json: bool) -> None:
    """List the bundled robots with their command channels and safe ranges."""
    from njf_data.sim.model import list_bundled_robots, robot_info

    robots = []
    for name in list_bundled_robots():
        info = robot_info(name)
        robots.append({"name": name, "commands": [
            {"name": n, "unit": "rad" if kind == "hinge" else "m", "safe_min": lo, "safe_max": hi, "drive": drive}
            for n, kind, lo, hi, drive in zip(info["command_names"], info["joint_types"], info["command_low"],
                                               info["command_high"], info["drives"])]})
    if as_json:
        print_json(robots)
        return
    for robot in robots:
        table = Table("command", "unit", "safe min", "safe max", "drive", title=robot["name"])
        for c in robot["commands"]:
            table.add_row(c["name"], c["unit"], f"{c['safe_min']:.4g}", f"{c['safe_max']:.4g}", c["drive"])
        app.console.print(table)


def register(group: click.Group) -> None:
    group.add_command(capture)
    group.add_command(sim)
