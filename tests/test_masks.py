"""`njf segment`: robot masks without human input, scored against the sim's segmentation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import FINGER_128
from conftest import njf_output as njf
from njf_cli.main import main
from njf_data.masks.segment import fill_holes, fit_support_plane, valid_median
from njf_data.motion.storage import read_masks

FINGER = FINGER_128


@pytest.fixture(scope="module")
def segmented(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("masks") / "finger"
    for args in (["capture", "sim", root, *FINGER, "--episodes", "1", "--steps", "6", "--seed", "3", "--quiet"],
                 ["extract-flow", root, "--quiet"], ["segment", root, "--quiet"]):
        with pytest.raises(SystemExit) as exit_info:
            main([str(a) for a in args])
        assert exit_info.value.code == 0
    return root


def test_masks_cover_every_observation_and_match_the_sim(capsys, segmented: Path) -> None:
    masks = read_masks(segmented / "masks/episode-0000/cam00.npz")
    assert masks.shape == (7, 96, 128) and masks.dtype == bool
    code, out, err = njf(capsys, "eval-motion", segmented, "--json")
    assert code == 0, err
    report = json.loads(out)
    # Measured 0.70 here (cam00 0.48: it sees the finger end-on; cam01, cam02 0.81); poppy: docs/motion.md.
    assert report["mask_iou"] > 0.6
    assert min(report["per_camera"][c]["mask_iou"] for c in ("cam01", "cam02")) > 0.72
    truth = np.load(segmented / "groundtruth/episode-0000/obs-000000.npz")["segmentation"][0] >= 0
    assert masks[0][truth].mean() > 0.7  # the robot is found, not just the background left out


def test_segment_is_deterministic(capsys, segmented: Path) -> None:
    before = (segmented / "masks/episode-0000/cam01.npz").read_bytes()
    code, _, _ = njf(capsys, "segment", segmented, "--force", "--quiet", "--workers", "2")
    assert code == 0
    assert (segmented / "masks/episode-0000/cam01.npz").read_bytes() == before


def test_segment_needs_flow_first(tmp_path: Path, capsys) -> None:
    root = tmp_path / "bare"
    with pytest.raises(SystemExit):
        main(["capture", "sim", str(root), *FINGER, "--episodes", "1", "--steps", "2", "--quiet"])
    code, _, err = njf(capsys, "segment", root)
    assert code == 1 and "run `njf extract-flow` first" in err and err.count("\n") == 1


def test_support_plane_is_found_with_the_camera_above_it() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (2000, 2))
    floor = np.column_stack([xy, 2.0 + 0.3 * xy[:, 0]])  # tilted, in front of the camera
    outliers = rng.uniform(-1, 1, (200, 3)) + [0, 0, 1.5]
    plane = fit_support_plane(np.vstack([floor, outliers]), rng)
    assert np.abs(floor @ plane[:3] + plane[3]).max() < 1e-6 and plane[3] > 0


def test_helpers() -> None:
    ring = np.zeros((5, 5), bool)
    ring[1:4, 1:4] = True
    ring[2, 2] = False
    assert fill_holes(ring)[2, 2] and not fill_holes(ring)[0, 0]
    values = np.array([[1.0], [5.0], [3.0], [0.0]])[:, :, None]
    assert valid_median(values, values > 0)[0, 0] == 3.0
