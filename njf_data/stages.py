"""The stage runner: keys, units, atomic commit, resume and status.

Every stage of the pipeline is declared the same way (:class:`Stage`): a name and a
version, the earlier stages it reads, the units of work it splits into, and a function
that produces one unit. The runner does the rest:

- **key** = sha256 of the canonical JSON of (stage name, version, parameters, keys of the
  input stages). A rerun with the same key skips committed units; a new key recomputes
  the stage and makes everything downstream stale.
- **atomic units**: a unit writes into a private staging folder (``.njf/tmp``); the runner
  renames each file into place, then records the unit in ``.njf/stages/<stage>.json``
  (itself replaced atomically). A kill loses at most the unit in flight; a rerun resumes.
- **workers**: ``workers > 1`` computes units in spawned processes (safe with OpenGL and
  torch, unlike fork); the parent alone commits, so records never race.
- **status**: every stage is done, partial (n of m), stale (an input changed, or the
  stage's code version did) or missing. Staleness propagates downstream.

Like DVC's lock file, the records keep provenance inside the dataset, and a record that
fails its schema is reported, never trusted. A stage never deletes what it did not write:
the only files it removes are its own staging folders and, once a run with a new key is
complete, outputs its previous record listed that the new run did not rewrite.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from datetime import datetime, timezone
from multiprocessing import get_context
from pathlib import Path, PurePosixPath
from typing import Any, Literal

from njf_data import __version__
from njf_data.dataset import STAGES_DIR, STAGING_DIR, Dataset
from njf_data.errors import NjfError, SchemaError, StageError
from njf_data.jsonio import canonical_json, read_json, sha256_file, sha256_json, write_json_atomic
from njf_data.progress import NullProgress, Progress

STAGE_RECORD_SCHEMA = "stage-record.schema.json"
LOCKS_DIR = ".njf/locks"

StageState = Literal["done", "partial", "stale", "missing"]


@dataclass(frozen=True)
class UnitContext:
    """What a unit's function gets: where to read, where to write, and its parameters.

    Outputs must be written only through :meth:`output`, which points into the unit's
    staging folder; the runner moves them into the dataset once the function returns.
    """

    dataset_root: Path
    stage: str
    unit: str
    params: Mapping[str, Any]
    staging: Path

    def dataset(self) -> Dataset:
        return Dataset.open(self.dataset_root)

    def input(self, relative: str) -> Path:
        """Absolute path of an existing dataset file."""
        return self.dataset_root / _dataset_relative(relative)

    def output(self, relative: str) -> Path:
        """Staging path for the dataset file ``relative`` (parent folders created)."""
        path = self.staging / _dataset_relative(relative)
        path.parent.mkdir(parents=True, exist_ok=True)
        return path


UnitFunction = Callable[[UnitContext], "Mapping[str, Any] | None"]
UnitLister = Callable[[Dataset, Mapping[str, Any]], Sequence[str]]


@dataclass(frozen=True)
class Stage:
    """A pipeline stage.

    ``list_units(dataset, params)`` names the units in order; ``compute_unit(ctx)``
    produces one unit and may return a small JSON-able dict kept in the record (counts,
    errors). Both must be module-level functions so worker processes can import them.
    ``inputs`` names the stages it reads, or is a function of the parameters when that
    depends on them (a flow source that is an estimator's output or the ground truth).
    ``command`` is how a user runs the stage, used in messages.
    """

    name: str
    version: int
    inputs: tuple[str, ...] | Callable[[Mapping[str, Any]], Sequence[str]]
    list_units: UnitLister
    compute_unit: UnitFunction
    description: str = ""
    command: str = ""

    @property
    def run_command(self) -> str:
        return self.command or f"njf {self.name}"

    def input_names(self, params: Mapping[str, Any]) -> tuple[str, ...]:
        return tuple(self.inputs(params)) if callable(self.inputs) else tuple(self.inputs)


_REGISTRY: dict[str, Stage] = {}


def register(stage: Stage) -> Stage:
    """Make a stage known to `njf status` (registration order is pipeline order)."""
    _REGISTRY[stage.name] = stage
    return stage


def registered_stages() -> list[Stage]:
    return list(_REGISTRY.values())


def stage_key(stage: Stage, params: Mapping[str, Any], input_keys: Mapping[str, str]) -> str:
    """The content key of a stage run: what determines its outputs, hashed."""
    return sha256_json(
        {"stage": stage.name, "version": stage.version, "params": dict(params), "inputs": dict(input_keys)}
    )


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _dataset_relative(relative: str) -> str:
    """Refuse paths that would escape the dataset or write into its bookkeeping."""
    path = PurePosixPath(relative)
    if path.is_absolute() or ".." in path.parts or not path.parts:
        raise ValueError(f"{relative!r} is not a relative path inside the dataset")
    if path.parts[0] == ".njf":
        raise ValueError(f"{relative!r} is inside .njf/, which only the runner writes")
    return path.as_posix()


# ---------------------------------------------------------------------------- records


@dataclass
class StageRecord:
    """The content of ``.njf/stages/<stage>.json``."""

    stage: str
    stage_version: int
    key: str
    params: dict
    inputs: dict[str, str]
    units_total: int
    units: dict[str, dict] = field(default_factory=dict)
    complete: bool = False
    started_at: str = field(default_factory=_now)
    updated_at: str = field(default_factory=_now)
    njf_version: str = __version__

    def to_json(self) -> dict:
        return {
            "stage": self.stage,
            "stage_version": self.stage_version,
            "key": self.key,
            "params": self.params,
            "inputs": self.inputs,
            "units_total": self.units_total,
            "units": self.units,
            "complete": self.complete,
            "started_at": self.started_at,
            "updated_at": self.updated_at,
            "njf_version": self.njf_version,
        }

    @classmethod
    def from_json(cls, d: dict) -> StageRecord:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__})

    def output_files(self) -> set[str]:
        return {rel for unit in self.units.values() for rel in unit["outputs"]}


def record_path(dataset: Dataset, stage_name: str) -> Path:
    return dataset.path(f"{STAGES_DIR}/{stage_name}.json")


def read_record(dataset: Dataset, stage_name: str) -> StageRecord | None:
    """The stage's record, or None if it never ran. A corrupt record raises SchemaError."""
    path = record_path(dataset, stage_name)
    if not path.exists():
        return None
    record = StageRecord.from_json(read_json(path, STAGE_RECORD_SCHEMA))
    if record.stage != stage_name:
        raise SchemaError(f"{path} is the record of stage {record.stage!r}, not {stage_name!r}")
    return record


def write_record(dataset: Dataset, record: StageRecord) -> None:
    record.updated_at = _now()
    write_json_atomic(record_path(dataset, record.stage), record.to_json(), STAGE_RECORD_SCHEMA)


def recorded_stage_names(dataset: Dataset) -> list[str]:
    folder = dataset.path(STAGES_DIR)
    return sorted(p.stem for p in folder.glob("*.json")) if folder.is_dir() else []


def unit_outputs_intact(dataset: Dataset, unit_record: Mapping[str, Any]) -> bool:
    """Cheap check that a committed unit's files are still there with their sizes."""
    for rel, meta in unit_record["outputs"].items():
        path = dataset.path(rel)
        if not path.is_file() or path.stat().st_size != meta["bytes"]:
            return False
    return True


# ---------------------------------------------------------------------------- status


@dataclass(frozen=True)
class StageStatus:
    name: str
    state: StageState
    done: int = 0
    total: int = 0
    reason: str = ""
    key: str | None = None

    def to_json(self) -> dict:
        return {"stage": self.name, "state": self.state, "done": self.done, "total": self.total,
                "reason": self.reason, "key": self.key}


def dataset_status(dataset: Dataset) -> list[StageStatus]:
    """Every registered stage and every stage with a record, in pipeline order."""
    names = [s.name for s in registered_stages()]
    names += [n for n in recorded_stage_names(dataset) if n not in names]
    cache: dict[str, StageStatus] = {}

    def status_of(name: str) -> StageStatus:
        if name not in cache:
            cache[name] = _status_without_cache(dataset, name, status_of)
        return cache[name]

    return [status_of(n) for n in names]


def _status_without_cache(dataset: Dataset, name: str, status_of: Callable[[str], StageStatus]) -> StageStatus:
    try:
        record = read_record(dataset, name)
    except NjfError as e:
        return StageStatus(name, "stale", reason=f"its record is unreadable ({e}); rerun the stage")
    if record is None:
        return StageStatus(name, "missing")
    counts = {"done": len(record.units), "total": record.units_total, "key": record.key}
    declared = _REGISTRY.get(name)
    if declared is not None and declared.version != record.stage_version:
        return StageStatus(name, "stale", reason=f"stage code changed (version {record.stage_version} -> "
                           f"{declared.version})", **counts)
    for input_name, input_key in record.inputs.items():
        upstream = status_of(input_name)
        if upstream.state == "missing":
            return StageStatus(name, "stale", reason=f"its input {input_name!r} is missing", **counts)
        if upstream.key != input_key:
            return StageStatus(name, "stale", reason=f"its input {input_name!r} changed since it ran", **counts)
        if upstream.state == "stale":
            return StageStatus(name, "stale", reason=f"its input {input_name!r} is stale", **counts)
    if not record.complete:
        return StageStatus(name, "partial", **counts)
    return StageStatus(name, "done", **counts)


# ---------------------------------------------------------------------------- running


@dataclass(frozen=True)
class RunResult:
    stage: str
    key: str
    total: int
    computed: int
    skipped: int
    seconds: float

    def to_json(self) -> dict:
        return dict(self.__dict__)


def _input_keys(dataset: Dataset, stage: Stage, params: Mapping[str, Any]) -> dict[str, str]:
    statuses = {s.name: s for s in dataset_status(dataset)}
    keys = {}
    for name in stage.input_names(params):
        upstream = statuses.get(name, StageStatus(name, "missing"))
        command = _REGISTRY[name].run_command if name in _REGISTRY else f"njf {name}"
        if upstream.state == "missing":
            raise StageError(f"{stage.name} needs stage {name!r}, which has not run on {dataset.root}: "
                             f"run `{command}` first")
        if upstream.state == "partial":
            raise StageError(f"{stage.name} needs stage {name!r}, which is partial ({upstream.done} of "
                             f"{upstream.total} units): rerun `{command}` to finish it")
        if upstream.state == "stale":
            raise StageError(f"{stage.name} needs stage {name!r}, which is stale ({upstream.reason}): "
                             f"rerun `{command}` first")
        keys[name] = upstream.key
    return keys


class _StageLock:
    """One run of a stage per dataset at a time; the OS drops the lock if the process dies."""

    def __init__(self, dataset: Dataset, stage_name: str):
        self.path = dataset.path(f"{LOCKS_DIR}/{stage_name}.lock")
        self.stage_name = stage_name

    def __enter__(self) -> _StageLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = open(self.path, "a+")
        try:
            fcntl.flock(self.file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.file.close()
            raise StageError(f"stage {self.stage_name!r} is already running on this dataset; "
                             "wait for it to finish or stop it") from None
        return self

    def __exit__(self, *exc: object) -> None:
        fcntl.flock(self.file, fcntl.LOCK_UN)
        self.file.close()


def _compute_and_hash(compute: UnitFunction, ctx: UnitContext) -> tuple[dict, dict, float]:
    """Run one unit into its staging folder; return (outputs with sizes and hashes, info, seconds).

    Runs in a worker process when workers > 1, so hashing is parallel too.
    """
    started = time.perf_counter()
    if ctx.staging.exists():
        shutil.rmtree(ctx.staging)
    ctx.staging.mkdir(parents=True)
    info = compute(ctx) or {}
    canonical_json(info)  # fail here, in the unit that returned it, if it is not JSON
    outputs = {}
    for path in sorted(ctx.staging.rglob("*")):
        if path.is_file():
            outputs[path.relative_to(ctx.staging).as_posix()] = {
                "bytes": path.stat().st_size, "sha256": sha256_file(path)}
    return outputs, dict(info), time.perf_counter() - started


def run_stage(
    dataset: Dataset,
    stage: Stage,
    params: Mapping[str, Any],
    *,
    force: bool = False,
    workers: int = 1,
    progress: Progress | None = None,
) -> RunResult:
    """Run ``stage`` on ``dataset``, computing only the units not already committed under this key."""
    progress = progress or NullProgress()
    params = dict(params)
    try:
        canonical_json(params)
    except TypeError as e:
        raise StageError(f"parameters of {stage.name} must be JSON values: {e}") from None
    if workers < 1:
        raise StageError(f"--workers must be at least 1, got {workers}")
    started = time.perf_counter()
    with _StageLock(dataset, stage.name):
        input_keys = _input_keys(dataset, stage, params)
        key = stage_key(stage, params, input_keys)
        units = list(stage.list_units(dataset, params))
        if len(set(units)) != len(units):
            raise ValueError(f"stage {stage.name} listed a unit twice")
        try:
            previous = read_record(dataset, stage.name)
        except SchemaError as e:
            progress.note(f"{stage.name}: ignoring its unreadable record and recomputing ({e})")
            previous = None

        if previous is not None and previous.key == key and not force:
            record = previous
            record.units = {u: r for u, r in record.units.items() if u in units and unit_outputs_intact(dataset, r)}
            for lost in sorted(set(previous.units) - set(record.units)):
                progress.note(f"{stage.name}: outputs of unit {lost} are missing or changed; recomputing it")
            record.units_total = len(units)
            record.complete = False
        else:
            record = StageRecord(stage.name, stage.version, key, params, input_keys, len(units))
        write_record(dataset, record)

        pending = [u for u in units if u not in record.units]
        staging_root = dataset.path(f"{STAGING_DIR}/{stage.name}")
        shutil.rmtree(staging_root, ignore_errors=True)  # left by a killed run; only ours
        progress.start(stage.name, len(units), len(units) - len(pending))

        def context(unit: str) -> UnitContext:
            folder = staging_root / unit.replace("/", "__")
            return UnitContext(dataset.root, stage.name, unit, params, folder)

        def commit(ctx: UnitContext, result: tuple[dict, dict, float]) -> None:
            outputs, info, seconds = result
            for rel in outputs:
                destination = dataset.path(rel)
                destination.parent.mkdir(parents=True, exist_ok=True)
                os.replace(ctx.staging / rel, destination)
            shutil.rmtree(ctx.staging, ignore_errors=True)
            record.units[ctx.unit] = {"outputs": outputs, "seconds": round(seconds, 4),
                                      "finished_at": _now(), "info": info}
            write_record(dataset, record)
            progress.advance(ctx.unit)

        try:
            if workers == 1 or len(pending) <= 1:
                for unit in pending:
                    ctx = context(unit)
                    commit(ctx, _compute_and_hash(stage.compute_unit, ctx))
            else:
                _run_in_processes(stage, pending, context, commit, workers)
        finally:
            progress.finish()

        record.units_total = len(units)
        record.complete = True
        write_record(dataset, record)
        if previous is not None and previous.key != key:
            _remove_orphans(dataset, previous.output_files() - record.output_files())
        shutil.rmtree(staging_root, ignore_errors=True)
    return RunResult(stage.name, key, len(units), len(pending), len(units) - len(pending),
                     time.perf_counter() - started)


PARENT_CHECK_S = 0.25  # how often a worker looks whether the process that started it is still there


def _exit_with_parent(parent_pid: int) -> None:
    """Pool worker initializer: exit as soon as the stage's process is gone.

    Ctrl-C reaches the workers too, but a stage killed on its own (SIGKILL, or SIGTERM from a job
    scheduler) leaves them behind: they would go on computing the units already queued to them,
    without the stage's lock, into the staging folder that the rerun clears, and then wait forever
    on a queue nobody feeds. Reparented workers see a new parent pid.
    """
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_CHECK_S)
        os._exit(1)

    threading.Thread(target=watch, name="njf-parent-watch", daemon=True).start()


def _run_in_processes(stage: Stage, pending: list[str], context: Callable[[str], UnitContext],
                      commit: Callable[[UnitContext, tuple], None], workers: int) -> None:
    """Compute units in spawned processes, committing each in this process as it finishes."""
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                             initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
        in_flight = {}
        queue = list(pending)
        try:
            while queue or in_flight:
                while queue and len(in_flight) < 2 * workers:
                    ctx = context(queue.pop(0))
                    in_flight[pool.submit(_compute_and_hash, stage.compute_unit, ctx)] = ctx
                finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                for future in finished:
                    ctx = in_flight.pop(future)
                    commit(ctx, future.result())
        except BaseException:
            for future in in_flight:
                future.cancel()
            raise


def _remove_orphans(dataset: Dataset, files: set[str]) -> None:
    """Delete outputs of this stage's previous run that the new run did not rewrite."""
    for rel in sorted(files):
        dataset.path(rel).unlink(missing_ok=True)
