"""The `njf` command: reports, --json, and one-line errors with exit code 1 on bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from toy_stages import SQUARE

from conftest import make_dataset
from njf_cli.main import main
from njf_data.dataset import MANIFEST_NAME
from njf_data.stages import run_stage


def run_njf(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(list(args))
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


def assert_one_line_error(code: int, err: str, pattern: str) -> None:
    assert code == 1
    lines = err.strip().splitlines()
    assert lines[-1].startswith("error: "), err
    assert pattern in lines[-1], err
    assert "Traceback" not in err


def test_version(capsys) -> None:
    code, out, _ = run_njf(capsys, "--version")
    assert code == 0 and out.strip() == "njf, version 0.1.0"


def test_info_json(tmp_path: Path, capsys) -> None:
    make_dataset(tmp_path / "ds", episodes=2, observations=3)
    code, out, _ = run_njf(capsys, "info", str(tmp_path / "ds"), "--json")
    summary = json.loads(out)
    assert code == 0
    assert (summary["robot"], summary["episodes"], summary["steps"]) == ("toy-arm", 2, 4)
    assert [c["id"] for c in summary["cameras"]] == ["cam00", "cam01"]


def test_info_table(tmp_path: Path, capsys) -> None:
    make_dataset(tmp_path / "ds")
    code, out, _ = run_njf(capsys, "info", str(tmp_path / "ds"))
    assert code == 0 and "toy-arm" in out and "shoulder" in out


def test_status_json_shows_partial_and_missing(tmp_path: Path, capsys, monkeypatch) -> None:
    dataset = make_dataset(tmp_path / "ds")
    monkeypatch.setenv("NJF_TOY_FAIL", "u06")
    with pytest.raises(RuntimeError):
        run_stage(dataset, SQUARE, {"units": 10, "scale": 1})
    code, out, _ = run_njf(capsys, "status", str(dataset.root), "--json")
    status = {s["stage"]: s for s in json.loads(out)}
    assert code == 0
    assert (status["square"]["state"], status["square"]["done"], status["square"]["total"]) == ("partial", 6, 10)
    assert status["total"]["state"] == "missing"


def test_validate_passes_a_good_dataset(tmp_path: Path, capsys) -> None:
    dataset = make_dataset(tmp_path / "ds", episodes=2)
    run_stage(dataset, SQUARE, {"units": 3, "scale": 1})
    code, out, _ = run_njf(capsys, "validate", str(dataset.root), "--json")
    report = json.loads(out)
    assert code == 0 and report["ok"]
    assert report["checked"] == {"stage_records": 1, "output_files": 6, "episodes": 2, "observations": 6}


def test_validate_finds_a_changed_output(tmp_path: Path, capsys) -> None:
    dataset = make_dataset(tmp_path / "ds")
    run_stage(dataset, SQUARE, {"units": 3, "scale": 1})
    path = dataset.path("toy/u01.txt")
    path.write_text(path.read_text().replace("1", "7"))  # same size, different bytes
    code, _, err = run_njf(capsys, "validate", str(dataset.root))
    assert_one_line_error(code, err, "content changed since stage 'square' wrote it")


def test_validate_reports_a_corrupt_episode(tmp_path: Path, capsys) -> None:
    dataset = make_dataset(tmp_path / "ds", observations=5)
    path = dataset.path("capture/episode-0000.mcap")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    code, _, err = run_njf(capsys, "validate", str(dataset.root))
    assert_one_line_error(code, err, "episode-0000.mcap is")


def test_validate_reports_a_truncated_episode(tmp_path: Path, capsys) -> None:
    dataset = make_dataset(tmp_path / "ds", observations=5)
    path = dataset.path("capture/episode-0000.mcap")
    path.write_bytes(path.read_bytes()[:-100])
    code, _, err = run_njf(capsys, "validate", str(dataset.root))
    assert_one_line_error(code, err, "episode-0000.mcap is truncated or damaged")


def test_schema_failure_is_one_line(tmp_path: Path, capsys) -> None:
    dataset = make_dataset(tmp_path / "ds")
    raw = json.loads(dataset.manifest_path.read_text())
    del raw["robot"]["commands"]
    dataset.manifest_path.write_text(json.dumps(raw))
    code, _, err = run_njf(capsys, "info", str(dataset.root))
    assert_one_line_error(code, err, "does not match dataset.schema.json: $.robot: 'commands' is a required property")


def test_newer_major_version_is_one_line(tmp_path: Path, capsys) -> None:
    dataset = make_dataset(tmp_path / "ds")
    raw = json.loads(dataset.manifest_path.read_text())
    raw["format_version"] = "3.0.0"
    dataset.manifest_path.write_text(json.dumps(raw))
    code, _, err = run_njf(capsys, "status", str(dataset.root))
    assert_one_line_error(code, err, "dataset format 3.0.0 is newer than this njf")


def test_missing_dataset_is_one_line(tmp_path: Path, capsys) -> None:
    code, _, err = run_njf(capsys, "info", str(tmp_path / "nope"))
    assert_one_line_error(code, err, "is not a directory")


def test_debug_shows_the_traceback(tmp_path: Path, capsys) -> None:
    code, _, err = run_njf(capsys, "--debug", "info", str(tmp_path / "nope"))
    assert code == 1 and "Traceback" in err


def test_usage_error_exits_2(capsys) -> None:
    code, _, err = run_njf(capsys, "info")
    assert code == 2 and "Missing argument" in err


def test_installed_console_script(tmp_path: Path) -> None:
    dataset = make_dataset(tmp_path / "ds")
    (dataset.root / MANIFEST_NAME).write_text("{ broken")
    njf = Path(sys.executable).with_name("njf")
    result = subprocess.run([str(njf), "validate", str(dataset.root)], capture_output=True, text=True,
                            env={**os.environ, "COLUMNS": "200"})
    assert result.returncode == 1
    assert result.stderr.strip().startswith("error: ") and "is not valid JSON" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_missing_topic_is_one_line(tmp_path: Path, capsys) -> None:
    from conftest import camera_infos, write_episode
    from test_capture_io import _WriterWithoutDepthOfCam01

    dataset = make_dataset(tmp_path / "ds", observations=2)
    write_episode(dataset.path("capture/episode-0000.mcap"), camera_infos(2), 2,
                  writer_class=_WriterWithoutDepthOfCam01)
    code, _, err = run_njf(capsys, "validate", str(dataset.root))
    assert_one_line_error(code, err, "topic /camera/cam01/depth is missing")
