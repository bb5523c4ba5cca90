"""The capture stage through the runner, with a fake rig standing in for the sim."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from njf_data.capture import read_episode
from njf_data.capture.protocol import sample_next_command
from njf_data.capture.stage import run_capture
from njf_data.errors import DatasetError, NjfError
from njf_data.stages import dataset_status
from njf_data.validate import validate_dataset

PARAMS = {"driver": "fake_rig:FakeRig", "driver_options": {"width": 32, "height": 24}, "episodes": 3, "steps": 4,
          "seed": 7, "calibration_views": 0, "delta_fraction": 0.2}


def files(root: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((root / "capture").glob("*.mcap"))}


def test_capture_writes_a_valid_dataset(tmp_path: Path) -> None:
    dataset, result = run_capture(tmp_path / "ds", PARAMS)
    assert result.computed == 3
    assert validate_dataset(dataset.root).ok
    assert {s.name: s.state for s in dataset_status(dataset)}["capture"] == "done"
    info, observations = read_episode(dataset.path("capture/episode-0001.mcap"))
    assert info.observations == 5 and len(observations) == 5
    commands = np.array([o.command for o in observations])
    steps = np.abs(np.diff(commands, axis=0))
    assert np.all(steps <= 0.2 * 2.0 + 1e-12), "each δu stays within delta_fraction of the range"
    assert np.all(commands >= -1) and np.all(commands <= 1)


def test_same_seed_gives_identical_bytes_and_workers_do_not_matter(tmp_path: Path) -> None:
    run_capture(tmp_path / "a", PARAMS)
    run_capture(tmp_path / "b", PARAMS, workers=2)
    assert files(tmp_path / "a") == files(tmp_path / "b")
    episodes = files(tmp_path / "a")
    assert episodes["episode-0000.mcap"] != episodes["episode-0001.mcap"], "episodes draw different commands"


def test_rerun_resumes_and_changed_settings_are_refused(tmp_path: Path) -> None:
    run_capture(tmp_path / "ds", PARAMS)
    _, again = run_capture(tmp_path / "ds", PARAMS)
    assert again.computed == 0
    with pytest.raises(DatasetError, match="already holds a capture with other episodes"):
        run_capture(tmp_path / "ds", {**PARAMS, "episodes": 5})


def test_bad_driver_is_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(NjfError, match="cannot load driver 'fake_rig:Nope'"):
        run_capture(tmp_path / "ds", {**PARAMS, "driver": "fake_rig:Nope"})
    with pytest.raises(NjfError, match="has no calibration board"):
        run_capture(tmp_path / "ds", {**PARAMS, "calibration_views": 3})
    assert not (tmp_path / "ds").exists()


def test_next_command_is_clipped_to_the_safe_range() -> None:
    rng = np.random.default_rng(0)
    low, high = np.array([0.0]), np.array([1.0])
    values = [sample_next_command(rng, np.array([0.99]), low, high, 0.5)[0] for _ in range(200)]
    assert min(values) >= 0.49 and max(values) == 1.0


def test_channels_per_step_moves_only_that_many_channels(tmp_path: Path) -> None:
    dataset, _ = run_capture(tmp_path / "ds", {**PARAMS, "channels_per_step": 1})
    moved = []
    for episode in ("episode-0000", "episode-0001", "episode-0002"):
        _, observations = read_episode(dataset.path(f"capture/{episode}.mcap"))
        steps = np.diff(np.array([o.command for o in observations]), axis=0)
        moved += list((np.abs(steps) > 0).sum(axis=1))
    assert max(moved) == 1 and sum(moved) >= len(moved) - 1, "one channel moves per step (clipping may hold it)"


def test_every_channel_moving_draws_the_same_commands_as_before() -> None:
    low, high, start = -np.ones(3), np.ones(3), np.zeros(3)
    a = sample_next_command(np.random.default_rng(3), start, low, high, 0.2)
    b = sample_next_command(np.random.default_rng(3), start, low, high, 0.2, channels_per_step=3)
    c = sample_next_command(np.random.default_rng(3), start, low, high, 0.2, channels_per_step=2)
    assert np.array_equal(a, b)
    assert (c == 0).sum() == 1 and np.array_equal(c[c != 0], a[c != 0]), "k < n holds the others, same draws"


def test_channels_per_step_outside_the_robot_is_refused(tmp_path: Path) -> None:
    with pytest.raises(NjfError, match="--channels-per-step must be between 1 and the robot's"):
        run_capture(tmp_path / "ds", {**PARAMS, "channels_per_step": 9})
    assert not (tmp_path / "ds").exists()
