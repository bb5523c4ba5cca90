"""`njf capture sim`: datasets from the bundled sim through the capture protocol, with ground truth."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from njf_cli.main import main
from njf_data.capture import read_episode
from njf_data.commands import normalize, safe_range
from njf_data.dataset import Dataset
from njf_data.stages import read_record, record_path
from njf_data.validate import validate_dataset

FINGER = ["--robot", "finger", "--cameras", "3", "--width", "64", "--height", "48", "--calibration-views", "0"]

NO_ACTUATORS_XML = """<mujoco model="statue"><worldbody>
  <body name="block"><joint name="hinge" axis="0 0 1"/><geom type="box" size="0.05 0.05 0.05"/></body>
</worldbody></mujoco>"""

# Not one of ours: a slide-and-hinge gantry with a motor on the hinge and no floor or lights.
USER_MODEL_XML = """<mujoco model="gantry">
  <compiler angle="radian"/>
  <worldbody>
    <body name="carriage" pos="0 0 0.05">
      <joint name="rail" type="slide" axis="1 0 0" range="-0.05 0.05"/>
      <geom type="box" size="0.03 0.02 0.01" rgba="0.2 0.6 0.9 1"/>
      <body name="arm" pos="0 0 0.01">
        <joint name="swing" axis="0 1 0" range="-0.8 0.8"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.08" size="0.008"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position joint="rail" kp="200" ctrlrange="-0.05 0.05"/>
    <motor joint="swing" gear="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>"""


def njf(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


@pytest.fixture(scope="module")
def finger_dataset(tmp_path_factory) -> Dataset:
    root = tmp_path_factory.mktemp("sim") / "finger"
    with pytest.raises(SystemExit) as exit_info:
        main(["capture", "sim", str(root), *FINGER, "--episodes", "2", "--steps", "5", "--delta-fraction", "0.05",
              "--quiet"])
    assert exit_info.value.code == 0
    return Dataset.open(root)


def test_finger_dataset_validates(finger_dataset: Dataset) -> None:
    report = validate_dataset(finger_dataset.root)
    assert report.ok, report.problems
    assert report.checked["episodes"] == 2 and report.checked["observations"] == 12
    manifest = finger_dataset.manifest
    assert manifest.robot.name == "finger" and manifest.robot.source == "sim"
    assert manifest.robot.command_names == ["knuckle", "middle"]
    assert [c.id for c in manifest.cameras] == ["cam00", "cam01", "cam02"]
    truth = json.loads(finger_dataset.path("groundtruth/episode-0000/cameras.json").read_text())
    info, _ = read_episode(finger_dataset.path("capture/episode-0000.mcap"))
    for camera in truth["cameras"]:
        np.testing.assert_array_equal(info.cameras[camera["id"]].K, camera["K"])  # published as a camera would


def _warp_errors(dataset: Dataset, episode: str) -> tuple[float, float]:
    """Mean |I_t - I_t+1(p + flow)| on robot pixels that stay visible, and the same without the warp."""
    _, observations = read_episode(dataset.path(f"capture/{episode}.mcap"))
    warped_errors, unwarped_errors = [], []
    for t in range(len(observations) - 1):
        truth = np.load(dataset.path(f"groundtruth/{episode}/obs-{t:06d}.npz"))
        following = np.load(dataset.path(f"groundtruth/{episode}/obs-{t + 1:06d}.npz"))
        for c, camera in enumerate(truth["camera_ids"]):
            now = observations[t].frames[camera].rgb.astype(np.float32)
            later = observations[t + 1].frames[camera].rgb.astype(np.float32)
            flow, occluded = truth["flow"][c], truth["occluded"][c]
            height, width = flow.shape[:2]
            xx, yy = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
            map_x, map_y = xx + flow[..., 0], yy + flow[..., 1]
            warped = cv2.remap(later, map_x, map_y, cv2.INTER_LINEAR)
            # Away from silhouettes, where bilinear sampling mixes robot and background.
            kernel = np.ones((3, 3), np.uint8)
            inside_now = cv2.erode((truth["segmentation"][c] >= 0).astype(np.uint8), kernel).astype(bool)
            inside_later = cv2.erode((following["segmentation"][c] >= 0).astype(np.uint8), kernel)
            lands_inside = cv2.remap(inside_later.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST) > 0.5
            moving = np.hypot(flow[..., 0], flow[..., 1]) > 0.5
            keep = inside_now & ~occluded & lands_inside & moving
            if keep.sum() >= 5:
                warped_errors.append(np.abs(warped - now)[keep].mean())
                unwarped_errors.append(np.abs(later - now)[keep].mean())
    assert len(warped_errors) >= 4, "the finger should move visibly in several frames"
    return float(np.mean(warped_errors)), float(np.mean(unwarped_errors))


def test_ground_truth_flow_warps_frame_t_onto_t_plus_1(finger_dataset: Dataset) -> None:
    warped, unwarped = _warp_errors(finger_dataset, "episode-0000")
    # Measured at 64x48: 5.3 grey levels with the flow against 34 without it.
    assert warped < 10.0
    assert warped < 0.35 * unwarped


def test_finite_difference_jacobian_predicts_marker_motion(finger_dataset: Dataset) -> None:
    state = np.load(finger_dataset.path("groundtruth/episode-0000/state.npz"))
    low, high = safe_range(finger_dataset.manifest.robot)
    steps = list(state["jacobian_steps"])
    assert steps == [0, 1, 2, 3, 4, 5]
    assert state["marker_jacobians"].shape == (6, len(state["marker_names"]), 3, 2)
    for t in range(5):
        jacobian = state["marker_jacobians"][steps.index(t)]
        delta = normalize(state["servo_targets"][t + 1], low, high) - normalize(state["servo_targets"][t], low, high)
        actual = state["markers"][t + 1] - state["markers"][t]
        error = np.linalg.norm(actual - jacobian @ delta) / np.linalg.norm(actual)
        assert error < 0.12, f"step {t}: J δu misses the marker motion by {error:.1%}"  # measured <= 5.5 %


def test_same_seed_gives_identical_bytes(tmp_path: Path, capsys, finger_dataset: Dataset) -> None:
    code, _, _ = njf(capsys, "capture", "sim", tmp_path / "again", *FINGER, "--episodes", "2", "--steps", "5",
                     "--delta-fraction", "0.05", "--quiet", "--workers", "2")
    assert code == 0
    for relative in ("capture/episode-0000.mcap", "capture/episode-0001.mcap", "groundtruth/episode-0001/state.npz",
                     "groundtruth/episode-0001/obs-000003.npz"):
        assert (tmp_path / "again" / relative).read_bytes() == finger_dataset.path(relative).read_bytes(), relative


def test_killed_capture_resumes_to_the_same_bytes(tmp_path: Path, capsys) -> None:
    args = [*FINGER, "--episodes", "8", "--steps", "6"]
    assert njf(capsys, "capture", "sim", tmp_path / "whole", *args, "--quiet")[0] == 0
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "njf_cli.main", "capture", "sim", str(killed), *args, "--quiet"],
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        path = killed / ".njf/stages/capture.json"
        if path.exists() and len(json.loads(path.read_text())["units"]) >= 2:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    committed = len(read_record(Dataset.open(killed), "capture").units)
    assert 2 <= committed < 8, "the kill should land mid-capture"
    code, out, _ = njf(capsys, "capture", "sim", killed, *args, "--quiet", "--json")
    assert code == 0 and json.loads(out)["skipped"] == committed
    whole_files = sorted(p.relative_to(tmp_path / "whole") for p in (tmp_path / "whole").rglob("*")
                         if p.is_file() and ".njf" not in p.parts and p.name != "njf-dataset.json")
    for relative in whole_files:
        assert (killed / relative).read_bytes() == (tmp_path / "whole" / relative).read_bytes(), relative
    assert json.loads(record_path(Dataset.open(killed), "capture").read_text())["complete"]


def test_calibration_board_is_detectable(tmp_path: Path, capsys) -> None:
    code, _, _ = njf(capsys, "capture", "sim", tmp_path / "poppy", "--robot", "poppy-arm", "--cameras", "2",
                     "--episodes", "1", "--steps", "1", "--calibration-views", "4", "--quiet")
    assert code == 0
    dataset = Dataset.open(tmp_path / "poppy")
    assert dataset.manifest.board["dictionary"] == "DICT_APRILTAG_36h11"
    info, views = read_episode(dataset.path("capture/calibration.mcap"))
    assert info.phase == "calibration" and len(views) == 4
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11),
                                       cv2.aruco.DetectorParameters())
    board_ids = set(range(dataset.manifest.board["rows"] * dataset.manifest.board["cols"]))
    for camera in info.camera_ids:
        found = []
        for view in views:
            _, ids, _ = detector.detectMarkers(cv2.cvtColor(view.frames[camera].rgb, cv2.COLOR_RGB2GRAY))
            ids = set() if ids is None else set(ids.ravel().tolist())
            assert ids <= board_ids
            found.append(len(ids))
        assert max(found) >= 20, f"{camera} reads too few tags in every view: {found}"
    poses = np.load(dataset.path("groundtruth/calibration/state.npz"))["world_from_board"]
    np.testing.assert_allclose(poses[0], np.diag([1.0, -1.0, -1.0, 1.0]))  # the first pose is the world frame


def test_user_mjcf_gives_a_valid_dataset(tmp_path: Path, capsys) -> None:
    model = tmp_path / "gantry.xml"
    model.write_text(USER_MODEL_XML)
    code, _, err = njf(capsys, "capture", "sim", tmp_path / "gantry", "--mjcf", model, "--cameras", "2",
                       "--width", "48", "--height", "36", "--episodes", "1", "--steps", "3",
                       "--calibration-views", "0", "--quiet")
    assert code == 0, err
    dataset = Dataset.open(tmp_path / "gantry")
    assert validate_dataset(dataset.root).ok
    robot = dataset.manifest.robot
    assert robot.name == "gantry" and [c.unit for c in robot.commands] == ["m", "rad"]
    assert [(c.safe_min, c.safe_max) for c in robot.commands] == [(-0.05, 0.05), (-0.8, 0.8)]
    assert read_record(dataset, "capture").params["driver_options"]["mjcf_sha256"]


def test_model_without_actuators_is_one_line_error(tmp_path: Path, capsys) -> None:
    model = tmp_path / "statue.xml"
    model.write_text(NO_ACTUATORS_XML)
    code, _, err = njf(capsys, "capture", "sim", tmp_path / "statue", "--mjcf", model)
    assert code == 1
    assert err.strip().splitlines() == [err.strip()] and err.startswith("error: ")
    assert "statue.xml: the model has no actuators" in err
    assert not (tmp_path / "statue").exists()


def test_unknown_robot_and_missing_choice(tmp_path: Path, capsys) -> None:
    code, _, err = njf(capsys, "capture", "sim", tmp_path / "x", "--robot", "hexapod")
    assert code == 1 and "no bundled robot of that name" in err and "poppy-arm" in err
    code, _, err = njf(capsys, "capture", "sim", tmp_path / "x")
    assert code == 2 and "exactly one of --robot NAME and --mjcf PATH" in err


def test_sim_robots_json(capsys) -> None:
    code, out, _ = njf(capsys, "sim", "robots", "--json")
    robots = {r["name"]: r for r in json.loads(out)}
    assert code == 0 and {"finger", "poppy-arm"} <= set(robots)
    assert len(robots["poppy-arm"]["commands"]) == 6 and robots["finger"]["commands"][0]["unit"] == "rad"
