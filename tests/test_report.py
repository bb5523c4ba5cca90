"""The demo's HTML report from fixture files: its content, and its rendering in a real headless Chromium."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from njf_model.demo import demo_plan, step_commands
from njf_model.report import write_demo_report


def _stat(mean: float) -> dict:
    return {"mean": mean, "std": 0.1 * mean, "count": 4}


def _png(path: Path, colour: tuple[int, int, int], size: tuple[int, int] = (96, 64)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    picture = np.full((size[1], size[0], 3), colour, np.uint8)
    cv2.putText(picture, path.stem[:8], (4, size[1] // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.imwrite(str(path), picture)


def _camera(i: int) -> dict:
    angle = 2 * np.pi * i / 3
    centre = np.array([0.5 * np.cos(angle), 0.5 * np.sin(angle), 0.3])
    forward = -centre / np.linalg.norm(centre)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(forward, right), forward], 1)
    pose[:3, 3] = centre
    return {"id": f"cam{i:02d}", "width": 64, "height": 48, "K": [[60, 0, 31.5], [0, 60, 23.5], [0, 0, 1]],
            "world_from_camera": pose.tolist(), "views_used": 6, "corners_used": 300 + i, "outliers_rejected": i,
            "reprojection_error_px": {"rms": 0.1 + 0.25 * i, "mean": 0.1, "median": 0.1, "p90": 0.2, "p99": 0.3,
                                      "max": 0.4}}


def make_demo_folder(out: Path) -> None:
    """The files a demo leaves, small and made up, in the layout of njf_model/demo.py."""
    cameras = [_camera(i) for i in range(3)]
    calibration = out / "dataset" / "calibration" / "cameras.json"
    calibration.parent.mkdir(parents=True)
    calibration.write_text(json.dumps({"cameras": cameras, "missing_cameras": [], "summary": {
        "rms_reprojection_px": 0.6, "worst_camera": "cam02"}}))
    evals = out / "eval"
    (evals / "depth-flow").mkdir(parents=True)
    (evals / "calibration.json").write_text(json.dumps({
        "cameras": [{"id": c["id"], "center_error_mm": 0.2, "rotation_error_deg": 0.01} for c in cameras],
        "median_center_error_mm": 0.2, "median_rotation_error_deg": 0.01}))
    per_camera = {"flow_epe_robot_px": 0.9, "flow_epe_all_px": 0.05, "flow_outlier_rate_robot": 0.04,
                  "track_position_accuracy": 0.87, "track_occlusion_accuracy": 0.95, "track_average_jaccard": 0.8,
                  "mask_iou": 0.91}
    (evals / "motion.json").write_text(json.dumps({"flow_method": "dis", "flow_oracle": False, **per_camera,
                                                   "per_camera": {c["id"]: per_camera for c in cameras}}))
    predictors = {"model": {"overall": _stat(40.0), "input_view": _stat(40.0), "other_views": _stat(41.0)},
                  "zero_motion": {"overall": _stat(0.3)}, "train_mean": {"overall": _stat(90.0)}}
    (evals / "depth-flow" / "metrics.json").write_text(json.dumps({
        "checkpoint_step": 400, "split": "test", "samples": 1, "images": 3, "views": "input", "resolution": [64, 48],
        "headline_reference": "groundtruth", "depth_error_robot_mm": 40.0, "depth_error_all_mm": 50.0,
        "flow_error_robot_px": 0.35, "flow_error_all_px": 0.06, "jacobian": None,
        "metrics": {"depth_groundtruth_robot_mm": predictors, "flow_groundtruth_robot_px": predictors}}))
    (out / "run").mkdir()
    (out / "run" / "metrics.jsonl").write_text("".join(
        json.dumps({"step": s, "total": 1 / s, "rgb": 0.1, "depth": 0.5, "flow": 0.2, "rays_per_s": 4000.0}) + "\n"
        for s in range(10, 110, 10)))
    for name, colour in (("jacobian", (40, 40, 200)), ("motion", (40, 160, 40)), ("depth", (200, 120, 40))):
        _png(out / "visualize" / f"{name}.png", colour)
    run = {"final_marker_error_mm": 2.5, "final_tip_error_mm": 3.0, "steps": 20, "stop_reason": "reached",
           "reference_steps_done": 13, "reference_steps": 13, "loop_hz": 7.0, "final_rms_px": 0.21,
           "final_true_rms_px": 1.87}
    (out / "control").mkdir()
    (out / "control" / "control-poses.json").write_text(json.dumps({
        "robot": "finger", "camera": "cam00", "checkpoint_step": 400,
        "scenarios": {"clean": {**run, "baseline": {**run, "final_marker_error_mm": 0.8}}}}))
    _png(out / "control" / "control-poses-clean.png", (230, 230, 230))
    _png(out / "control" / "control-poses-clean-sheet.png", (120, 120, 120))


@pytest.fixture
def report(tmp_path: Path) -> tuple[Path, str]:
    out = tmp_path / "demo"
    make_demo_folder(out)
    plan = demo_plan("finger", quick=True)
    steps = {"data-stages": {"seconds": 61.0, "computed": True, "command": ""},
             "train": {"seconds": 120.0, "computed": False, "command": step_commands(plan, out)["train"]}}
    path = write_demo_report(out, plan, step_commands(plan, out), steps)
    return path, path.read_text()


def test_the_page_has_every_section_with_commands_and_targets(report) -> None:
    path, page = report
    for heading in ("Steps", "Calibration", "Motion: flow, tracks, masks", "Training",
                    "Depth and flow on held-out data", "Jacobian field pictures",
                    "Closed-loop control from one camera"):
        assert f"<h2>{heading}</h2>" in page
    assert "0.21 / 1.87" in page  # the loop's own end distance beside the true one
    assert "njf calibrate " in page and "njf eval-calibration " in page and "njf eval-motion " in page
    assert "njf eval-depth-flow " in page and "njf eval-control " in page and "njf visualize " in page
    assert "≤ 5 (issue 7)" in page and "≥ 0.9 (issue 5)" in page and "≤ 3 (issue 9)" in page
    assert 'class="met"' in page and 'class="missed"' in page  # mask IoU 0.91 met; depth 40 mm not
    assert "reused (unchanged)" in page
    assert "<script" not in page and not path.with_suffix(".html.partial").exists()


def test_every_picture_is_inline_and_decodes(report) -> None:
    _, page = report
    sources = re.findall(r'<img alt="[^"]*" src="([^"]+)"', page)
    assert len(sources) >= 7  # rig, loss curve, three Jacobian pictures, control plot and sheet
    for source in sources:
        assert source.startswith("data:image/png;base64,")
        picture = cv2.imdecode(np.frombuffer(base64.b64decode(source.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert picture is not None and picture.size > 0


def test_a_missing_step_is_said_not_hidden(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    make_demo_folder(out)
    shutil.rmtree(out / "control")
    plan = demo_plan("finger", quick=True)
    page = write_demo_report(out, plan, step_commands(plan, out), {}).read_text()
    assert "control task poses: not available" in page


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="chromium is not installed (scripts/setup.sh installs it from "
                                                "Debian's packages: apt-get install chromium)")
def test_the_page_renders_in_headless_chromium(report, tmp_path: Path) -> None:
    path, _ = report
    shot = tmp_path / "report.png"
    done = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                           "--window-size=1200,2400", f"--screenshot={shot}", path.resolve().as_uri()],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    picture = cv2.imread(str(shot))
    assert picture is not None and picture.shape[:2] == (2400, 1200)
    ink = (picture < 200).any(axis=2)  # text, table lines and pictures; the page itself is white
    assert ink.mean() > 0.02, "the screenshot is (nearly) blank"
    assert ink[:200].mean() > 0.005, "nothing drawn at the top of the page (the title and the first paragraph)"
    assert (np.abs(picture.astype(int) - picture.mean(axis=2, keepdims=True)).max(axis=2) > 60).mean() > 0.001, \
        "no colour at all: the inline pictures did not render"
