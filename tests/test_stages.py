"""The stage runner: resume after SIGKILL, staleness, workers, force, orphans, locks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from toy_stages import SQUARE, TOTAL

from conftest import make_dataset
from njf_data.dataset import Dataset
from njf_data.errors import StageError
from njf_data.jsonio import read_json
from njf_data.stages import Stage, _StageLock, dataset_status, read_record, record_path, register, run_stage

DRIVER = Path(__file__).parent / "run_toy_stage.py"
PARAMS = {"units": 10, "scale": 1}


def outputs(dataset: Dataset) -> dict[str, bytes]:
    return {p.relative_to(dataset.root).as_posix(): p.read_bytes()
            for p in sorted(dataset.path("toy").rglob("*")) if p.is_file()}


def states(dataset: Dataset) -> dict[str, str]:
    """States of the toy stages (other registered stages are not under test here)."""
    return {s.name: s.state for s in dataset_status(dataset) if s.name in ("square", "total")}


def computed(log: Path) -> list[str]:
    return log.read_text().split() if log.exists() else []


def test_sigkill_mid_stage_then_rerun_matches_uninterrupted_run(tmp_path: Path, monkeypatch) -> None:
    clean = make_dataset(tmp_path / "clean")
    run_stage(clean, SQUARE, PARAMS)

    killed = make_dataset(tmp_path / "killed")
    env = {**os.environ, "NJF_TOY_SLEEP": "0.25", "NJF_TOY_LOG": str(tmp_path / "first.log"),
           "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, str(DRIVER), str(killed.root), "1", "1"], env=env)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        path = record_path(killed, "square")
        if path.exists() and len(json.loads(path.read_text())["units"]) >= 3:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()

    committed = set(read_record(killed, "square").units)
    assert 3 <= len(committed) < 10, "the kill should land in the middle of the stage"
    assert states(killed)["square"] == "partial"

    monkeypatch.setenv("NJF_TOY_LOG", str(tmp_path / "second.log"))
    result = run_stage(killed, SQUARE, PARAMS)
    recomputed = computed(tmp_path / "second.log")
    assert not committed & set(recomputed), "a committed unit was computed twice"
    assert sorted(recomputed) == sorted(set(SQUARE.list_units(killed, PARAMS)) - committed)
    assert result.skipped == len(committed)
    assert outputs(killed) == outputs(clean)
    assert not killed.path(".njf/tmp/square").exists()
    assert states(killed)["square"] == "done"


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie (an orphan's zombie waits for whoever adopted it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_workers_exit_when_their_stage_is_killed(tmp_path: Path) -> None:
    killed = make_dataset(tmp_path / "killed")
    pids = tmp_path / "pids"
    env = {**os.environ, "NJF_TOY_SLEEP": "0.5", "NJF_TOY_PIDS": str(pids), "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, str(DRIVER), str(killed.root), "1", "2"], env=env)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(computed(pids)) < 3:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    workers = {int(pid) for pid in computed(pids)}
    assert len(workers) == 2, "both workers should have started units before the kill"
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(pid) for pid in workers):
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in workers), "a worker outlived the stage that started it"
    assert len(read_record(killed, "square").units) < 10  # the kill landed mid-stage


def test_rerun_with_same_key_computes_nothing(dataset: Dataset, tmp_path: Path, monkeypatch) -> None:
    run_stage(dataset, SQUARE, PARAMS)
    monkeypatch.setenv("NJF_TOY_LOG", str(tmp_path / "log"))
    result = run_stage(dataset, SQUARE, PARAMS)
    assert result.computed == 0 and computed(tmp_path / "log") == []


def test_force_recomputes_everything(dataset: Dataset, tmp_path: Path, monkeypatch) -> None:
    run_stage(dataset, SQUARE, PARAMS)
    monkeypatch.setenv("NJF_TOY_LOG", str(tmp_path / "log"))
    assert run_stage(dataset, SQUARE, PARAMS, force=True).computed == 10
    assert len(computed(tmp_path / "log")) == 10


def test_workers_give_the_same_bytes(tmp_path: Path) -> None:
    serial, parallel = make_dataset(tmp_path / "serial"), make_dataset(tmp_path / "parallel")
    run_stage(serial, SQUARE, PARAMS)
    result = run_stage(parallel, SQUARE, PARAMS, workers=2)
    assert result.computed == 10
    assert outputs(parallel) == outputs(serial)
    assert read_record(parallel, "square").units["u03"]["info"] == {"value": 9}


def test_changed_parameter_makes_stage_and_downstream_stale(dataset: Dataset) -> None:
    assert states(dataset) == {"square": "missing", "total": "missing"}
    run_stage(dataset, SQUARE, PARAMS)
    run_stage(dataset, TOTAL, {})
    assert states(dataset) == {"square": "done", "total": "done"}
    assert dataset.path("toy/total.txt").read_text() == f"{sum(i * i for i in range(10))}\n"

    run_stage(dataset, SQUARE, {**PARAMS, "scale": 2})
    status = {s.name: s for s in dataset_status(dataset)}
    assert status["square"].state == "done"
    assert status["total"].state == "stale" and "square" in status["total"].reason

    run_stage(dataset, TOTAL, {})
    assert states(dataset) == {"square": "done", "total": "done"}
    assert dataset.path("toy/total.txt").read_text() == f"{2 * sum(i * i for i in range(10))}\n"


def test_interrupted_parameter_change_leaves_stage_partial_and_downstream_stale(dataset: Dataset,
                                                                                 monkeypatch) -> None:
    run_stage(dataset, SQUARE, PARAMS)
    run_stage(dataset, TOTAL, {})
    monkeypatch.setenv("NJF_TOY_FAIL", "u04")
    with pytest.raises(RuntimeError, match="failed on purpose"):
        run_stage(dataset, SQUARE, {**PARAMS, "scale": 3})
    status = {s.name: s for s in dataset_status(dataset)}
    assert (status["square"].state, status["square"].done, status["square"].total) == ("partial", 4, 10)
    assert status["total"].state == "stale"
    with pytest.raises(StageError, match=r"needs stage 'square', which is partial \(4 of 10 units\): rerun "
                                         r"`toy square`"):
        run_stage(dataset, TOTAL, {})


def test_code_version_change_makes_stage_stale(dataset: Dataset) -> None:
    run_stage(dataset, SQUARE, PARAMS)
    run_stage(dataset, TOTAL, {})
    register(Stage("square", 2, (), SQUARE.list_units, SQUARE.compute_unit))
    try:
        status = {s.name: s for s in dataset_status(dataset)}
        assert status["square"].state == "stale" and "version 1 -> 2" in status["square"].reason
        assert status["total"].state == "stale"
    finally:
        register(SQUARE)


def test_missing_input_is_a_clear_error(dataset: Dataset) -> None:
    with pytest.raises(StageError, match=r"total needs stage 'square', which has not run on .*: run `toy square` "
                                         r"first"):
        run_stage(dataset, TOTAL, {})


def test_lost_output_is_recomputed_alone(dataset: Dataset, tmp_path: Path, monkeypatch) -> None:
    run_stage(dataset, SQUARE, PARAMS)
    dataset.path("toy/u02.txt").unlink()
    monkeypatch.setenv("NJF_TOY_LOG", str(tmp_path / "log"))
    run_stage(dataset, SQUARE, PARAMS)
    assert computed(tmp_path / "log") == ["u02"]
    assert dataset.path("toy/u02.txt").exists()


def test_new_key_removes_outputs_it_no_longer_makes(dataset: Dataset) -> None:
    run_stage(dataset, SQUARE, PARAMS)
    run_stage(dataset, SQUARE, {"units": 3, "scale": 1})
    assert sorted(p.name for p in dataset.path("toy").glob("*.txt")) == ["u00.txt", "u01.txt", "u02.txt"]
    assert read_record(dataset, "square").units_total == 3


def test_failure_keeps_committed_units(dataset: Dataset, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("NJF_TOY_FAIL", "u05")
    with pytest.raises(RuntimeError):
        run_stage(dataset, SQUARE, PARAMS)
    assert sorted(read_record(dataset, "square").units) == [f"u{i:02d}" for i in range(5)]
    monkeypatch.delenv("NJF_TOY_FAIL")
    monkeypatch.setenv("NJF_TOY_LOG", str(tmp_path / "log"))
    run_stage(dataset, SQUARE, PARAMS)
    assert computed(tmp_path / "log") == [f"u{i:02d}" for i in range(5, 10)]


def test_records_match_their_schema(dataset: Dataset) -> None:
    run_stage(dataset, SQUARE, PARAMS)
    record = read_json(record_path(dataset, "square"), "stage-record.schema.json")
    assert record["complete"] is True and record["units_total"] == 10
    meta = record["units"]["u01"]["outputs"]["toy/u01.txt"]
    assert meta["bytes"] == dataset.path("toy/u01.txt").stat().st_size


def test_a_second_run_of_the_same_stage_is_refused(dataset: Dataset) -> None:
    with _StageLock(dataset, "square"):
        with pytest.raises(StageError, match="already running"):
            run_stage(dataset, SQUARE, PARAMS)


def test_corrupt_record_shows_as_stale_and_is_recomputed(dataset: Dataset) -> None:
    run_stage(dataset, SQUARE, PARAMS)
    record_path(dataset, "square").write_text("{ not json")
    status = {s.name: s for s in dataset_status(dataset)}
    assert status["square"].state == "stale" and "unreadable" in status["square"].reason
    assert run_stage(dataset, SQUARE, PARAMS).computed == 10


def test_plain_progress_lines_when_not_a_terminal(dataset: Dataset) -> None:
    import io

    from njf_data.progress import PlainProgress

    stream = io.StringIO()
    run_stage(dataset, SQUARE, PARAMS, progress=PlainProgress(stream, every_s=0.0))
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("square: 0/10 units") and lines[0].endswith("(starting)")
    assert lines[-1].startswith("square: 10/10 units") and lines[-1].endswith("(finished)")
    assert len(lines) == 12 and all("units/s" in line for line in lines)
    stream = io.StringIO()
    run_stage(dataset, SQUARE, PARAMS, progress=PlainProgress(stream))
    assert "resuming, 10 already done" in stream.getvalue()


def test_inputs_can_depend_on_parameters(dataset: Dataset) -> None:
    def inputs(params):
        return ("square",) if params["use_square"] else ()

    pick = Stage("pick", 1, inputs, TOTAL.list_units, TOTAL.compute_unit)
    with pytest.raises(StageError, match="needs stage 'square'"):
        run_stage(dataset, pick, {"use_square": True})
    run_stage(dataset, SQUARE, PARAMS)
    run_stage(dataset, pick, {"use_square": True})
    assert read_record(dataset, "pick").inputs == {"square": read_record(dataset, "square").key}
