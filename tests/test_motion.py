"""`njf extract-flow`, `njf track` and `njf eval-motion` on the finger sim, scored against ground truth."""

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

from conftest import FINGER_128
from conftest import njf_output as njf
from njf_cli.main import main
from njf_data.dataset import Dataset
from njf_data.motion.flow import DEFAULT_FOREGROUND_MARGIN_PX, background_masks, dis_estimator, masked_flow
from njf_data.motion.evaluate import tapvid_counts, tapvid_metrics
from njf_data.motion.storage import FLOW_PX_PER_UNIT, Tracks, read_flow, write_flow
from njf_data.motion.tracking import sample_flow
from njf_data.stages import read_record
from njf_data.validate import validate_dataset

FINGER = FINGER_128


def _run(*args) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in args])
    assert exit_info.value.code == 0, args


@pytest.fixture(scope="module")
def motion_dataset(tmp_path_factory) -> Dataset:
    """Finger sim, 2 episodes of 6 steps, with flow, masks and tracks (the defaults)."""
    root = tmp_path_factory.mktemp("motion") / "finger"
    _run("capture", "sim", root, *FINGER, "--episodes", "2", "--steps", "6", "--quiet")
    for stage in ("extract-flow", "segment", "track"):
        _run(stage, root, "--quiet")
    return Dataset.open(root)


def evaluation(capsys, root: Path) -> dict:
    code, out, err = njf(capsys, "eval-motion", root, "--json")
    assert code == 0, err
    return json.loads(out)


def test_outputs_validate_and_have_the_documented_shapes(motion_dataset: Dataset) -> None:
    report = validate_dataset(motion_dataset.root)
    assert report.ok, report.problems
    for episode in motion_dataset.manifest.episodes_of("robot"):
        for camera in motion_dataset.manifest.camera_ids:
            with np.load(motion_dataset.path(f"flow/{episode.id}/{camera}.npz")) as f:
                assert f["flow"].shape == (6, 96, 128, 2) and f["flow"].dtype == np.int16
                assert float(f["px_per_unit"]) == FLOW_PX_PER_UNIT
            tracks = Tracks.load(motion_dataset.path(f"tracks/{episode.id}/{camera}.npz"))
            n = len(tracks.query_xy)
            assert tracks.positions.shape == (n, 7, 2) and tracks.visible.shape == (n, 7)
            assert tracks.visible[:, 0].all() and (tracks.query_frame == 0).all()
    record = read_record(motion_dataset, "extract-flow")
    assert record.params["method"] == "dis" and record.params["oracle"] is False


def test_flow_tracks_and_masks_meet_the_measured_bounds(capsys, motion_dataset: Dataset) -> None:
    report = evaluation(capsys, motion_dataset.root)
    assert report["flow_oracle"] is False
    # Measured here (128x96, defaults): robot EPE 0.40 px, all pixels 0.029 px, outliers 1.9 %,
    # track PA 0.94, occlusion accuracy 0.997, mask IoU 0.74 (0.59 in cam00, which sees the finger end-on);
    # with --background kept: 0.48, 0.039, 2.9 %, 0.94, 0.99, 0.74.
    assert report["flow_epe_robot_px"] < 0.8
    assert report["flow_epe_all_px"] < 0.08
    assert report["flow_outlier_rate_robot"] < 0.08
    assert report["track_position_accuracy"] > 0.85
    assert report["track_occlusion_accuracy"] > 0.9
    assert report["mask_iou"] > 0.62
    assert set(report["per_camera"]) == {"cam00", "cam01", "cam02"}


def _thin_bar_episode(steps: int = 6, speed_px: int = 12):
    """A 4 px wide bar sliding ``speed_px`` per frame over a textured wall: rgb, depth (bar at 0.6 m, wall at
    1 m), K, and each frame's bar mask."""
    rng = np.random.default_rng(0)
    height, width = 96, 128
    texture = cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3)).astype(np.uint8), (3, 3), 0)
    rgb, depth, bars = [], [], []
    for t in range(steps):
        bar = np.zeros((height, width), bool)
        bar[30:70, 20 + speed_px * t:24 + speed_px * t] = True
        image, d = texture.copy(), np.full((height, width), 1.0, np.float32)
        image[bar], d[bar] = (230, 120, 40), 0.6
        rgb.append(image), depth.append(d), bars.append(bar)
    return rgb, np.stack(depth), np.array([[100.0, 0, 64], [0, 100, 48], [0, 0, 1]]), bars


def test_masking_the_background_finds_a_thin_link_that_moves_past_its_width() -> None:
    rgb, depth, K, bars = _thin_bar_episode()
    estimate = dis_estimator("fine")
    painted, static = background_masks(depth, K, DEFAULT_FOREGROUND_MARGIN_PX)
    for t in range(len(rgb) - 1):
        raw = estimate(rgb[t], rgb[t + 1])
        masked = masked_flow(estimate, rgb[t], rgb[t + 1], painted[t], painted[t + 1], static[t])
        bar_error = lambda flow: np.linalg.norm(flow[bars[t]] - [12, 0], axis=-1).mean()  # noqa: E731
        # Measured: raw DIS keeps the bar still (error 12 px in every pair), masked 1.2-2.4 px.
        assert bar_error(raw) > 8 and bar_error(masked) < 3
        assert np.abs(masked[~bars[t] & static[t]]).max() == 0  # the wall does not move


def test_a_camera_where_nothing_stands_out_by_depth_keeps_its_raw_frames(tmp_path: Path, capsys) -> None:
    _, depth, K, _ = _thin_bar_episode()
    assert background_masks(np.zeros_like(depth), K, DEFAULT_FOREGROUND_MARGIN_PX) is None
    # At 32x24 the finger is a few pixels, lost in the depth's median filter in cam00 (measured; cam01 keeps
    # some): the stage goes on with the raw frames there and says so per unit.
    root = tmp_path / "tiny"
    _run("capture", "sim", root, "--robot", "finger", "--cameras", "2", "--width", "32", "--height", "24",
         "--calibration-views", "0", "--episodes", "1", "--steps", "2", "--quiet")
    _run("extract-flow", root, "--quiet")
    units = read_record(Dataset.open(root), "extract-flow").units.values()
    assert sorted(u["info"]["background_masked"] for u in units) == [False, True]


def test_kept_background_is_recorded_and_differs_from_masked(tmp_path: Path, capsys, motion_dataset: Dataset) -> None:
    root = tmp_path / "kept"
    _run("capture", "sim", root, *FINGER, "--episodes", "1", "--steps", "3", "--quiet")
    code, out, _ = njf(capsys, "extract-flow", root, "--background", "kept", "--json")
    assert code == 0 and json.loads(out)["params"]["background"] == "kept"
    kept = read_flow(root / "flow/episode-0000/cam01.npz")
    code, out, _ = njf(capsys, "extract-flow", root, "--json")  # the default: a new key, so it recomputes
    assert code == 0 and json.loads(out)["params"]["background"] == "masked"
    assert read_record(Dataset.open(root), "extract-flow").params["foreground_margin_px"] == DEFAULT_FOREGROUND_MARGIN_PX
    assert not np.array_equal(kept, read_flow(root / "flow/episode-0000/cam01.npz"))


def test_groundtruth_oracle_is_exact_and_marked(tmp_path: Path, capsys, motion_dataset: Dataset) -> None:
    root = tmp_path / "oracle"
    _run("capture", "sim", root, *FINGER, "--episodes", "1", "--steps", "3", "--quiet")
    code, out, _ = njf(capsys, "extract-flow", root, "--method", "groundtruth", "--json")
    assert code == 0 and json.loads(out)["params"]["oracle"] is True
    record = read_record(Dataset.open(root), "extract-flow")
    assert record.params["oracle"] is True and all(u["info"]["oracle"] for u in record.units.values())
    report = evaluation(capsys, root)
    assert report["flow_oracle"] is True
    assert report["flow_epe_robot_px"] < 1 / 64 + 1e-6  # only the storage's quantisation


def test_raft_without_torchvision_or_weights_is_one_line(tmp_path: Path, capsys, motion_dataset: Dataset) -> None:
    code, out, err = njf(capsys, "extract-flow", motion_dataset.root, "--method", "raft")
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and err.startswith("error: --method raft needs")
    assert "torchvision" in err and "--raft-weights" in err


def test_groundtruth_on_a_dataset_without_truth_is_refused(dataset, capsys) -> None:
    code, _, err = njf(capsys, "extract-flow", dataset.root, "--method", "groundtruth")
    assert code == 1 and "oracle" in err and err.count("\n") == 1


def test_track_needs_segment_first(tmp_path: Path, capsys) -> None:
    root = tmp_path / "bare"
    _run("capture", "sim", root, *FINGER, "--episodes", "1", "--steps", "2", "--quiet")
    code, _, err = njf(capsys, "track", root)
    assert code == 1 and "extract-flow" in err and err.count("\n") == 1


def test_given_queries_are_tracked_backwards_and_forwards(tmp_path: Path, capsys, motion_dataset: Dataset) -> None:
    tracks = Tracks.load(motion_dataset.path("tracks/episode-0000/cam01.npz"))
    middle = tracks.positions[:5, 3]  # sampled points as they are at frame 3
    queries = tmp_path / "queries.json"
    queries.write_text(json.dumps({"cam01": [[3, float(x), float(y)] for x, y in middle]}))
    code, _, err = njf(capsys, "track", motion_dataset.root, "--queries", queries, "--quiet")
    assert code == 0, err
    given = Tracks.load(motion_dataset.path("tracks/episode-0000/cam01.npz"))
    assert (given.query_frame == 3).all() and given.positions.shape == (5, 7, 2)
    # Tracked back to frame 0 they land near where the sampled tracks started.
    assert np.median(np.linalg.norm(given.positions[:, 0] - tracks.positions[:5, 0], axis=1)) < 2.0
    _run("track", motion_dataset.root, "--quiet")  # back to the defaults for the other tests


def test_flow_storage_round_trip_is_within_quantisation(tmp_path: Path) -> None:
    flow = np.random.default_rng(0).normal(0, 30, (2, 5, 7, 2)).astype(np.float32)
    write_flow(tmp_path / "f.npz", flow)
    first = (tmp_path / "f.npz").read_bytes()
    assert np.abs(read_flow(tmp_path / "f.npz") - flow).max() <= FLOW_PX_PER_UNIT / 2 + 1e-6
    write_flow(tmp_path / "f.npz", flow)
    assert (tmp_path / "f.npz").read_bytes() == first  # no timestamps in the zip


def test_tapvid_metrics_exact_values() -> None:
    true = np.zeros((2, 3, 2))
    pred = true.copy()
    pred[1, 2] = [3.0, 0.0]  # 3 px off: within 4, 8, 16 px only
    visible = np.ones((2, 3), bool)
    scored = np.ones((2, 3), bool)
    scored[:, 0] = False  # the query frame
    metrics = tapvid_metrics(tapvid_counts(pred, visible, true, visible, scored))
    assert metrics["track_position_accuracy"] == pytest.approx((0.75 + 0.75 + 1 + 1 + 1) / 5)
    assert metrics["track_occlusion_accuracy"] == 1.0
    assert metrics["track_average_jaccard"] == pytest.approx((3 / 5 + 3 / 5 + 1 + 1 + 1) / 5)


def _outputs(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted((root / "flow").rglob("*.npz"))}


def test_killed_extract_flow_resumes_to_the_same_bytes(tmp_path: Path, capsys) -> None:
    root = tmp_path / "kill"
    _run("capture", "sim", root, *FINGER, "--episodes", "4", "--steps", "4", "--quiet")
    _run("extract-flow", root, "--method", "farneback", "--quiet")
    whole = _outputs(root)
    assert len(whole) == 12
    record_path = root / ".njf/stages/extract-flow.json"
    proc = subprocess.Popen([sys.executable, "-m", "njf_cli.main", "extract-flow", str(root), "--method",
                             "farneback", "--force", "--quiet"],
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    deadline = time.monotonic() + 60
    killed_partial = False
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            record = json.loads(record_path.read_text())
        except (OSError, ValueError):
            continue
        if not record["complete"] and len(record["units"]) >= 2:
            proc.send_signal(signal.SIGKILL)
            killed_partial = True
            break
        time.sleep(0.01)
    proc.wait()
    if killed_partial:
        code, out, _ = njf(capsys, "status", root, "--json")
        assert next(s for s in json.loads(out) if s["stage"] == "extract-flow")["state"] == "partial"
    code, out, _ = njf(capsys, "extract-flow", root, "--method", "farneback", "--json")
    assert code == 0
    assert _outputs(root) == whole


def test_flow_is_sampled_at_more_points_than_opencv_takes_in_one_row() -> None:
    # cv2.remap refuses maps of 32767 columns or more; a 3-pixel grid on a 640x480 frame has ~34,000 points.
    ys, xs = np.mgrid[0:48, 0:64].astype(np.float32)
    flow = np.stack([0.5 * xs, -0.25 * ys + 1.0], axis=-1)  # bilinear sampling of a linear field is exact
    rng = np.random.default_rng(0)
    points = rng.uniform([0, 0], [63, 47], size=(40_000, 2)).astype(np.float32)
    sampled = sample_flow(flow, points)
    expected = np.stack([0.5 * points[:, 0], -0.25 * points[:, 1] + 1.0], axis=-1)
    assert sampled.shape == (40_000, 2)
    np.testing.assert_allclose(sampled, expected, atol=1e-2)  # remap interpolates in fixed point (1/32 px)
    assert sample_flow(flow, np.zeros((0, 2), np.float32)).shape == (0, 2)
