"""The capture stage: record a calibration session and E robot episodes from a driver.

One unit per recording (``calibration``, ``episode-0000``, ...), each an independent,
seeded run of the protocol, so a killed capture resumes at the first unfinished episode
and ends byte-identical to an uninterrupted one (for a deterministic driver such as the
sim). The driver is named as ``module:Class`` and built inside the unit, so units can
run in worker processes.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from njf_data import __version__
from njf_data.capture.protocol import CaptureDriver, record_calibration_session, record_robot_episode
from njf_data.capture.writer import EpisodeWriter
from njf_data.dataset import CALIBRATION_FILE, CameraSpec, Dataset, EpisodeSpec, Manifest, RobotSpec, episode_file
from njf_data.errors import DatasetError, NjfError
from njf_data.progress import Progress
from njf_data.stages import RunResult, Stage, UnitContext, register, run_stage

CALIBRATION_UNIT = "calibration"


def load_driver(spec: str, options: Mapping[str, Any]) -> CaptureDriver:
    """Build the driver ``module:Class`` with keyword ``options``."""
    module_name, _, class_name = spec.partition(":")
    if not module_name or not class_name:
        raise NjfError(f"driver {spec!r} is not MODULE:CLASS; name the class of a CaptureDriver, "
                       "e.g. mypackage.rig:MyRig")
    try:
        driver_class = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as e:
        raise NjfError(f"cannot load driver {spec!r} ({e}); check the module is importable and defines {class_name}") \
            from None
    driver = driver_class(**options)
    if not isinstance(driver, CaptureDriver):
        raise NjfError(f"driver {spec!r} is not a njf_data.capture.CaptureDriver subclass")
    return driver


def capture_units(dataset: Dataset, params: Mapping[str, Any]) -> list[str]:
    units = [CALIBRATION_UNIT] if params["calibration_views"] > 0 else []
    return units + [f"episode-{i:04d}" for i in range(params["episodes"])]


def _unit_seed(params: Mapping[str, Any], unit: str) -> int:
    """Independent, reproducible randomness per unit: the calibration session is stream 0."""
    stream = 0 if unit == CALIBRATION_UNIT else 1 + int(unit.split("-")[1])
    return int(np.random.SeedSequence([params["seed"], stream]).generate_state(1)[0])


def compute_capture_unit(ctx: UnitContext) -> dict:
    params = ctx.params
    driver = load_driver(params["driver"], params["driver_options"])
    try:
        seed = _unit_seed(params, ctx.unit)
        driver.reset(seed)
        calibration = ctx.unit == CALIBRATION_UNIT
        phase = "calibration" if calibration else "robot"
        path = CALIBRATION_FILE if calibration else episode_file(int(ctx.unit.split("-")[1]))
        observer = driver.observer(ctx.unit, phase, ctx.output)
        names = [c.name for c in driver.channels()]
        with EpisodeWriter(ctx.output(path), episode_id=ctx.unit, phase=phase, command_names=names,
                           cameras=driver.cameras(), png_compression=params.get("png_compression", 1)) as writer:
            if calibration:
                record_calibration_session(driver, writer, params["calibration_views"], observer)
            else:
                record_robot_episode(driver, writer, np.random.default_rng(seed), params["steps"],
                                     params["delta_fraction"], observer, params.get("channels_per_step"))
            observations = writer.observations
        info = dict(observer.finish()) if observer is not None else {}
    finally:
        driver.close()
    return {"observations": observations, **info}


CAPTURE = register(Stage("capture", 1, (), capture_units, compute_capture_unit,
                         "multi-camera RGB-D recordings of the robot executing random commands", "njf capture"))


def capture_manifest(driver: CaptureDriver, params: Mapping[str, Any], name: str, command_line: str) -> Manifest:
    episodes = []
    if params["calibration_views"] > 0:
        episodes.append(EpisodeSpec(CALIBRATION_UNIT, CALIBRATION_FILE, "calibration", params["calibration_views"]))
    episodes += [EpisodeSpec(f"episode-{i:04d}", episode_file(i), "robot", params["steps"] + 1)
                 for i in range(params["episodes"])]
    return Manifest(
        name=name,
        robot=RobotSpec(driver.robot_name, driver.source, tuple(driver.channels())),
        cameras=tuple(CameraSpec(c.camera_id, c.width, c.height) for c in driver.cameras()),
        episodes=tuple(episodes),
        board=driver.board,
        provenance={"created_by": f"njf {__version__}", "command": command_line,
                    "driver": params["driver"], "driver_options": dict(params["driver_options"])},
    )


def run_capture(root: Path | str, params: Mapping[str, Any], *, name: str | None = None, command_line: str = "",
                force: bool = False, workers: int = 1, progress: Progress | None = None) -> tuple[Dataset, RunResult]:
    """Create (or reopen, to resume) the dataset at ``root`` and run the capture stage.

    ``params``: ``driver`` (module:Class), ``driver_options``, ``episodes``, ``steps``,
    ``seed``, ``calibration_views``, ``delta_fraction``, optionally ``png_compression`` and
    ``channels_per_step`` (absent: every channel moves each step; only present when asked for, so
    captures made before it existed stay current).
    """
    root = Path(root)
    if params["episodes"] < 1 or params["steps"] < 1:
        raise NjfError("a capture needs at least 1 episode of at least 1 step; raise --episodes/--steps")
    if params["calibration_views"] < 0:
        raise NjfError("--calibration-views cannot be negative")
    if not 0 < params["delta_fraction"] <= 1:
        raise NjfError(f"the command step bound must be in (0, 1] of each range, got {params['delta_fraction']}")
    driver = load_driver(params["driver"], params["driver_options"])
    try:
        channels = len(driver.channels())
        k = params.get("channels_per_step")
        if k is not None and not 1 <= k <= channels:
            raise NjfError(f"--channels-per-step must be between 1 and the robot's {channels} command channels, got {k}")
        if params["calibration_views"] > 0 and driver.board is None:
            raise NjfError(f"driver {params['driver']} has no calibration board; use --calibration-views 0")
        manifest = capture_manifest(driver, params, name or root.name, command_line)
    finally:
        driver.close()
    if (root / "njf-dataset.json").exists():
        dataset = Dataset.open(root)
        _check_same_capture(dataset, manifest)
    else:
        dataset = Dataset.create(root, manifest)
    return dataset, run_stage(dataset, CAPTURE, params, force=force, workers=workers, progress=progress)


def _check_same_capture(dataset: Dataset, wanted: Manifest) -> None:
    """Resuming is only allowed with the same robot, cameras and episodes."""
    found = dataset.manifest
    for what, a, b in (("robot", found.robot, wanted.robot), ("cameras", found.cameras, wanted.cameras),
                       ("episodes", found.episodes, wanted.episodes), ("board", found.board, wanted.board)):
        if a != b:
            raise DatasetError(f"{dataset.root} already holds a capture with other {what}; capture into a new "
                               "path, or rerun with the settings it was made with to resume it")
