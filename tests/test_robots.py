"""The bundled robots beyond the finger and poppy: each captures, moves, and has loadable tasks."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from conftest import njf
from njf_data.commands import denormalize
from njf_data.sim import Markers, SimRobot, load_scene, robot_info
from njf_data.sim.options import RobotOptionError
from njf_data.validate import validate_dataset
from njf_model.closed_loop import TASKS_DIR, load_task

NEW_ROBOTS = ["allegro-hand", "hsa-platform", "pneumatic-hand", "pneumatic-hand-arm"]
CHANNELS = {"allegro-hand": 16, "hsa-platform": 4, "pneumatic-hand": 15, "pneumatic-hand-arm": 17}


@pytest.mark.parametrize("robot", NEW_ROBOTS)
def test_each_robot_captures_a_tiny_valid_dataset(robot, tmp_path) -> None:
    root = tmp_path / robot
    assert njf("capture", "sim", root, "--robot", robot, "--cameras", "2", "--width", "64", "--height", "48",
               "--episodes", "1", "--steps", "2", "--calibration-views", "0", "--jacobian-every", "2",
               "--quiet") == 0
    report = validate_dataset(root)
    assert report.ok, report.problems
    manifest = json.loads((root / "njf-dataset.json").read_text())
    assert len(manifest["robot"]["commands"]) == CHANNELS[robot]


def test_the_payload_option_captures_and_is_recorded(tmp_path) -> None:
    root = tmp_path / "hsa-payload"
    assert njf("capture", "sim", root, "--robot", "hsa-platform", "--robot-option", "payload", "--cameras", "2",
               "--width", "64", "--height", "48", "--episodes", "1", "--steps", "1", "--calibration-views", "0",
               "--jacobian-every", "0", "--quiet") == 0
    assert validate_dataset(root).ok
    record = json.loads((root / ".njf/stages/capture.json").read_text())
    assert "payload" in json.dumps(record)  # the option is part of the capture's key


def _plate_tilt_deg(robot: SimRobot) -> float:
    plate = mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_BODY, "top_plate")
    return float(np.degrees(np.arccos(np.clip(robot.data.xmat[plate][8], -1, 1))))


def test_the_payload_tilts_the_platform_at_rest_and_keeps_the_rig() -> None:
    bare, loaded = load_scene("hsa-platform"), load_scene("hsa-platform", options=["payload"])
    tilts = []
    for scene in (bare, loaded):
        robot = SimRobot(scene)
        settled, _ = robot.settle()
        assert settled
        tilts.append(_plate_tilt_deg(robot))
    assert tilts[0] < 0.5 and tilts[1] > 3.0, f"plate tilt without / with payload: {tilts}"
    # The cameras and the world frame come from the bare robot, so a model trained without the
    # payload is controlled with it from the same cameras.
    np.testing.assert_allclose(bare.world_from_mujoco, loaded.world_from_mujoco)
    np.testing.assert_allclose(bare.bounds_min, loaded.bounds_min)
    assert any(name.startswith("payload_") for name in loaded.robot_body_names)


def test_an_unknown_robot_option_is_one_clear_error(capsys) -> None:
    with pytest.raises(RobotOptionError, match="has no option 'anvil'; its options: payload"):
        load_scene("hsa-platform", options=["anvil"])
    assert robot_info("hsa-platform")["options"] == ["payload"] and robot_info("allegro-hand")["options"] == []
    assert njf("capture", "sim", "unused", "--robot", "allegro-hand", "--robot-option", "payload") == 1
    assert "allegro-hand has no option 'payload'; its options: none" in capsys.readouterr().err


@pytest.mark.parametrize("robot", NEW_ROBOTS)
def test_every_channel_moves_some_marker(robot) -> None:
    scene = load_scene(robot)
    markers = Markers.for_scene(scene)
    robot_ = SimRobot(scene)
    robot_.settle(max_time=1.0)
    start, home = robot_.save_state(), markers.positions(robot_)
    low, high = robot_.command_low, robot_.command_high
    for channel, name in enumerate(robot_.command_names):
        robot_.restore_state(start)
        u = np.zeros(len(low))
        u[channel] = 0.4
        robot_.set_command(denormalize(u, low, high))
        robot_.settle(max_time=1.0)
        moved_mm = np.linalg.norm(markers.positions(robot_) - home, axis=1).max() * 1e3
        assert moved_mm > 1.0, f"{robot}: channel {name} moves no marker ({moved_mm:.2f} mm)"


def test_fingertips_are_found_by_their_marker_names() -> None:
    for robot, fingers in (("allegro-hand", 4), ("pneumatic-hand", 5), ("pneumatic-hand-arm", 5)):
        names = Markers.for_scene(load_scene(robot)).names
        assert sum(n.startswith("fingertip_") for n in names) == fingers, names


def test_every_bundled_task_loads_and_fits_its_robot() -> None:
    for path in sorted(TASKS_DIR.glob("*.json")):
        task = load_task(path.stem)
        info = robot_info(task.robot)
        assert task.commands.shape[1] == len(info["command_names"]), path.name
        assert np.all(np.abs(task.commands) <= 1), path.name
        assert set(task.robot_options) <= set(info["options"]), path.name
        if task.objects:  # the scene objects build
            scene = load_scene(task.robot, objects=task.objects)
            assert sum(scene.model.geom(g).name.startswith("njf_object_") for g in range(scene.model.ngeom)) \
                == len(task.objects)
    payload_tasks = [load_task(p.stem) for p in TASKS_DIR.glob("hsa-*-payload.json")]
    assert len(payload_tasks) == 4 and all(t.robot_options == ("payload",) and not t.reference_robot_options
                                           for t in payload_tasks)
