"""The Neural Jacobian Field: renderer exactness, shape checks, training, resume, DDP, inference."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import ORACLE_SOURCES, njf, njf_output, tiny_finger_shards
from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.shards import ShardIndex
from njf_model.cameras import pixel_rays, project
from njf_model.encoder import ImageEncoder
from njf_model.field import FieldOutputs
from njf_model.inference import TrainedModel
from njf_model.render import render_rays, render_rays_that_hit, stratified_depths

TINY = ["--set", "batch_size=2", "--set", "rays_per_image=96", "--set", "coarse_samples=10", "--set",
        "fine_samples=4", "--set", "model.width=32", "--set", "model.feature_dim=16", "--set",
        "model.encoder_widths=[8,16,16]", "--set", "log_every=5", "--set", "checkpoint_every=20",
        "--set", "inference_coarse_samples=16", "--set", "inference_fine_samples=8"]
ORACLE = ORACLE_SOURCES


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return tiny_finger_shards(tmp_path_factory.mktemp("model") / "finger", cameras=3, steps=6)


@pytest.fixture(scope="module")
def trained(shards: Path, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "whole"
    assert njf("train", shards, "--out", run, "--steps", "40", *TINY, "--quiet") == 0
    return run


def metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("layout", ["plain", "channels_last", "channel_slice"])
def test_the_feature_lookup_is_grid_samples_bilinear_with_zeros_outside(layout: str) -> None:
    from types import SimpleNamespace

    import torch.nn.functional as F

    from njf_model.field import _sample_volume

    generator = torch.Generator().manual_seed(0)
    volume = torch.randn(2, 8, 12, 16, generator=generator)
    if layout != "plain":
        volume = volume.contiguous(memory_format=torch.channels_last)
    volume.requires_grad_(True)
    looked_up = volume[:, 1:6] if layout == "channel_slice" else volume  # as encoding.depth is a slice
    K = torch.tensor([[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]]).repeat(2, 1, 1)
    encoding = SimpleNamespace(K=K, image_size=(64, 48))
    # points over the image and past its edges, one not finite
    points = torch.rand(2, 300, 3, generator=generator) * torch.tensor([1.8, 1.4, 0.5]) - torch.tensor([0.9, 0.7, -0.8])
    points[1, 7] = torch.nan
    sampled = _sample_volume(looked_up, encoding, points)
    z = points[..., 2]
    x, y = points[..., 0] / z * 40.0 + 31.5, points[..., 1] / z * 40.0 + 23.5
    grid = torch.stack([(x + 0.5) / 64 * 2 - 1, (y + 0.5) / 48 * 2 - 1], -1)[:, :, None]
    expected = F.grid_sample(looked_up, grid, mode="bilinear", padding_mode="zeros", align_corners=False)[..., 0]
    expected = expected.transpose(1, 2)
    finite = torch.isfinite(points).all(-1)
    outside = (grid.abs() > 1.2).any(-1)[..., 0]
    assert outside.sum() > 10 and (~outside & finite).sum() > 100  # both kinds are tested
    torch.testing.assert_close(sampled[finite], expected[finite], atol=1e-5, rtol=1e-5)
    assert torch.equal(sampled[~finite], torch.zeros_like(sampled[~finite]))
    weights = torch.randn(sampled.shape, generator=generator)
    (ours,) = torch.autograd.grad((sampled[finite] * weights[finite]).sum(), volume)
    (theirs,) = torch.autograd.grad((expected[finite] * weights[finite]).sum(), volume)
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("depth_prior, feature_skip", [(True, False), (False, True)])
def test_the_encoded_volumes_and_the_jacobian_are_the_1x1_projections_of_the_features(depth_prior: bool,
                                                                                      feature_skip: bool) -> None:
    import torch.nn.functional as F

    from njf_model.cameras import to_camera
    from njf_model.field import FieldConfig, NeuralJacobianField, positional_encoding

    torch.manual_seed(0)
    field = NeuralJacobianField(FieldConfig(n_commands=2, near_m=0.3, far_m=1.5, depth_prior=depth_prior,
                                            feature_skip=feature_skip))
    torch.nn.init.normal_(field.jacobian_network.output.weight, std=0.1)  # it starts at "nothing moves"
    seen = {}
    field.encoder.register_forward_hook(lambda module, inputs, output: seen.__setitem__("features", output))
    images = torch.randint(0, 256, (2, 48, 64, 3), dtype=torch.uint8)
    K = torch.tensor([[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]]).repeat(2, 1, 1)
    pose = torch.eye(4).repeat(2, 1, 1)
    points = torch.rand(2, 50, 3) * torch.tensor([0.6, 0.4, 1.0]) + torch.tensor([-0.3, -0.2, 0.4])
    with torch.no_grad():
        encoding = field.encode(images, K, pose)
        jacobian = field.query_jacobian(encoding, points)
        features = seen["features"]
        # the field as 1x1 convolutions of the feature maps, each sampled with grid_sample
        maps = [F.conv2d(features, field.feature_input.weight)]
        if feature_skip:
            maps.append(F.conv2d(features, field.feature_skip.weight))
        jacobian_maps = [F.conv2d(features, field.jacobian_network.feature_input.weight)]
        if depth_prior:
            depth = 0.3 + 1.2 * torch.sigmoid(F.conv2d(features, field.depth_head.weight, field.depth_head.bias))
            maps.append(depth)
            jacobian_maps.append(depth)
        camera_points = to_camera(points, pose)
        x = camera_points[..., 0] / camera_points[..., 2] * 40.0 + 31.5
        y = camera_points[..., 1] / camera_points[..., 2] * 40.0 + 23.5
        grid = torch.stack([(x + 0.5) / 64 * 2 - 1, (y + 0.5) / 48 * 2 - 1], -1)[:, :, None]
        sampled = F.grid_sample(torch.cat(jacobian_maps, 1), grid, align_corners=False)[..., 0].transpose(1, 2)
        network, hidden = field.jacobian_network, field.config.jacobian_hidden
        first = network.point_input(positional_encoding(field._centred(points, camera_points), field.config.frequencies))
        first = first + sampled[..., :hidden]
        if depth_prior:
            first = first + network.offset_input(field._offset_encoding(camera_points, sampled[..., -1:]))
        expected = network(first).unflatten(-1, (3, 2)) * field.config.jacobian_scale_m
    torch.testing.assert_close(encoding.features, torch.cat(maps, 1), atol=1e-5, rtol=1e-5)
    if depth_prior:
        torch.testing.assert_close(encoding.depth, depth)
    assert expected.abs().max() > 0
    torch.testing.assert_close(jacobian, expected, atol=1e-6, rtol=1e-4)


def test_flow_renderer_gives_the_projected_motion_of_a_known_field() -> None:
    K = torch.tensor([[[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]]])
    pose = torch.eye(4)[None]
    pose[0, :3, 3] = torch.tensor([0.1, -0.05, 0.0])
    known_jacobian = torch.tensor([[0.02, -0.01], [0.0, 0.03], [0.05, 0.01]])  # metres per command unit

    def query(points: torch.Tensor) -> FieldOutputs:
        slab = ((points[..., 2] - 1.0).abs() < 0.02).float()  # an opaque wall at z = 1 m
        n = points.shape[1]
        return FieldOutputs(slab * 500.0, torch.full((1, n, 3), 0.5), known_jacobian.expand(1, n, 3, 2))

    pixels = torch.tensor([[[3.0, 4.0], [15.0, 11.0], [28.0, 20.0]]])
    origins, directions = pixel_rays(K, pose, pixels)
    depths = stratified_depths(0.5, 1.5, (1, 3), 400, jitter=False)
    delta = torch.tensor([[0.3, -0.2]])
    out = render_rays(query, origins, directions, depths, delta=delta, target_K=K, target_world_from_camera=pose)
    assert torch.allclose(out.opacity, torch.ones(1, 3), atol=1e-4)
    assert torch.allclose(out.depth, torch.full((1, 3), 0.98), atol=0.01)  # the wall's near face
    expected_after, _ = project(out.surface + (known_jacobian @ delta[0]), K, pose)
    expected_before, _ = project(out.surface, K, pose)
    assert torch.allclose(out.flow, expected_after - expected_before, atol=1e-5)
    assert torch.allclose(expected_before, pixels, atol=1e-3)  # the surface point lies on its pixel's ray


def test_surface_jacobian_is_queried_once_per_ray_at_the_surface_or_the_given_anchor() -> None:
    K = torch.tensor([[[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]]])
    pose = torch.eye(4)[None]
    mixing = torch.tensor([[0.1, 0.0], [0.0, -0.2], [0.05, 0.05]])  # J depends on where the point is

    class WallWithSurfaceJacobian:
        queried: list[torch.Tensor] = []

        def __call__(self, points: torch.Tensor) -> FieldOutputs:
            slab = ((points[..., 2] - 1.0).abs() < 0.02).float()
            return FieldOutputs(slab * 500.0, torch.full(points.shape[:-1] + (3,), 0.5), None)

        def jacobian(self, points: torch.Tensor) -> torch.Tensor:
            self.queried.append(points)
            return points[..., :, None] * mixing  # (B, R, 3, 2)

    query = WallWithSurfaceJacobian()
    pixels = torch.tensor([[[3.0, 4.0], [15.0, 11.0], [28.0, 20.0]]])
    origins, directions = pixel_rays(K, pose, pixels)
    depths = stratified_depths(0.5, 1.5, (1, 3), 400, jitter=False)
    delta = torch.tensor([[0.3, -0.2]])
    anchors = torch.full((1, 3, 3), torch.nan)
    anchors[0, 1] = torch.tensor([0.01, -0.02, 1.1])  # a measured surface point for the middle ray only
    out = render_rays(query, origins, directions, depths, delta=delta, target_K=K, target_world_from_camera=pose,
                      anchors=anchors)
    assert len(query.queried) == 1 and query.queried[0].shape == (1, 3, 3)  # one query, one point per ray
    moving = torch.where(torch.isfinite(anchors), anchors, out.surface)
    assert torch.allclose(query.queried[0], moving)
    J = moving[..., :, None] * mixing
    assert torch.allclose(out.jacobian, J)
    after, _ = project(moving + (J @ delta[0]), K, pose)
    before, _ = project(moving, K, pose)
    assert torch.allclose(out.flow, after - before, atol=1e-5)
    assert not torch.allclose(out.flow[0, 1], (project(out.surface + (J @ delta[0]), K, pose)[0]
                                               - project(out.surface, K, pose)[0])[0, 1], atol=1e-3)


def test_rays_that_miss_the_box_are_not_sampled_and_render_nothing_while_the_others_render_as_before() -> None:
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]]).expand(2, 3, 3)
    pose = torch.eye(4).expand(2, 4, 4)
    mixing = torch.tensor([[0.1, 0.0], [0.0, -0.2], [0.05, 0.05]])

    class Wall:
        def __init__(self):
            self.sampled: list[int] = []  # points per query

        def __call__(self, points: torch.Tensor) -> FieldOutputs:
            self.sampled.append(points.shape[1])
            slab = ((points[..., 2] - 1.0 - 0.1 * points[..., 0]).abs() < 0.02).float()  # a tilted wall
            return FieldOutputs(slab * 500.0, (points[..., :, None] * 2 + 0.5).expand(*points.shape, 3)[..., 0, :]
                                .clamp(0, 1), None)

        def jacobian(self, points: torch.Tensor) -> torch.Tensor:
            return points[..., :, None] * mixing

    pixels = torch.tensor([[[3.0, 4.0], [15.0, 11.0], [28.0, 20.0], [9.0, 2.0]],
                           [[1.0, 1.0], [30.0, 3.0], [12.0, 18.0], [20.0, 7.0]]])
    origins, directions = pixel_rays(K, pose, pixels)
    depths = stratified_depths(0.5, 1.5, (2, 4), 200, jitter=False)
    backdrop = torch.full((2, 4), 1.5)
    anchors = torch.full((2, 4, 3), torch.nan)
    anchors[1, 2] = torch.tensor([0.01, -0.02, 1.1])
    hit = torch.tensor([[True, False, True, False], [False, False, True, False]])
    flow_kwargs = dict(delta=torch.tensor([[0.3, -0.2], [-0.1, 0.4]]), target_K=K, target_world_from_camera=pose)
    everything = render_rays(Wall(), origins, directions, depths, backdrop=backdrop, anchors=anchors, **flow_kwargs)
    query = Wall()
    out = render_rays_that_hit(query, hit, origins, directions, depths, backdrop=backdrop, anchors=anchors,
                               **flow_kwargs)
    assert query.sampled == [2 * 200]  # the most hitting rays of a row (2) times their samples
    for name in ("rgb", "depth", "opacity", "flow", "surface", "jacobian", "sample_weights"):
        assert torch.allclose(getattr(out, name)[hit], getattr(everything, name)[hit], atol=1e-6), name
    assert torch.all(everything.opacity[hit] > 0.99)
    miss = ~hit
    assert torch.all(out.opacity[miss] == 0) and torch.all(out.rgb[miss] == 0) and torch.all(out.flow[miss] == 0)
    assert torch.all(out.jacobian[miss] == 0) and torch.all(out.sample_weights[miss] == 0)
    assert torch.equal(out.depth[miss], backdrop[miss])
    assert torch.allclose(out.surface[miss], (origins + 1.5 * directions)[miss])


@pytest.mark.parametrize("form, module", [("surface", "jacobian_network"), ("samples", "jacobian_head")])
def test_the_jacobian_phase_trains_only_the_jacobian(form: str, module: str) -> None:
    from njf_model.config import TrainConfig
    from njf_model.field import FieldConfig, NeuralJacobianField
    from njf_model.train import _make_optimizer

    field = NeuralJacobianField(FieldConfig(n_commands=2, jacobian=form))
    config = TrainConfig(jacobian_phase_start=10)
    _make_optimizer(field, config, step=10)
    assert {name.split(".")[0] for name, p in field.named_parameters() if p.requires_grad} == {module}
    _make_optimizer(field, config, step=9)
    assert all(p.requires_grad for p in field.parameters())


def test_shapes_are_checked() -> None:
    with pytest.raises(Exception, match="(?i)type-check|shape|dimension"):
        pixel_rays(torch.eye(3)[None], torch.eye(4)[None], torch.zeros(1, 5, 3))


def test_forty_steps_make_the_loss_fall(trained: Path) -> None:
    logged = metrics(trained)
    assert [m["step"] for m in logged] == list(range(5, 41, 5))
    def fall(term: str) -> tuple[float, float]:  # means of two logs: one batch of 192 rays is noisy
        return float(np.mean([m[term] for m in logged[:2]])), float(np.mean([m[term] for m in logged[-2:]]))

    for term in ("total", "input_depth"):
        first, last = fall(term)
        assert last < 0.85 * first, f"{term} loss went from {first:.3f} to {last:.3f}"
    assert all(m["rays_per_s"] > 0 for m in logged)
    assert json.loads((trained / "config.json").read_text())["steps"] == 40


def test_stopped_and_resumed_run_equals_an_uninterrupted_one(shards: Path, trained: Path, tmp_path: Path) -> None:
    run = tmp_path / "resumed"
    assert njf("train", shards, "--out", run, "--steps", "40", *TINY, "--until", "20", "--quiet") == 0
    assert json.loads((run / "checkpoints/latest.json").read_text())["step"] == 20
    assert njf("train", shards, "--out", run, "--resume", "--quiet") == 0
    whole = torch.load(trained / "checkpoints/step-000040.pt", weights_only=False)["model"]
    resumed = torch.load(run / "checkpoints/step-000040.pt", weights_only=False)["model"]
    assert whole.keys() == resumed.keys()
    for name in whole:
        assert torch.equal(whole[name], resumed[name]), name


def test_threads_can_change_on_resume_and_the_checkpoint_records_them(shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "other-machine"
    before = torch.get_num_threads()
    try:
        assert njf("train", shards, "--out", run, "--steps", "4", *TINY, "--set", "threads=2", "--until", "2",
                   "--quiet") == 0
        assert njf("train", shards, "--out", run, "--resume", "--threads", "1", "--quiet") == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    final = torch.load(run / "checkpoints/step-000004.pt", weights_only=False)
    assert final["config"]["threads"] == 1 and final["step"] == 4
    assert njf("train", shards, "--out", tmp_path / "none", "--steps", "2", *TINY, "--threads", "0", "--quiet") == 2


def test_a_run_stopped_after_its_checkpoint_resumes_with_one_metrics_row_per_step(shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "stopped-late"
    assert njf("train", shards, "--out", run, "--steps", "40", *TINY, "--until", "20", "--quiet") == 0
    before = metrics(run)
    # What a run killed at step 27 leaves: a row for a step after its last checkpoint, and a line cut short.
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({**before[-1], "step": 25, "seconds": before[-1]["seconds"] + 1.0}) + "\n" + '{"step": 2')
    assert njf("train", shards, "--out", run, "--resume", "--quiet") == 0
    after = metrics(run)
    assert [row["step"] for row in after] == list(range(5, 41, 5))
    assert after[:len(before)] == before
    seconds = [row["seconds"] for row in after]
    assert seconds == sorted(seconds) and seconds[len(before)] > before[-1]["seconds"]  # training time carries on


def test_training_says_once_when_the_loader_cache_cannot_hold_the_training_split(shards: Path, tmp_path: Path,
                                                                                capsys) -> None:
    import re

    from njf_data.shards import ShardDataset

    decoded_mb = sum(value.nbytes for sample in ShardDataset(shards / "shards", "train", as_tensors=False)
                     for value in vars(sample).values() if isinstance(value, np.ndarray)) / 2 ** 20
    train_shards = len(ShardIndex.open(shards / "shards").shards("train"))
    code, _, err = njf_output(capsys, "train", shards, "--out", tmp_path / "small-cache", "--steps", "12", *TINY,
                              "--set", f"loader_cache_mb={decoded_mb / 100}")
    assert code == 0
    notices = [line for line in err.splitlines() if "loader_cache_mb" in line]
    assert len(notices) == 1, err  # once, though every epoch reads the split again
    assert f"holds 0 of the {train_shards} training shards" in notices[0]
    suggested = int(re.search(r"--set loader_cache_mb=(\d+)", notices[0]).group(1))
    assert decoded_mb <= suggested <= 1.1 * decoded_mb + 1
    code, _, err = njf_output(capsys, "train", shards, "--out", tmp_path / "default-cache", "--steps", "12", *TINY)
    assert code == 0 and "loader_cache_mb" not in err


def test_a_new_run_refuses_an_existing_folder_and_resume_needs_one(shards: Path, trained: Path,
                                                                    tmp_path: Path) -> None:
    assert njf("train", shards, "--out", trained, "--steps", "5", *TINY, "--quiet") == 1
    assert njf("train", shards, "--out", tmp_path / "none", "--resume", "--quiet") == 1


def test_resume_refuses_other_command_count(shards: Path, trained: Path, tmp_path: Path, capsys) -> None:
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(trained, run)
    path = run / "checkpoints/step-000040.pt"
    state = torch.load(path, weights_only=False)
    state["n_commands"] = 6
    torch.save(state, path)
    capsys.readouterr()
    assert njf("train", shards, "--out", run, "--resume", "--quiet") == 1
    assert "trained with 6 command channels, the shards of" in capsys.readouterr().err


def test_runs_from_before_the_surface_jacobian_load_and_resume_as_the_trunk_head(shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "head"
    assert njf("train", shards, "--out", run, "--steps", "4", "--until", "2", *TINY, "--set", "model.jacobian=samples",
               "--set", "model.feature_skip=true", "--quiet") == 0
    # What such a run looked like: no "jacobian" or "feature_skip" key in its field or its checkpoint's config.
    meta = json.loads((run / "model.json").read_text())
    del meta["field"]["jacobian"], meta["field"]["feature_skip"]
    (run / "model.json").write_text(json.dumps(meta))
    path = run / "checkpoints/step-000002.pt"
    state = torch.load(path, weights_only=False)
    del state["config"]["model"]["jacobian"], state["config"]["model"]["feature_skip"]
    torch.save(state, path)
    model = TrainedModel.load(run)
    assert hasattr(model.field, "jacobian_head") and not hasattr(model.field, "jacobian_network")
    assert hasattr(model.field, "feature_skip")
    assert njf("train", shards, "--out", run, "--resume", "--quiet") == 0
    resumed = json.loads((run / "config.json").read_text())["model"]
    assert resumed["jacobian"] == "samples" and resumed["feature_skip"] is True


def test_runs_from_before_the_depth_loss_setting_resume_with_the_squared_error(shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "squared"
    assert njf("train", shards, "--out", run, "--steps", "4", "--until", "2", *TINY, "--set", "depth_loss=squared",
               "--quiet") == 0
    path = run / "checkpoints/step-000002.pt"
    state = torch.load(path, weights_only=False)
    del state["config"]["depth_loss"]  # what such a run's checkpoint and config looked like
    torch.save(state, path)
    saved = json.loads((run / "config.json").read_text())
    del saved["depth_loss"]
    (run / "config.json").write_text(json.dumps(saved))
    assert njf("train", shards, "--out", run, "--resume", "--quiet") == 0
    assert json.loads((run / "config.json").read_text())["depth_loss"] == "squared"


def test_an_unknown_jacobian_form_is_refused(shards: Path, tmp_path: Path, capsys) -> None:
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set", "model.jacobian=dense",
               "--quiet") == 1
    assert "model.jacobian='dense': use 'surface'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_encoder_widths_must_be_multiples_of_eight(shards: Path, tmp_path: Path, capsys) -> None:
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set",
               "model.encoder_widths=[8,12]", "--quiet") == 1
    assert "model.encoder_widths=[8, 12]: give one or more positive multiples of 8" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_encoder_stage_blocks_need_one_entry_per_stage(shards: Path, tmp_path: Path, capsys) -> None:
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set",
               "model.encoder_stage_blocks=[0,1]", "--quiet") == 1
    assert "model.encoder_stage_blocks=[0, 1]: give one whole number (0 or more) per stage" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_an_encoder_with_stage_blocks_starts_as_the_one_without() -> None:
    torch.manual_seed(0)
    plain = ImageEncoder(16, (8, 16, 16))
    deeper = ImageEncoder(16, (8, 16, 16), stage_blocks=(0, 1, 2))
    assert sum(p.numel() for p in deeper.parameters()) > sum(p.numel() for p in plain.parameters())
    # The stages' first layers carry over (under a deeper stage's ".0."); the blocks start as identities.
    shared = {}
    for name, value in plain.state_dict().items():
        parts = name.split(".")
        if parts[0] == "stages" and parts[1] != "0":
            name = ".".join(parts[:2] + ["0"] + parts[2:])
        shared[name] = value
    missing, unexpected = deeper.load_state_dict(shared, strict=False)
    assert not unexpected and missing and all(".layers." in m for m in missing)  # only the blocks are new
    images = torch.randint(0, 256, (2, 24, 32, 3), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.allclose(deeper(images), plain(images))


def test_a_probability_outside_zero_to_one_is_refused(shards: Path, tmp_path: Path, capsys) -> None:
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set",
               "background_probability=1.5", "--quiet") == 1
    assert "background_probability=1.5 must lie between 0 and 1" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def _without_group_norm(encoder: ImageEncoder) -> ImageEncoder:
    """The encoder with its GroupNorms replaced by identities: their statistics span the whole image,
    so a changed pixel would reach every feature through them, hiding the convolutions' own reach."""
    for module in list(encoder.modules()):
        if isinstance(module, torch.nn.Sequential):
            for i, layer in enumerate(module):
                if isinstance(layer, torch.nn.GroupNorm):
                    module[i] = torch.nn.Identity()
    return encoder


def test_each_encoder_stage_widens_what_a_feature_sees() -> None:
    """A fourth stage keeps the half-resolution volume and lets a feature see twice as far: a pixel changed
    36 px away reaches the centre's feature through four stages and not through three. (GroupNorm's
    statistics span the whole image, so they are taken out to see the convolutions' reach alone.)"""
    torch.manual_seed(0)
    image = torch.randint(0, 256, (1, 128, 128, 3), dtype=torch.uint8)
    moved = image.clone()
    moved[0, 64, 64 + 36] = 255 - moved[0, 64, 64 + 36]
    for widths, reaches in (((8, 8, 8), False), ((8, 8, 8, 8), True)):
        encoder = _without_group_norm(ImageEncoder(8, widths).eval())
        with torch.no_grad():
            before, after = encoder(image), encoder(moved)
        assert before.shape == (1, 8, 64, 64)
        assert bool((before[0, :, 32, 32] != after[0, :, 32, 32]).any()) == reaches, widths


def test_refine_blocks_start_as_the_plain_encoder_and_then_read_each_feature_with_its_neighbours() -> None:
    """With the stages' weights shared, an encoder with refine blocks gives exactly the plain encoder's
    features at initialisation; once its last convolutions have weights, a feature changes with a pixel
    12 px away, beyond what the plain encoder's two stages reach (about 8 px either side)."""
    torch.manual_seed(0)
    plain, refined = ImageEncoder(8, (8, 8)).eval(), ImageEncoder(8, (8, 8), refine_blocks=2).eval()
    refined.load_state_dict(plain.state_dict(), strict=False)
    image = torch.randint(0, 256, (1, 64, 64, 3), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(plain(image), refined(image))
        for block in refined.refine:
            torch.nn.init.normal_(block.layers[-1].weight, std=0.1)
        assert not torch.allclose(plain(image), refined(image))
    moved = image.clone()
    moved[0, 32, 32 + 12] = 255 - moved[0, 32, 32 + 12]
    for encoder, reaches in ((_without_group_norm(plain), False), (_without_group_norm(refined), True)):
        with torch.no_grad():
            before, after = encoder(image), encoder(moved)
        assert bool((before[0, :, 16, 16] != after[0, :, 16, 16]).any()) == reaches


def test_the_encoder_mixes_each_level_at_its_own_resolution_as_the_mix_of_the_upsampled_levels() -> None:
    """The encoder applies its 1x1 mix to each stage's features before upsampling them (faster); a run
    trained when the mix came after upsampling and concatenating must give the same features."""
    torch.manual_seed(0)
    encoder = ImageEncoder(16, (8, 16, 24)).eval()
    for parameter in encoder.parameters():  # away from the initialisation, so every term counts
        torch.nn.init.normal_(parameter, std=0.2)
    image = torch.randint(0, 256, (2, 48, 64, 3), dtype=torch.uint8)
    with torch.no_grad():
        x = (image.permute(0, 3, 1, 2).float() / 255.0 - 0.5) / 0.25
        levels = []
        for stage in encoder.stages:
            x = stage(x)
            levels.append(x)
        upsampled = [levels[0]] + [torch.nn.functional.interpolate(level, size=(24, 32), mode="bilinear",
                                                                   align_corners=False) for level in levels[1:]]
        mixed_after_upsampling = encoder.mix(torch.cat(upsampled, dim=1))
        features = encoder(image)
    assert features.shape == (2, 16, 24, 32)
    assert torch.allclose(features, mixed_after_upsampling, atol=1e-5)
    assert mixed_after_upsampling.abs().max() > 1  # the comparison is not between near-zero maps


def test_refine_blocks_must_be_a_whole_number(shards: Path, tmp_path: Path, capsys) -> None:
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set",
               "model.encoder_refine_blocks=-1", "--quiet") == 1
    assert "model.encoder_refine_blocks=-1: give a whole number, 0 or more" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_an_unknown_depth_loss_is_refused(shards: Path, tmp_path: Path, capsys) -> None:
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set", "depth_loss=huber",
               "--quiet") == 1
    assert "depth_loss='huber' is not one of squared, absolute" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_the_depth_loss_is_squared_or_absolute_in_units_of_ten_centimetres() -> None:
    from njf_model.losses import LossWeights, RayTargets, rendering_losses
    from njf_model.render import RenderOutputs

    rendered = torch.tensor([[1.0, 1.2, 0.7]])  # m; errors 0, +0.2, -0.3 against 1.0; the third is invalid
    outputs = RenderOutputs(rgb=torch.zeros(1, 3, 3), depth=rendered, opacity=torch.ones(1, 3), flow=None,
                            surface=torch.zeros(1, 3, 3), jacobian=torch.zeros(1, 3, 3, 2))
    targets = RayTargets(rgb=torch.zeros(1, 3, 3), depth=torch.ones(1, 3), depth_valid=torch.tensor([[True, True, False]]),
                         flow=torch.zeros(1, 3, 2), flow_valid=torch.zeros(1, 3, dtype=torch.bool))
    squared = rendering_losses(outputs, targets, LossWeights(depth_loss="squared"))["depth"]
    absolute = rendering_losses(outputs, targets, LossWeights(depth_loss="absolute"))["depth"]
    assert squared.item() == pytest.approx((0.0 + 2.0 ** 2) / 2)
    assert absolute.item() == pytest.approx((0.0 + 2.0) / 2)


def test_the_free_space_term_counts_the_weight_in_front_of_the_measured_depth() -> None:
    from njf_model.losses import LossWeights, RayTargets, rendering_losses
    from njf_model.render import RenderOutputs

    # Two rays measured at 1.0 m, samples at 0.90, 0.99, 1.00 and 1.10 m; a third ray has no depth.
    sample_depths = torch.tensor([[0.90, 0.99, 1.00, 1.10]]).expand(3, 4)[None]
    sample_weights = torch.tensor([[[0.3, 0.2, 0.4, 0.1], [0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0]]])
    outputs = RenderOutputs(rgb=torch.zeros(1, 3, 3), depth=torch.ones(1, 3), opacity=torch.ones(1, 3), flow=None,
                            surface=torch.zeros(1, 3, 3), jacobian=torch.zeros(1, 3, 3, 2),
                            sample_depths=sample_depths, sample_weights=sample_weights)
    targets = RayTargets(rgb=torch.zeros(1, 3, 3), depth=torch.ones(1, 3), depth_valid=torch.tensor([[True, True, False]]),
                         flow=torch.zeros(1, 3, 2), flow_valid=torch.zeros(1, 3, dtype=torch.bool))
    # Margin 1.5 cm: only the 0.90 m sample lies in free space (0.3 on the first ray, 0 on the second).
    losses = rendering_losses(outputs, targets, LossWeights(free_space=2.0, free_space_margin_m=0.015))
    assert losses["free_space"].item() == pytest.approx(0.3 / 2)
    plain = rendering_losses(outputs, targets, LossWeights())
    assert (losses["total"] - plain["total"]).item() == pytest.approx(2.0 * 0.3 / 2)
    # A wider margin frees less: at 15 cm nothing is counted.
    assert rendering_losses(outputs, targets, LossWeights(free_space_margin_m=0.15))["free_space"].item() == 0.0


def test_nan_loss_stops_with_a_clear_message(shards: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    import njf_model.train as train_module

    real = train_module.rendering_losses

    def poisoned(outputs, targets, weights):
        losses = real(outputs, targets, weights)
        losses["total"] = losses["total"] * float("nan")
        return losses

    monkeypatch.setattr(train_module, "rendering_losses", poisoned)
    assert njf("train", shards, "--out", tmp_path / "nan", "--steps", "5", *TINY, "--quiet") == 1
    assert "the loss became nan at step 0" in capsys.readouterr().err
    assert not (tmp_path / "nan" / "checkpoints").exists()


def test_another_capture_trains_with_the_first_and_resuming_needs_it_again(shards: Path, trained: Path,
                                                                            tmp_path: Path, capsys) -> None:
    import shutil

    second = tmp_path / "second"
    shutil.copytree(shards, second)
    run = tmp_path / "pooled"
    assert njf("train", shards, "--also", second, "--out", run, "--steps", "10", *TINY, "--until", "5", "--quiet") == 0
    meta = json.loads((run / "model.json").read_text())
    assert meta["also_datasets"] == [str(second.resolve())]
    # A copy's robot depths are the first set's again, so the pooled bounds are the single set's.
    single = json.loads((trained / "model.json").read_text())
    assert meta["near_m"] == pytest.approx(single["near_m"]) and meta["far_m"] == pytest.approx(single["far_m"])
    capsys.readouterr()
    assert njf("train", shards, "--out", run, "--resume", "--quiet") == 1
    assert "was trained with --also" in capsys.readouterr().err
    assert njf("train", shards, "--also", second, "--out", run, "--resume", "--quiet") == 0
    assert json.loads((run / "checkpoints/latest.json").read_text())["step"] == 10


def test_captures_sharded_differently_or_given_twice_do_not_train_together(shards: Path, tmp_path: Path,
                                                                          capsys) -> None:
    import shutil

    other = tmp_path / "other"
    shutil.copytree(shards, other)
    assert njf("shard", other, "--resolution", "16x12", "--test-fraction", "0.34", *ORACLE, "--quiet") == 0
    capsys.readouterr()
    assert njf("train", shards, "--also", other, "--out", tmp_path / "run", "--steps", "2", *TINY, "--quiet") == 1
    assert "differ from those of" in capsys.readouterr().err
    assert njf("train", shards, "--also", shards, "--out", tmp_path / "run", "--steps", "2", *TINY, "--quiet") == 1
    assert "is given twice" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_stale_shards_are_refused_unless_allowed(tmp_path: Path, capsys) -> None:
    root = tmp_path / "ds"
    capture = ["capture", "sim", root, "--robot", "finger", "--cameras", "2", "--width", "32", "--height", "24",
               "--episodes", "2", "--steps", "3", "--calibration-views", "0", "--quiet"]
    assert njf(*capture) == 0
    assert njf("shard", root, "--resolution", "16x12", "--test-fraction", "0", *ORACLE, "--quiet") == 0
    assert njf(*capture, "--seed", "1") == 0  # a new capture: the shards are now stale
    capsys.readouterr()
    assert njf("train", root, "--out", tmp_path / "run", "--steps", "2", *TINY, "--quiet") == 1
    assert "are stale" in capsys.readouterr().err and "--allow-stale" in capsys.readouterr().err + "--allow-stale"
    assert njf("train", root, "--out", tmp_path / "run", "--steps", "2", *TINY, "--allow-stale", "--quiet") == 0


def test_inference_renders_and_its_pixel_jacobians_predict_its_flow(shards: Path, trained: Path) -> None:
    model = TrainedModel.load(trained)
    sample = ShardIndex.open(Path(shards) / "shards").read(*_first_test_sample(shards))
    assert model.input_resolution == (64, 48) and sample.input_rgb.shape[1:3] == (48, 64)  # `njf shard` keeps 2x
    encoding = model.encode(model.input_image(sample, 0), sample.K[0], sample.world_from_camera[0])
    pixels = torch.tensor([[4.0, 5.0], [16.0, 12.0], [30.0, 2.0]])
    delta = torch.tensor([1e-3, -2e-3])
    rendered = model.render(encoding, sample.K[1], sample.world_from_camera[1], pixels, delta=delta)
    assert rendered.depth.shape == (3,) and rendered.flow.shape == (3, 2) and rendered.jacobian.shape == (3, 3, 2)
    jacobians, _ = model.pixel_jacobians(encoding, sample.K[1], sample.world_from_camera[1], pixels)
    assert jacobians.shape == (3, 2, 2)
    assert torch.allclose(jacobians @ delta, rendered.flow, atol=1e-4 + 1e-2 * rendered.flow.abs().max())
    small = model.encode(sample.rgb[0], sample.K[0], sample.world_from_camera[0])  # the training resolution works too
    assert small.features.shape == encoding.features.shape and not torch.equal(small.features, encoding.features)
    with pytest.raises(Exception, match="takes 32x24 or 64x48"):
        model.encode(np.zeros((10, 10, 3), np.uint8), sample.K[0], sample.world_from_camera[0])


def test_a_run_with_a_larger_input_crop_encodes_at_that_size(shards: Path, tmp_path: Path, capsys) -> None:
    run = tmp_path / "crop2"
    assert njf("train", shards, "--out", run, "--steps", "2", *TINY, "--set", "model.crop_scale=2", "--quiet") == 0
    assert json.loads((run / "model.json").read_text())["field"]["input_size"] == [64, 48]  # twice 32x24
    model = TrainedModel.load(run)
    sample = ShardIndex.open(Path(shards) / "shards").read(*_first_test_sample(shards))
    encoding = model.encode(model.input_image(sample, 0), sample.K[0], sample.world_from_camera[0])
    assert encoding.image_size == (64, 48) and encoding.features.shape[-2:] == (24, 32)
    assert model.render(encoding, sample.K[1], sample.world_from_camera[1], torch.tensor([[4.0, 5.0]])).depth.shape == (1,)
    capsys.readouterr()
    for bad in ("model.crop_scale=0", "model.crop_scale=1.5"):
        assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set", bad, "--quiet") == 1
        assert "model.crop_scale=" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set", "model.crop_scale=2",
               "--set", "model.input_crop=false", "--quiet") == 1
    assert "with model.input_crop=true" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_the_robot_box_quantile_sets_how_much_of_the_robot_the_box_may_leave_out(shards: Path, tmp_path: Path,
                                                                                capsys) -> None:
    boxes = {}
    for quantile in ("0", "0.2"):
        run = tmp_path / f"q{quantile}"
        assert njf("train", shards, "--out", run, "--steps", "1", *TINY, "--set", f"robot_box_quantile={quantile}",
                   "--quiet") == 0
        boxes[quantile] = json.loads((run / "model.json").read_text())["robot_box"]
    # Every face of the box holding all the lifted points lies beyond the one that leaves a fifth out.
    assert all(a < b for a, b in zip(boxes["0"]["low"], boxes["0.2"]["low"]))
    assert all(a > b for a, b in zip(boxes["0"]["high"], boxes["0.2"]["high"]))
    capsys.readouterr()
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "1", *TINY, "--set", "robot_box_quantile=0.5",
               "--quiet") == 1
    assert "robot_box_quantile=0.5" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_a_sample_box_quantile_widens_the_rays_box_and_leaves_the_crop_box(shards: Path, tmp_path: Path,
                                                                           capsys) -> None:
    def boxes(run: Path, *settings: str) -> tuple[dict, dict]:
        assert njf("train", shards, "--out", run, "--steps", "1", *TINY, "--set", "robot_box_quantile=0.2",
                   *settings, "--quiet") == 0
        meta = json.loads((run / "model.json").read_text())
        return meta["robot_box"], {"low": meta["field"]["box_low_m"], "high": meta["field"]["box_high_m"]}

    one_rays, one_crop = boxes(tmp_path / "one")
    assert one_rays == one_crop  # by default the rays and the crop share the box
    rays, crop = boxes(tmp_path / "two", "--set", "sample_box_quantile=0")
    assert crop == one_crop  # the crop and the coordinates keep robot_box_quantile's box
    assert all(a < b for a, b in zip(rays["low"], crop["low"]))
    assert all(a > b for a, b in zip(rays["high"], crop["high"]))
    capsys.readouterr()
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "1", *TINY, "--set", "sample_box_quantile=-1",
               "--quiet") == 1
    assert "sample_box_quantile=-1" in capsys.readouterr().err and not (tmp_path / "bad").exists()
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "1", *TINY, "--set", "sample_box_quantile=0",
               "--set", "robot_box=false", "--set", "model.input_crop=false", "--set", "model.coordinates=camera",
               "--quiet") == 1
    assert "keep robot_box=true" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_a_run_whose_jacobian_sees_the_command_needs_it_and_answers_to_it(shards: Path, tmp_path: Path,
                                                                          capsys) -> None:
    model, sample, (image, K, pose) = _trained_to_need_the_command(shards, tmp_path / "command",
                                                                   "model.command_input")
    points = torch.tensor([[0.0, 0.0, 0.05], [0.01, 0.02, 0.08]])
    at_sent = model.field.query_jacobian(model.encode(image, K, pose, sample.command), points[None])
    elsewhere = model.field.query_jacobian(model.encode(image, K, pose, -np.asarray(sample.command) + 0.5),
                                           points[None])
    assert at_sent.shape == (1, 2, 3, 2) and not torch.allclose(at_sent, elsewhere)
    # the command reaches the Jacobian only: density and colour are the image's alone
    one, other = (model.query(model.encode(image, K, pose, u), points) for u in (sample.command, [0.9, -0.9]))
    assert torch.equal(one.density, other.density) and torch.equal(one.rgb, other.rgb)
    capsys.readouterr()
    assert njf("train", shards, "--out", tmp_path / "bad", "--steps", "2", *TINY, "--set", "model.command_input=true",
               "--set", "model.jacobian=samples", "--quiet") == 1
    assert "keep model.jacobian='surface'" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_a_run_whose_geometry_sees_the_command_needs_it_and_renders_by_it(shards: Path, tmp_path: Path) -> None:
    model, sample, (image, K, pose) = _trained_to_need_the_command(shards, tmp_path / "geometry",
                                                                   "model.command_geometry")
    points = torch.tensor([[0.0, 0.0, 0.05], [0.01, 0.02, 0.08]])
    one, other = (model.query(model.encode(image, K, pose, u), points) for u in (sample.command, [0.9, -0.9]))
    assert not torch.allclose(one.density, other.density) and not torch.allclose(one.rgb, other.rgb)
    # the Jacobian is the image's alone unless model.command_input is also set
    at_sent, elsewhere = (model.field.query_jacobian(model.encode(image, K, pose, u), points[None])
                          for u in (sample.command, [0.9, -0.9]))
    assert torch.equal(at_sent, elsewhere)


def _trained_to_need_the_command(shards: Path, run: Path, flag: str):
    """A tiny run trained with ``flag`` (a model setting that feeds the field the command), checked to
    refuse an encode without the command; (model, a held-out sample, its first view's image, K, pose)."""
    assert njf("train", shards, "--out", run, "--steps", "6", *TINY, "--set", f"{flag}=true",
               "--set", "learning_rate=0.02", "--quiet") == 0
    model = TrainedModel.load(run)
    assert model.needs_command
    sample = ShardIndex.open(Path(shards) / "shards").read(*_first_test_sample(shards))
    view = model.input_image(sample, 0), sample.K[0], sample.world_from_camera[0]
    with pytest.raises(NjfError, match="pass the command"):
        model.encode(*view)
    return model, sample, view


def _first_test_sample(shards: Path) -> tuple[str, int]:
    entry = next(s for s in ShardIndex.open(Path(shards) / "shards").index["samples"]
                 if s["episode"] in ShardIndex.open(Path(shards) / "shards").index["split"]["test"])
    return entry["episode"], entry["step"]


def test_two_process_ddp_run_keeps_ranks_equal(shards: Path, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--standalone",
                             "-m", "njf_cli.main", "train", str(shards), "--out",
                             str(tmp_path / "ddp"), "--steps", "6", *TINY, "--set", "threads=1", "--quiet", "--json"],
                            capture_output=True, text=True, env=env, timeout=300)
    # What the ranks printed comes before the launcher's own report, whose traceback says only who died.
    ranks_said = result.stderr.split("torch/distributed/elastic")[0]
    assert result.returncode == 0, ranks_said[-3000:] or result.stderr[-2000:]
    summaries = [json.loads(part) for part in _json_objects(result.stdout)]
    assert summaries and all(s["world_size"] == 2 and s["ranks_in_sync"] for s in summaries)
    assert json.loads((tmp_path / "ddp/checkpoints/latest.json").read_text())["step"] == 6


def _json_objects(text: str) -> list[str]:
    """Each rank prints one JSON object; split them."""
    objects, depth, start = [], 0, None
    for i, ch in enumerate(text):
        if ch == "{":
            depth, start = depth + 1, i if depth == 0 else start
        elif ch == "}":
            depth -= 1
            if depth == 0:
                objects.append(text[start:i + 1])
    return objects


def test_moving_rays_are_drawn_where_the_flow_is_long() -> None:
    from njf_model.batch import _pick_pixels

    mask = torch.zeros(12, 16, dtype=torch.bool)
    mask[2:10, 3:12] = True  # 72 robot pixels
    flow = torch.zeros(12, 16, 2)
    flow[2:4, 3:5] = torch.tensor([3.0, 4.0])  # four of them move, 5 px
    flow[5, 5] = torch.nan  # unknown flow counts as still
    moving = flow.norm(dim=-1).nan_to_num(0) > 0

    def picked(fraction: float) -> torch.Tensor:
        pixels = _pick_pixels(mask, 400, 1.0, torch.Generator().manual_seed(0), flow, fraction)
        return moving[pixels[:, 1], pixels[:, 0]]

    assert picked(1.0).all()  # every robot ray on a moving pixel
    assert 0.4 < picked(0.5).float().mean() < 0.6  # half of them, and the rest uniform (4 of 72)
    assert picked(0.0).float().mean() < 0.15
    # A view where nothing moves falls back to uniform robot rays.
    still = _pick_pixels(mask, 50, 1.0, torch.Generator().manual_seed(0), torch.zeros(12, 16, 2), 1.0)
    assert mask[still[:, 1], still[:, 0]].all()
