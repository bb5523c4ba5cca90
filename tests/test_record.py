"""`njf capture record`: any CaptureDriver through the same protocol and stage as the sim."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from conftest import njf, njf_output
from njf_data.capture import read_episode
from njf_data.dataset import Dataset
from njf_data.errors import NjfError

EXAMPLES = Path(__file__).parent.parent / "examples"


def test_record_through_a_small_driver(tmp_path: Path, capsys) -> None:
    options = tmp_path / "rig.json"
    options.write_text(json.dumps({"width": 32, "height": 24, "cameras": 2}))
    code, out, err = njf_output(capsys, "capture", "record", tmp_path / "ds", "--driver", "fake_rig:FakeRig",
                                "--driver-options", options, "--episodes", "2", "--steps", "3",
                                "--calibration-views", "0", "--quiet", "--json")
    assert code == 0, err
    assert json.loads(out)["computed"] == 2
    dataset = Dataset.open(tmp_path / "ds")
    assert dataset.manifest.robot.name == "fake-square" and dataset.manifest.camera_ids == ["cam00", "cam01"]
    info, observations = read_episode(dataset.path("capture/episode-0001.mcap"))
    assert len(observations) == 4 and info.command_names == ["x", "y"]
    assert all(-1 <= v <= 1 for o in observations for v in o.command)
    assert dataset.manifest.provenance["driver"] == "fake_rig:FakeRig"
    assert njf("validate", tmp_path / "ds") == 0


def test_record_with_the_sim_driver_is_njf_capture_sim(tmp_path: Path) -> None:
    """`capture sim` is only `capture record` with the sim's driver filled in: same bytes."""
    from njf_data.sim.driver import sim_driver_options

    shape = ["--episodes", "1", "--steps", "2", "--calibration-views", "0", "--quiet"]
    assert njf("capture", "sim", tmp_path / "sim", "--robot", "finger", "--cameras", "2", "--width", "48",
               "--height", "36", *shape) == 0
    options = sim_driver_options("finger", None, cameras=2, width=48, height=36, depth_noise=True, jacobian_every=1)
    assert njf("capture", "record", tmp_path / "rec", "--driver", "njf_data.sim.driver:SimDriver",
               "--driver-options", json.dumps(options), *shape) == 0
    for name in ("capture/episode-0000.mcap", "groundtruth/episode-0000/state.npz"):
        assert (tmp_path / "sim" / name).read_bytes() == (tmp_path / "rec" / name).read_bytes()


@pytest.mark.parametrize("options, message", [
    ("{not json", "--driver-options is not valid JSON"),
    ("[1, 2]", "must be a JSON object"),
    ("no-such-file.json", "neither a JSON object nor an existing JSON file"),
])
def test_bad_driver_options_are_one_line(tmp_path: Path, capsys, options: str, message: str) -> None:
    code, _, err = njf_output(capsys, "capture", "record", tmp_path / "ds", "--driver", "fake_rig:FakeRig",
                              "--driver-options", options)
    assert code == 1 and message in err and err.count("\n") == 1
    assert not (tmp_path / "ds").exists()


def test_a_driver_without_a_board_cannot_record_a_calibration_session(tmp_path: Path, capsys) -> None:
    code, _, err = njf_output(capsys, "capture", "record", tmp_path / "ds", "--driver", "fake_rig:FakeRig")
    assert code == 1 and "use --calibration-views 0" in err
    assert not (tmp_path / "ds").exists()


@pytest.fixture
def examples_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))


def test_realsense_without_pyrealsense2_is_one_line(tmp_path: Path, capsys, monkeypatch, examples_on_path) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # as if not installed, even where it is
    code, _, err = njf_output(capsys, "capture", "record", tmp_path / "ds", "--driver", "servo_rig:ServoRig",
                              "--calibration-views", "0")
    assert code == 1 and err.count("\n") == 1
    assert "pyrealsense2" in err and "pip install 'njf[realsense]'" in err
    assert not (tmp_path / "ds").exists()


def test_realsense_without_devices_is_one_line(monkeypatch) -> None:
    from njf_data.capture.realsense import RealSenseCameras

    fake = types.ModuleType("pyrealsense2")
    fake.context = lambda: types.SimpleNamespace(query_devices=lambda: [])
    fake.camera_info = types.SimpleNamespace(serial_number=1)
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    with pytest.raises(NjfError, match="no RealSense camera is connected") as raised:
        RealSenseCameras()
    assert "\n" not in str(raised.value)


def test_the_fake_rig_is_deterministic() -> None:
    """The small driver the docs show is deterministic, so a capture from it is reproducible."""
    from fake_rig import FakeRig

    a, b = FakeRig(), FakeRig()
    for rig in (a, b):
        rig.reset(7)
        rig.send_command(np.array([0.5, -0.5]))
        rig.wait_until_settled()
    np.testing.assert_array_equal(a.capture()["cam00"][0], b.capture()["cam00"][0])
