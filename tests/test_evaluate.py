"""`njf eval-depth-flow` and `njf visualize` on a tiny trained run of the small sim robot."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import njf, tiny_finger_shards
from njf_data.jsonio import validate
from njf_data.shards import ShardIndex
from njf_data.shards import resample
from njf_data.errors import NjfError
from njf_model.evaluate import (EpisodeTruth, EvalOptions, black_patches, evaluate, evaluation_samples,
                                  paired_difference)
from njf_model.evaluate_report import write_report
from njf_model.inference import TrainedModel, image_pixels
from njf_model.visualize import LEGEND_HEIGHT, panel_scale

TINY = ["--set", "batch_size=2", "--set", "rays_per_image=64", "--set", "coarse_samples=8", "--set",
        "fine_samples=4", "--set", "model.width=32", "--set", "model.feature_dim=16", "--set",
        "model.encoder_widths=[8,16,16]", "--set", "checkpoint_every=4", "--set", "log_every=2",
        "--set", "inference_coarse_samples=12", "--set", "inference_fine_samples=4"]
SIZE = (32, 24)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    root = tiny_finger_shards(tmp_path_factory.mktemp("eval") / "finger", cameras=2, steps=4)
    out = root.parent / "run"
    assert njf("train", root, "--out", out, "--steps", "4", *TINY, "--quiet") == 0
    return out


def _truth(root: Path, episode: str, step: int) -> dict:
    """Ground truth of one observation brought to the training resolution, independently of njf_model."""
    with np.load(root / f"groundtruth/{episode}/obs-{step:06d}.npz") as data:
        obs = {k: data[k] for k in data.files}
    flow = obs["flow"].astype(np.float32)
    flow[obs["occluded"]] = np.nan
    # at a robot pixel the robot's depth (the median over its block's robot samples), as the shards have it
    return {"depth": [resample.resize_depth(d, SIZE, regions=s >= 0) for d, s in zip(obs["depth"], obs["segmentation"])],
            "robot": [resample.resize_nearest(s >= 0, SIZE) for s in obs["segmentation"]],
            "flow": [resample.resize_flow(f, SIZE) for f in flow], "capture_depth": obs["depth"]}


def test_a_sample_limit_spreads_the_samples_over_the_split(run: Path) -> None:
    folder = Path(json.loads((run / "model.json").read_text())["dataset"]) / "shards"
    everything = [(s.episode, s.step) for s in evaluation_samples(folder, "test", None)]
    picked = [(s.episode, s.step) for s in evaluation_samples(folder, "test", 2)]
    assert len(everything) >= 3 and picked == [everything[0], everything[-1]]


def test_metrics_validate_and_equal_an_independent_computation(run: Path, capsys) -> None:
    capsys.readouterr()
    assert njf("eval-depth-flow", run, "--max-samples", "2", "--json", "--quiet") == 0
    document = json.loads(capsys.readouterr().out)
    validate(document, "metrics.schema.json", "stdout")
    assert json.loads((run / "metrics.json").read_text()) == document
    assert "| depth groundtruth robot (mm) |" in (run / "metrics.md").read_text()
    assert document["samples"] == 2 and document["images"] == 2 * 2 * 2 and document["ground_truth"]
    root = Path(document["dataset"])
    model, index = TrainedModel.load(run), ShardIndex.open(root / "shards")
    far = model.far
    mine = {"depth_groundtruth_robot_mm": [], "depth_groundtruth_robot_median_mm": [], "depth_captured_all_mm": [],
            "flow_groundtruth_all_px": [], "flow_shard_robot_px": []}
    zero_motion_robot = []
    samples = sorted({(r["episode"], r["step"]) for r in document["records"]})
    assert len(samples) == 2
    for episode, step in samples:
        sample, truth = index.read(episode, step), _truth(root, episode, step)
        for i in range(2):
            encoding = model.encode(sample.input_rgb[i], sample.K[i], sample.world_from_camera[i])  # the 2x copy
            for j in range(2):
                out = model.render(encoding, sample.K[j], sample.world_from_camera[j], image_pixels(*SIZE),
                                   delta=sample.delta)
                depth, flow = out.depth.numpy().reshape(24, 32), out.flow.numpy().reshape(24, 32, 2)
                robot, gt_depth, gt_flow = truth["robot"][j], truth["depth"][j], truth["flow"][j]
                ok = robot & (gt_depth > 0) & (gt_depth <= far)
                mine["depth_groundtruth_robot_mm"].append(1000 * np.mean(np.abs(depth - gt_depth)[ok]))
                mine["depth_groundtruth_robot_median_mm"].append(1000 * np.median(np.abs(depth - gt_depth)[ok]))
                ok = (sample.depth[j] > 0) & (sample.depth[j] <= far)
                mine["depth_captured_all_mm"].append(1000 * np.mean(np.abs(depth - sample.depth[j])[ok]))
                known = ~np.isnan(gt_flow[..., 0])
                mine["flow_groundtruth_all_px"].append(np.mean(np.sqrt(((flow - gt_flow) ** 2).sum(-1))[known]))
                known_robot = ~np.isnan(sample.flow[j][..., 0]) & robot
                mine["flow_shard_robot_px"].append(np.mean(np.sqrt(((flow - sample.flow[j]) ** 2).sum(-1))[known_robot]))
                zero_motion_robot.append(np.mean(np.sqrt((sample.flow[j] ** 2).sum(-1))[known_robot]))
    for name, values in mine.items():
        overall = document["metrics"][name]["model"]["overall"]
        assert overall["count"] == 8
        assert overall["mean"] == pytest.approx(np.mean(values), rel=1e-4, abs=1e-6), name
        assert overall["std"] == pytest.approx(np.std(values), rel=1e-3, abs=1e-6), name
    assert document["depth_error_robot_mm"] == pytest.approx(np.mean(mine["depth_groundtruth_robot_mm"]), rel=1e-4)
    assert document["depth_median_error_robot_mm"] == pytest.approx(
        np.mean(mine["depth_groundtruth_robot_median_mm"]), rel=1e-4)
    assert "| depth groundtruth robot median (mm) |" in (run / "metrics.md").read_text()
    # the headlines' standard errors over the two samples, each sample's four images averaged first
    for headline, name in (("depth_error_robot_mm", "depth_groundtruth_robot_mm"),
                           ("flow_error_all_px", "flow_groundtruth_all_px")):
        per_sample = np.asarray(mine[name]).reshape(2, 4).mean(axis=1)
        assert document["standard_errors"][headline] == pytest.approx(np.std(per_sample, ddof=1) / np.sqrt(2), rel=1e-4)
    assert "Standard error over the 2 samples" in (run / "metrics.md").read_text()
    assert document["flow_error_all_px"] == pytest.approx(np.mean(mine["flow_groundtruth_all_px"]), rel=1e-4)
    zero = document["metrics"]["flow_shard_robot_px"]["zero_motion"]["overall"]["mean"]
    assert zero == pytest.approx(np.mean(zero_motion_robot), rel=1e-4)
    capture = document["metrics"]["flow_groundtruth_all_capture_px"]["model"]["overall"]["mean"]
    assert capture == pytest.approx(2 * document["flow_error_all_px"], rel=1e-6)  # 64x48 captured, 32x24 trained

    # the training split's mean flow, per camera and pixel
    train = [s for s in index.index["samples"] if s["episode"] in index.index["split"]["train"]]
    flows = np.stack([index.read(s["episode"], s["step"]).flow for s in train])
    mean_flow = np.nan_to_num(np.nanmean(flows, axis=0))
    episode, step = samples[0]
    sample = index.read(episode, step)
    record = next(r for r in document["records"] if (r["episode"], r["step"], r["input_camera"], r["target_camera"])
                  == (episode, step, sample.camera_ids[0], sample.camera_ids[1]))
    known = ~np.isnan(sample.flow[1][..., 0])
    expected = np.mean(np.sqrt(((mean_flow[1] - sample.flow[1]) ** 2).sum(-1))[known])
    assert record["values"]["train_mean"]["flow_shard_all_px"] == pytest.approx(expected, rel=1e-4)

    # marker Jacobians: project, check visibility, render, compare, all by hand for one input view
    jacobian = document["jacobian"]
    assert jacobian is not None and jacobian["markers"] > 0
    first = jacobian["records"][0]
    sample = index.read(first["episode"], first["step"])
    i = sample.camera_ids.index(first["input_camera"])
    with np.load(root / f"groundtruth/{first['episode']}/state.npz") as state:
        markers = state["markers"][first["step"]]
        gt = state["marker_jacobians"][list(state["jacobian_steps"]).index(first["step"])]
    cameras = {c["id"]: c for c in json.loads((root / f"groundtruth/{first['episode']}/cameras.json").read_text())["cameras"]}
    pose = np.asarray(cameras[first["input_camera"]]["world_from_camera"])
    rvec, _ = cv2.Rodrigues(pose[:3, :3].T)
    tvec = -pose[:3, :3].T @ pose[:3, 3]
    full, _ = cv2.projectPoints(markers, rvec, tvec, np.asarray(cameras[first["input_camera"]]["K"]), None)
    small, _ = cv2.projectPoints(markers, rvec, tvec, sample.K[i], None)
    z = (markers - pose[:3, 3]) @ pose[:3, :3][:, 2]
    capture_depth = _truth(root, first["episode"], first["step"])["capture_depth"][i]
    col, row = np.round(full[:, 0, 0]).astype(int), np.round(full[:, 0, 1]).astype(int)
    inside = (col >= 0) & (col < 64) & (row >= 0) & (row < 48)
    seen = np.where(inside, capture_depth[row.clip(0, 47), col.clip(0, 63)], -1)
    visible = inside & (np.abs(seen - z) <= np.maximum(0.005, 0.02 * z))
    assert visible.sum() == first["markers"]
    encoding = model.encode(sample.input_rgb[i], sample.K[i], sample.world_from_camera[i])
    predicted = model.render(encoding, sample.K[i], sample.world_from_camera[i],
                             small[visible, 0].astype(np.float32)).jacobian.numpy()
    relative = np.linalg.norm((predicted - gt[visible]).reshape(len(predicted), -1), axis=1) / \
        np.linalg.norm(gt[visible].reshape(len(predicted), -1), axis=1)
    assert first["relative_frobenius"] == pytest.approx(relative.tolist(), rel=1e-3)


def test_ground_truth_names_the_robot_body_at_each_robot_pixel(run: Path) -> None:
    root = Path(json.loads((run / "model.json").read_text())["dataset"])
    sample = evaluation_samples(root / "shards", "test", 1)[0]
    truth = EpisodeTruth(root, sample.episode, sample.camera_ids, SIZE)
    observed = truth.observation(sample.step)
    mine = _truth(root, sample.episode, sample.step)
    names = truth.body_names
    assert len(names) >= 2 and len(set(names)) == len(names)
    # the body image and the robot mask agree pixel for pixel, and more than one link is seen
    assert np.array_equal(observed["body"] >= 0, np.stack(mine["robot"]))
    assert observed["body"].max() < len(names)
    assert len(np.unique(observed["body"][observed["body"] >= 0])) >= 2


def test_the_robot_pixels_outside_the_robot_box_are_counted_and_scored(run: Path, tmp_path: Path) -> None:
    # The same run with its robot box (where rays are sampled) shrunk to the middle of each axis, so
    # that part of the robot lies outside it.
    narrowed = tmp_path / "narrowed"
    shutil.copytree(run, narrowed)
    meta = json.loads((narrowed / "model.json").read_text())
    low, high = np.asarray(meta["robot_box"]["low"]), np.asarray(meta["robot_box"]["high"])
    low, high = low + 0.3 * (high - low), high - 0.3 * (high - low)
    meta["robot_box"] = {"low": low.tolist(), "high": high.tolist()}
    (narrowed / "model.json").write_text(json.dumps(meta))
    document = evaluate(narrowed, options=EvalOptions(views="input", max_samples=2))
    validate(document, "metrics.schema.json", "narrowed")
    index = ShardIndex.open(Path(document["dataset"]) / "shards")
    robot_pixels = outside_pixels = 0
    outside_errors = []
    model = TrainedModel.load(narrowed)
    for record in document["records"]:
        sample = index.read(record["episode"], record["step"])
        truth = _truth(Path(document["dataset"]), record["episode"], record["step"])
        j = sample.camera_ids.index(record["target_camera"])
        depth, robot = truth["depth"][j], truth["robot"][j]
        valid = robot & (depth > 0) & (depth <= model.far)
        # lift each pixel (x, y) at its true z-depth into the world, by hand
        K, pose = sample.K[j].astype(float), sample.world_from_camera[j].astype(float)
        ys, xs = np.mgrid[0:SIZE[1], 0:SIZE[0]]
        camera = np.stack([(xs - K[0, 2]) / K[0, 0] * depth, (ys - K[1, 2]) / K[1, 1] * depth, depth], -1)
        world = camera @ pose[:3, :3].T + pose[:3, 3]
        outside = valid & ((world < low) | (world > high)).any(-1)
        assert record["robot_pixels"] == valid.sum() and record["robot_pixels_outside_box"] == outside.sum()
        robot_pixels, outside_pixels = robot_pixels + valid.sum(), outside_pixels + outside.sum()
        if outside.any():
            encoding = model.encode(model.input_image(sample, j), sample.K[j], sample.world_from_camera[j])
            rendered = model.render(encoding, sample.K[j], sample.world_from_camera[j], image_pixels(*SIZE))
            outside_errors.append(1000 * np.abs(rendered.depth.numpy().reshape(depth.shape) - depth)[outside].mean())
    assert 0 < outside_pixels < robot_pixels
    assert document["robot_outside_box_share"] == pytest.approx(outside_pixels / robot_pixels)
    assert document["depth_error_robot_outside_box_mm"] == pytest.approx(np.mean(outside_errors), rel=1e-4)
    paths = write_report(document, tmp_path / "report")
    assert "of the robot pixels lie outside the run's robot box" in paths["markdown"].read_text()


def test_occlusion_sweep_at_ratio_zero_equals_the_plain_evaluation(run: Path, tmp_path: Path) -> None:
    options = EvalOptions(views="input", max_samples=1, occlusion_ratios=(0.0, 0.5))
    document = evaluate(run, options=options)
    zero, half = document["occlusion_sweep"]
    plain = document["metrics"]
    assert zero["achieved_ratio"] == 0.0 and half["achieved_ratio"] >= 0.5
    assert zero["depth_all_mm"] == pytest.approx(plain["depth_groundtruth_all_mm"]["model"]["overall"], rel=1e-6)
    assert zero["depth_robot_mm"] == pytest.approx(plain["depth_groundtruth_robot_mm"]["model"]["overall"], rel=1e-6)
    assert half["depth_all_mm"]["mean"] != zero["depth_all_mm"]["mean"]  # the patches reach the encoder
    paths = write_report(document, tmp_path)
    plot = cv2.imread(str(paths["sweep"]))
    assert plot.shape == (420, 640, 3) and (plot < 128).mean() > 0.005  # axes, labels and points drawn


def test_black_patches_cover_at_least_the_ratio_and_are_black() -> None:
    image = np.full((24, 32, 3), 200, np.uint8)
    for ratio in (0.0, 0.2, 0.6):
        patched, covered = black_patches(image, ratio, np.random.default_rng(0))
        black = (patched == 0).all(-1)
        assert covered >= ratio and black.mean() == pytest.approx(covered)
        assert covered < ratio + 0.2 and ((patched == 200).all(-1) | black).all()


def test_visualize_writes_pictures_of_the_expected_sizes_that_are_not_blank(run: Path, capsys) -> None:
    import open3d as o3d

    index = ShardIndex.open(Path(TrainedModel.load(run).meta["dataset"]) / "shards").index
    sample = next(s for s in index["samples"] if s["episode"] in index["split"]["test"])
    capsys.readouterr()
    assert njf("visualize", run, "--sample", f"{sample['episode']}:{sample['step']}", "--camera", "cam01",
               "--json") == 0
    paths = json.loads(capsys.readouterr().out)
    s = panel_scale(32)
    width, height = 32 * s, 24 * s
    expected = {"jacobian": (height + LEGEND_HEIGHT, 2 * width), "depth": (height, 3 * width),
                "motion": (height, 3 * width)}  # the sample's δu and one panel per command channel (2)
    for name, shape in expected.items():
        picture = cv2.imread(paths[name])
        assert picture.shape[:2] == shape, name
        assert picture.std() > 10 and len(np.unique(picture.reshape(-1, 3), axis=0)) > 20, name
    jacobian_panel = cv2.imread(paths["jacobian"])[:height, width:]
    assert jacobian_panel.max() > 60  # the field is drawn, not only the dimmed image
    cloud = o3d.io.read_point_cloud(paths["pointcloud"])
    assert len(cloud.points) > 0 and cloud.has_colors()
    assert np.isfinite(np.asarray(cloud.points)).all()


def test_clear_errors(run: Path, tmp_path: Path, capsys) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert njf("eval-depth-flow", empty) == 1
    assert "no trained model" in capsys.readouterr().err
    assert njf("visualize", run, "--sample", "episode-0000") == 2
    assert njf("visualize", run, "--sample", "episode-0000:0", "--camera", "nope") == 1
    assert "choose one of cam00, cam01" in capsys.readouterr().err
    assert njf("eval-depth-flow", run, "--ratios", "0,0.2") == 2


def test_a_chosen_checkpoint_is_evaluated_and_a_missing_one_is_one_clear_error(run: Path, capsys) -> None:
    assert njf("eval-depth-flow", run, "--step", "3", "--max-samples", "1", "--views", "input", "--json") == 1
    assert "no checkpoint saved at step 3; saved: 4" in capsys.readouterr().err
    assert njf("eval-depth-flow", run, "--step", "4", "--max-samples", "1", "--views", "input", "--json",
               "--out", run / "step-4") == 0
    assert json.loads(capsys.readouterr().out)["checkpoint_step"] == 4


def _scored(errors: dict, split: str = "test") -> dict:
    """An evaluation document holding only what a paired comparison reads: per-image depth errors
    of the model, by (episode, step)."""
    records = [{"episode": episode, "step": step, "values": {"model": {"depth_groundtruth_robot_mm": e}}}
               for (episode, step), images in errors.items() for e in images]
    return {"dataset": "/somewhere/W", "split": split, "views": "input", "ground_truth": True, "records": records}


def test_a_paired_difference_is_taken_sample_by_sample_on_the_shared_samples() -> None:
    new = _scored({("e1", 0): [4.0, 6.0], ("e2", 1): [10.0, 12.0], ("e3", 0): [3.0, 3.0], ("e9", 0): [50.0]})
    old = _scored({("e1", 0): [6.0, 6.0], ("e2", 1): [12.0, 14.0], ("e3", 0): [2.0, 4.0]})
    old["dataset"] = "/elsewhere/W"  # the same capture rebuilt in another folder
    result = paired_difference(new, old)
    differences = np.array([5.0 - 6.0, 11.0 - 13.0, 3.0 - 3.0])
    assert result["samples"] == 3 and result["only_in_one"] == 1
    assert result["difference"] == pytest.approx(differences.mean())
    assert result["standard_error"] == pytest.approx(np.std(differences, ddof=1) / np.sqrt(3))
    assert (result["better_samples"], result["worse_samples"]) == (2, 0)
    assert result["mean"] == pytest.approx(19 / 3) and result["baseline_mean"] == pytest.approx(22 / 3)


def test_a_paired_difference_refuses_evaluations_of_different_samples() -> None:
    new = _scored({("e1", 0): [4.0]})
    with pytest.raises(NjfError, match="differ in split"):
        paired_difference(new, _scored({("e1", 0): [4.0]}, split="train"))
    with pytest.raises(NjfError, match="share no sample"):
        paired_difference(new, _scored({("e2", 0): [4.0]}))
    with pytest.raises(NjfError, match="unknown headline"):
        paired_difference(new, new, headline="depth")
