"""`njf calibrate` and `njf eval-calibration` on a tiny sim rig, its errors, and its parts."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from njf_cli.main import main
from njf_data.calibration.board import load_board_spec, make_board
from njf_data.calibration.bundle import Group, RigState, bundle_adjust
from njf_data.calibration.detect import detect_board
from njf_data.calibration.solve import CalibrationError, calibrate_rig
from njf_data.calibration.stage import CAMERAS_FILE, CAMERAS_SCHEMA, load_camera_views
from njf_data.dataset import CALIBRATION_DIR, Dataset
from njf_data.jsonio import read_json
from njf_data.stages import dataset_status

# Three cameras at 640x480 and six board poses: ~3 s to capture, ~2 s to calibrate.
TINY_RIG = ["--robot", "poppy-arm", "--cameras", "3", "--episodes", "1", "--steps", "1",
            "--calibration-views", "6", "--quiet"]


def njf(capsys, *args) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


@pytest.fixture(scope="module")
def captured(tmp_path_factory) -> Path:
    """A tiny rig's capture, never calibrated: tests copy it before changing anything."""
    root = tmp_path_factory.mktemp("calibrate") / "tiny"
    with pytest.raises(SystemExit) as exit_info:
        main(["capture", "sim", str(root), *TINY_RIG])
    assert exit_info.value.code == 0
    return root


@pytest.fixture(scope="module")
def calibrated(captured, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("calibrated") / "tiny"
    shutil.copytree(captured, root)
    with pytest.raises(SystemExit) as exit_info:
        main(["calibrate", str(root), "--quiet"])
    assert exit_info.value.code == 0
    return root


@pytest.fixture
def fresh_copy(captured, tmp_path) -> Path:
    root = tmp_path / "copy"
    shutil.copytree(captured, root)
    return root


def board_file(tmp_path: Path, captured: Path, **changes) -> Path:
    spec = dict(Dataset.open(captured).manifest.board, **changes)
    path = tmp_path / "board.json"
    path.write_text(json.dumps(spec))
    return path


# ------------------------------------------------------------------------------ end to end


def test_tiny_rig_calibrates_within_bounds(calibrated, capsys) -> None:
    document = read_json(calibrated / CAMERAS_FILE, CAMERAS_SCHEMA)
    assert [c["id"] for c in document["cameras"]] == ["cam00", "cam01", "cam02"]
    assert document["missing_cameras"] == []
    for camera in document["cameras"]:
        assert camera["views_used"] >= 3 and camera["corners_used"] > 100
        assert camera["reprojection_error_px"]["rms"] < 0.4  # measured 0.06-0.25
    assert abs(document["summary"]["board_scale_from_depth"] - 1) < 0.01
    code, out, _ = njf(capsys, "eval-calibration", calibrated, "--json")
    assert code == 0
    report = json.loads(out)
    assert report["rms_reprojection_px"] < 0.4
    assert report["median_center_error_mm"] < 1.5  # measured 0.28
    assert report["max_center_error_mm"] < 3.0  # measured 1.0
    assert report["median_rotation_error_deg"] < 0.1  # measured 0.018
    for name in ["rig-top.png", "rig-side.png", *[f"reprojection-cam0{i}.png" for i in range(3)]]:
        assert cv2.imread(str(calibrated / CALIBRATION_DIR / name)) is not None, name


def test_rerun_with_same_inputs_is_skipped(calibrated, capsys) -> None:
    before = (calibrated / CAMERAS_FILE).read_bytes()
    code, out, _ = njf(capsys, "calibrate", calibrated, "--json")
    assert code == 0
    stages = json.loads(out)["stages"]
    assert [(s["stage"], s["computed"], s["skipped"]) for s in stages] == [("detect-board", 0, 3), ("calibrate", 0, 1)]
    assert (calibrated / CAMERAS_FILE).read_bytes() == before
    states = {s.name: s.state for s in dataset_status(Dataset.open(calibrated))}
    assert states["detect-board"] == "done" and states["calibrate"] == "done"


def test_board_no_camera_sees_is_named_and_nothing_is_written(fresh_copy, tmp_path, capsys) -> None:
    other_board = board_file(tmp_path, fresh_copy, dictionary="DICT_4X4_50", first_tag_id=0)
    code, _, err = njf(capsys, "calibrate", fresh_copy, "--board", other_board, "--quiet")
    assert code == 1
    assert "camera cam00 never sees the board" in err and "--allow-missing" in err
    assert len(err.strip().splitlines()) == 1
    assert not (fresh_copy / CALIBRATION_DIR).exists()


def test_wrong_tag_size_is_named(fresh_copy, tmp_path, capsys) -> None:
    wrong = board_file(tmp_path, fresh_copy, tag_size_m=0.04)  # printed: 30 mm tags, 6 mm gaps
    code, _, err = njf(capsys, "calibrate", fresh_copy, "--board", wrong, "--quiet")
    assert code == 1
    assert "does not match the board's size" in err
    looks = re.search(r"tags look (\d+\.\d) mm, not 40\.0 mm", err)
    assert looks and abs(float(looks.group(1)) - 30.0) < 1.0, err  # from one view's shape: measured 30.2
    assert not (fresh_copy / CALIBRATION_DIR).exists()


def test_board_of_another_layout_is_detected_from_the_residuals(fresh_copy, tmp_path, capsys) -> None:
    swapped = board_file(tmp_path, fresh_copy, rows=5, cols=7)  # printed: 7 rows of 5
    code, _, err = njf(capsys, "calibrate", fresh_copy, "--board", swapped, "--quiet")
    assert code == 1
    assert "does not match the images" in err and "check its kind, rows, cols" in err
    assert not (fresh_copy / CALIBRATION_DIR).exists()


def test_wrong_board_scale_is_detected_from_depth(fresh_copy, tmp_path, capsys) -> None:
    larger = board_file(tmp_path, fresh_copy, tag_size_m=0.036, spacing_m=0.0072)  # the same shape, 1.2x
    code, _, err = njf(capsys, "calibrate", fresh_copy, "--board", larger, "--quiet")
    assert code == 1
    assert "does not match the board's size" in err and "tag_size_m 0.0300 and spacing_m 0.0060" in err
    assert not (fresh_copy / CALIBRATION_DIR).exists()


def test_dataset_without_calibration_session_says_so(tmp_path, capsys) -> None:
    root = tmp_path / "none"
    assert njf(capsys, "capture", "sim", root, "--robot", "finger", "--cameras", "1", "--width", "64",
               "--height", "48", "--episodes", "1", "--steps", "1", "--calibration-views", "0", "--quiet")[0] == 0
    code, _, err = njf(capsys, "calibrate", root, "--quiet")
    assert code == 1 and "no calibration session" in err


# ------------------------------------------------------------------------------ the solve


def test_missing_camera_is_an_error_unless_allowed(calibrated) -> None:
    board_spec, cameras, _ = load_camera_views(Dataset.open(calibrated))
    board = make_board(board_spec)
    cameras[1].views = {}
    with pytest.raises(CalibrationError, match="camera cam01 never sees the board .*--allow-missing"):
        calibrate_rig(board, cameras)
    result = calibrate_rig(board, cameras, allow_missing=True)
    assert [c.camera_id for c in result.cameras] == ["cam00", "cam02"]
    assert "cam01" in result.missing


def test_too_few_corners_names_the_camera_and_count(calibrated) -> None:
    board_spec, cameras, _ = load_camera_views(Dataset.open(calibrated))
    ids, pixels, depth = cameras[2].views[0]
    cameras[2].views = {0: (ids[:12], pixels[:12], depth[:12])}
    with pytest.raises(CalibrationError, match=r"camera cam02 has too few board corners: 12 in 1 usable view"):
        calibrate_rig(make_board(board_spec), cameras)


def test_refine_intrinsics_recovers_the_focal_length(calibrated, tmp_path) -> None:
    board_spec, cameras, _ = load_camera_views(Dataset.open(calibrated))
    true_K = [c.K.copy() for c in cameras]
    for camera in cameras:
        camera.K = camera.K @ np.diag([1.02, 1.02, 1.0])  # a capture whose focal length is 2% off
    result = calibrate_rig(make_board(board_spec), cameras, refine_intrinsics=True)
    for camera, K in zip(result.cameras, true_K):
        assert abs(camera.K[0, 0] - K[0, 0]) < 6.0  # from 12.5 px off; measured within 3 px
        assert np.sqrt(np.mean(camera.errors_px ** 2)) < 0.4


# ------------------------------------------------------------------------------ the parts


def test_edge_refined_corners_are_unbiased_on_an_ideal_image() -> None:
    """An area-sampled board image: OpenCV's sub-pixel corners sit ~0.27 px inside each tag; ours do not."""
    spec = load_board_spec({"kind": "aruco_grid", "dictionary": "DICT_APRILTAG_36h11", "rows": 3, "cols": 4,
                            "tag_size_m": 0.03, "spacing_m": 0.006, "first_tag_id": 0}, None)
    board = make_board(spec)
    texels_per_m, downscale, margin = 160 / 0.03, 8, 40
    size = (round((4 * 0.03 + 3 * 0.006) * texels_per_m), round((3 * 0.03 + 2 * 0.006) * texels_per_m))
    texture = cv2.copyMakeBorder(board.cv_board.generateImage(size, marginSize=0, borderBits=1),
                                 margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    image = cv2.resize(texture, (texture.shape[1] // downscale, texture.shape[0] // downscale),
                       interpolation=cv2.INTER_AREA)
    found = detect_board(board, image)
    assert found.tags_refined == 12
    # Texel edge 0 is image coordinate -0.5 (pixel centres at integers).
    truth = (board.object_points[found.feature_ids, :2] * texels_per_m + margin) / downscale - 0.5
    assert np.abs(found.pixels - truth).max() < 0.05


def test_bundle_adjustment_recovers_exact_poses_from_a_rough_start() -> None:
    rng = np.random.default_rng(3)
    grid = np.array([[x, y, 0.0] for x in np.linspace(0, 0.2, 6) for y in np.linspace(0, 0.25, 7)])
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    truth = RigState(camera_rvec=np.array([[0.1, -0.2, 0.05], [0.3, 0.1, -0.1]]),
                     camera_tvec=np.array([[-0.1, -0.1, 0.8], [-0.05, -0.15, 0.9]]),
                     view_rvec=np.array([[0, 0, 0], [0.2, -0.1, 0.3], [-0.25, 0.15, 0.1]]),
                     view_tvec=np.array([[0, 0, 0], [0.02, -0.03, 0.05], [-0.04, 0.02, -0.03]]),
                     K=np.array([K, K]), distortion=np.zeros((2, 5)))
    groups = []
    for c in range(2):
        for v in range(3):
            group = Group(c, v, grid, np.zeros((len(grid), 2)))
            composed = cv2.composeRT(truth.view_rvec[v], truth.view_tvec[v], truth.camera_rvec[c], truth.camera_tvec[c])
            group.pixels = cv2.projectPoints(grid, composed[0], composed[1], K, np.zeros(5))[0].reshape(-1, 2)
            groups.append(group)
    start = truth.copy()
    for array in (start.camera_rvec, start.view_rvec[1:]):
        array += rng.normal(0, 0.02, array.shape)
    for array in (start.camera_tvec, start.view_tvec[1:]):
        array += rng.normal(0, 0.01, array.shape)
    result = bundle_adjust(start, groups)
    assert result.converged and result.final_cost < 1e-12
    np.testing.assert_allclose(result.state.camera_tvec, truth.camera_tvec, atol=1e-8)
    np.testing.assert_allclose(result.state.view_rvec, truth.view_rvec, atol=1e-8)
