"""`njf train`: fit the Neural Jacobian Field to a dataset's shards.

A run folder holds everything about a run::

    RUN/config.json          the resolved training configuration
    RUN/model.json           what inference needs: field config, commands, normalisation, near/far
    RUN/metrics.jsonl        one JSON line per logged step (loss terms, rays/s, learning rate)
    RUN/checkpoints/step-NNNNNN.pt and latest.json (the newest complete checkpoint)

Checkpoints are written atomically and hold the model, optimiser, scheduler, every random
generator and the loader's position, so ``--resume`` continues exactly where the run
stopped. Under ``torchrun`` (gloo on CPU) each rank reads its own shards and DDP averages
the gradients; rank 0 writes the run folder.

More captures of the same robot and rig train one field together (``also``, the CLI's
``--also``): their shards are pooled into one stream, and near/far and the robot box come from
all of them. The first dataset is the run's own (evaluation and control default to it).
"""

from __future__ import annotations

import gc
import json
import math
import os
import random
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from njf_data.dataset import SHARDS_DIR, Dataset
from njf_data.errors import NjfError
from njf_data.jsonio import write_json_atomic
from njf_data.shards import ShardDataset, ShardIndex
from njf_data.shards.stats import pool as pool_stats
from njf_data.stages import dataset_status
from njf_model.batch import StepBatch, collate, make_batch
from njf_model.bounds import robot_boxes_from_shards
from njf_model.config import TRAINING_BEFORE_SETTINGS_EXISTED, TrainConfig, from_json, to_json
from njf_model.encoder import checked_refine_blocks, checked_stage_blocks, checked_widths
from njf_model.field import BEFORE_SETTINGS_EXISTED, JACOBIAN_FORMS, FieldConfig, NeuralJacobianField
from njf_model.losses import LossWeights, input_depth_loss, rendering_losses
from njf_model.render import render_rays_that_hit


class TrainingStep(nn.Module):
    """The loss of one batch as a module's forward, so DDP can wrap it."""

    def __init__(self, field: NeuralJacobianField, weights: LossWeights):
        super().__init__()
        self.field, self.weights = field, weights

    def forward(self, batch: StepBatch) -> dict[str, torch.Tensor]:
        encoding = self.field.encode(batch.input_images, batch.input_K, batch.input_world_from_camera, batch.command)
        outputs = render_rays_that_hit(self.field.bind(encoding), batch.hit, batch.origins, batch.directions,
                                       batch.depths, delta=batch.delta, target_K=batch.target_K,
                                       target_world_from_camera=batch.target_world_from_camera,
                                       backdrop=batch.backdrop, anchors=batch.anchors)
        losses = rendering_losses(outputs, batch.targets, self.weights)
        if encoding.depth is not None:
            seen = self.field.as_encoded
            losses["input_depth"] = input_depth_loss(self.field.depth_estimate(encoding),
                                                     seen(encoding, batch.input_depth),
                                                     seen(encoding, batch.input_mask), self.field.config.far_m)
            losses["total"] = losses["total"] + self.weights.input_depth * losses["input_depth"]
        return losses


class SampleStream:
    """Endless, resumable stream of training samples: epoch by epoch, reshuffled each epoch."""

    def __init__(self, indexes: list[ShardIndex], config: TrainConfig, epoch: int = 0, position: int = 0):
        self.dataset = ShardDataset(indexes, "train", shuffle_buffer=config.shuffle_buffer, seed=config.seed,
                                    cache_mb=config.loader_cache_mb)
        self.epoch, self.position = epoch, position
        self.epochs_finished = 0  # by this stream (a resumed run's first epoch may have started before it)
        self._iterator = self._start()

    def _start(self):
        self.dataset.set_epoch(self.epoch)
        iterator = iter(self.dataset)
        for _ in range(self.position):  # resuming: replay the epoch's order up to where it stopped
            next(iterator)
        return iterator

    def take(self, count: int) -> list[dict]:
        samples = []
        while len(samples) < count:
            try:
                samples.append(next(self._iterator))
                self.position += 1
            except StopIteration:
                self.epoch, self.position = self.epoch + 1, 0
                self.epochs_finished += 1
                self._iterator = self._start()
        return samples

    def cache_notice(self) -> str | None:
        """Once this stream has read an epoch, a line saying so if the loader's cache could not hold it:
        the rest is decoded again every epoch, which can slow a CPU step by a third."""
        shortfall = self.dataset.cache_shortfall() if self.epochs_finished else None
        if shortfall is None:
            return None
        cached, shards, needed_mb = shortfall
        return (f"the loader's cache (loader_cache_mb {self.dataset.cache_bytes / 2 ** 20:.0f}) holds {cached} of the "
                f"{shards} training shards decoded; the rest are decoded again every epoch, which slows each step: "
                f"--set loader_cache_mb={int(needed_mb * 1.05) + 1} keeps them all (memory allowing)")


def scene_bounds(index: dict, config: TrainConfig) -> tuple[float, float, float, float]:
    """(near, far, typical depth, scale) in metres around the robot, from the config or the shards' statistics.

    The bounds come from the robot's depths, not the whole image's: a table plane reaches to
    the horizon, and sampling out to it would waste every ray. What lies beyond ``far`` is
    rendered as a backdrop at ``far`` and its depth is not supervised.
    """
    robot = index["stats"].get("robot_depth_m")
    if robot is None and (config.near_m is None or config.far_m is None):
        raise NjfError("the shards have no valid robot depth to set near/far from; give --set near_m=... far_m=...")
    near = config.near_m if config.near_m is not None else max(0.02, 0.8 * robot["min"][0])
    # A few mask pixels at silhouettes carry the background's depth; three sigmas ignore them.
    farthest = min(robot["max"][0], robot["mean"][0] + 3 * robot["std"][0])
    far = config.far_m if config.far_m is not None else 1.1 * farthest
    if not 0 < near < far:
        raise NjfError(f"near {near} and far {far} must satisfy 0 < near < far")
    typical = robot["mean"][0] if robot else (near + far) / 2
    return near, far, typical, (far - near) / 2


def _distributed() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo")
    return (torch.distributed.get_rank(), world) if world > 1 else (0, 1)


def _check_shards_fresh(dataset: Dataset, allow_stale: bool) -> None:
    status = {s.name: s for s in dataset_status(dataset)}
    index_status = status.get("shard-index")
    if index_status is None or index_status.state == "missing":
        raise NjfError(f"{dataset.root} has no shards; run `njf shard {dataset.root}` first")
    if index_status.state != "done" and not allow_stale:
        raise NjfError(f"the shards of {dataset.root} are {index_status.state} ({index_status.reason or 'unfinished'});"
                       f" rerun `njf shard {dataset.root}`, or pass --allow-stale to train on them anyway")


# What must agree for several shard sets to train one field: the robot's commands and their
# normalisation, the image sizes, and where flow, masks and cameras came from (so estimates are
# never pooled with ground truth).
SHARD_SETS_MUST_AGREE = ("command_names", "command_normalisation", "resolution", "input_resolution", "sources")


def _shard_sets(roots: Sequence[Path | str], allow_stale: bool) -> tuple[list[Dataset], list[ShardIndex]]:
    """The datasets to train on and their shard indexes: each fresh, none given twice, all alike."""
    datasets = [Dataset.open(root) for root in roots]
    resolved = [d.root.resolve() for d in datasets]
    for n, root in enumerate(resolved):
        if root in resolved[:n]:
            raise NjfError(f"{datasets[n].root} is given twice; give each dataset once")
    indexes = []
    for dataset in datasets:
        _check_shards_fresh(dataset, allow_stale)
        indexes.append(ShardIndex.open(dataset.path(SHARDS_DIR)))
    first = indexes[0].index
    for dataset, index in zip(datasets[1:], indexes[1:]):
        differ = [key for key in SHARD_SETS_MUST_AGREE if index.index.get(key) != first.get(key)]
        if len(index.index["camera_ids"]) != len(first["camera_ids"]):
            differ.append("number of cameras")
        if differ:
            raise NjfError(f"the shards of {dataset.root} differ from those of {datasets[0].root} in "
                           f"{', '.join(differ)}; only captures of one robot and rig, sharded alike, train together")
    return datasets, indexes


def _learning_rate_factor(config: TrainConfig):
    def factor(step: int) -> float:
        progress = min(step / max(config.steps, 1), 1.0)
        return config.final_learning_rate_fraction + (1 - config.final_learning_rate_fraction) * 0.5 * (
            1 + math.cos(math.pi * progress))
    return factor


def _make_optimizer(field: NeuralJacobianField, config: TrainConfig, step: int):
    """Adam over everything, or only the Jacobian head in the second phase."""
    jacobian_phase = config.jacobian_phase_start is not None and step >= config.jacobian_phase_start
    parameters = field.jacobian_parameters() if jacobian_phase else list(field.parameters())
    trained = set(parameters)
    for parameter in field.parameters():
        parameter.requires_grad_(parameter in trained)
    optimizer = torch.optim.Adam(parameters, lr=config.learning_rate)
    for group in optimizer.param_groups:  # the schedule is a function of the step: start it there
        group["initial_lr"] = config.learning_rate
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _learning_rate_factor(config), last_epoch=step - 1)
    return optimizer, scheduler, jacobian_phase


def _metrics_kept_to(run: Path, step: int) -> float:
    """On resume: keep metrics.jsonl's rows up to the checkpoint's step and return the training seconds
    they reached. A run stopped after its last checkpoint logged steps that the resumed run trains
    again; their rows would appear twice, and ``seconds`` would start again from 0."""
    path = run / "metrics.jsonl"
    if not path.exists():
        return 0.0
    kept = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:  # a line cut short by the kill
            continue
        if isinstance(row, dict) and row.get("step", step + 1) <= step:
            kept.append(row)
    temporary = path.with_name(".metrics.jsonl.partial")
    temporary.write_text("".join(json.dumps(row) + "\n" for row in kept))
    os.replace(temporary, path)
    return float(kept[-1].get("seconds", 0.0)) if kept else 0.0


def _checkpoint_path(run: Path, step: int) -> Path:
    return run / "checkpoints" / f"step-{step:06d}.pt"


def _save_checkpoint(run: Path, state: dict) -> Path:
    folder = run / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = _checkpoint_path(run, state["step"])
    partial = path.with_suffix(".pt.partial")
    torch.save(state, partial)
    os.replace(partial, path)
    write_json_atomic(folder / "latest.json", {"step": state["step"], "file": path.name})
    return path


def checkpoint_at(run: Path, step: int) -> Path:
    """The checkpoint saved at ``step``; a one-line error naming the saved steps if there is none."""
    path = _checkpoint_path(run, step)
    if not path.is_file():
        saved = sorted(p.stem.removeprefix("step-").lstrip("0") for p in (run / "checkpoints").glob("step-*.pt"))
        raise NjfError(f"{run} has no checkpoint saved at step {step}; saved: {', '.join(saved) or 'none'}")
    return path


def latest_checkpoint(run: Path) -> Path | None:
    pointer = run / "checkpoints" / "latest.json"
    if not pointer.is_file():
        return None
    return run / "checkpoints" / json.loads(pointer.read_text())["file"]


def train(dataset_root: Path | str, run: Path | str, config: TrainConfig, *, resume: bool = False,
          until: int | None = None, allow_stale: bool = False, progress=None,
          also: Sequence[Path | str] = (), threads: int | None = None) -> dict:
    """Train (or resume) the run in ``run`` on the dataset's shards, and those of the ``also``
    datasets (more captures of the same robot and rig) pooled with them; return a summary.
    ``threads``, if given, replaces the config's torch thread count, also on resume: it is the
    machine's setting, not the model's (float sums may then differ in their last bits)."""
    datasets, indexes = _shard_sets([dataset_root, *also], allow_stale)
    dataset, also_roots = datasets[0], [str(d.root.resolve()) for d in datasets[1:]]
    run = Path(run)
    rank, world = _distributed()
    index = indexes[0].index
    if len(indexes) > 1:  # near/far come from the robot's depths over every set
        index = {**index, "stats": pool_stats([i.index["stats"] for i in indexes])}
    n_commands = len(index["command_names"])
    checkpoint = None
    if resume:
        path = latest_checkpoint(run)
        if path is None:
            raise NjfError(f"{run} has no checkpoint to resume from; start it without --resume")
        checkpoint = torch.load(path, weights_only=False)
        checkpoint["config"]["model"] = {**BEFORE_SETTINGS_EXISTED, **checkpoint["config"].get("model", {})}
        config = from_json({**TRAINING_BEFORE_SETTINGS_EXISTED, **checkpoint["config"]})
        if checkpoint["n_commands"] != n_commands:
            raise NjfError(f"{run} was trained with {checkpoint['n_commands']} command channels, the shards of "
                           f"{dataset.root} have {n_commands}; resume on the dataset it was trained on")
        trained_also = checkpoint.get("also_datasets", [])
        if trained_also != also_roots:  # the loader replays its position over the same pooled shards
            raise NjfError(f"{run} was trained with --also {' '.join(trained_also) or '(none)'}, not "
                           f"{' '.join(also_roots) or '(none)'}; resume it with the datasets it started with")
    elif latest_checkpoint(run) is not None:
        raise NjfError(f"{run} already holds a run; pass --resume to continue it, or choose a new --out")
    if threads is not None:
        if threads < 1:
            raise NjfError(f"threads={threads}: give at least 1 thread")
        config = replace(config, threads=threads)  # a copy: the caller's config stays as it was given
    if config.threads:
        torch.set_num_threads(config.threads)

    for name in ("robot_box_quantile", "sample_box_quantile"):
        quantile = getattr(config, name)
        if quantile is not None and not 0.0 <= quantile < 0.5:
            raise NjfError(f"{name}={quantile}: give a share of the robot's points in [0, 0.5), e.g. 0.001")
    if config.sample_box_quantile is not None and not config.robot_box:
        raise NjfError("sample_box_quantile sets the robot box the rays are sampled in: keep robot_box=true, "
                       "or leave sample_box_quantile unset")
    near, far, typical_depth, scale = scene_bounds(index, config)
    # `box` frames the input crop and the encoded coordinates; `sample_box` bounds the rays' samples
    # (and is the run's robot_box in model.json, which inference and control sample in). They are one box
    # unless sample_box_quantile asks for a wider one, so the hand's reach is sampled without
    # coarsening the crop.
    quantiles = [config.robot_box_quantile] + ([] if config.sample_box_quantile is None
                                               else [config.sample_box_quantile])
    boxes = (robot_boxes_from_shards(indexes, quantiles, margin_m=config.robot_box_margin_m)
             if config.robot_box else [None])
    box, sample_box = boxes[0], boxes[-1]
    box_tensors = None if sample_box is None else (torch.tensor(sample_box[0]), torch.tensor(sample_box[1]))
    world_coordinates = {} if box is None else {"world_centre_m": tuple((np.add(box[0], box[1]) / 2).tolist()),
                                                "world_scale_m": float(np.max(np.subtract(box[1], box[0])) / 2)}
    if config.model.coordinates not in ("camera", "world") or (config.model.coordinates == "world" and box is None):
        raise NjfError(f"model.coordinates={config.model.coordinates!r}: use 'camera', or 'world' with robot_box=true")
    if config.model.input_crop and box is None:
        raise NjfError("model.input_crop=true crops the input view to the robot box: keep robot_box=true, "
                       "or give --set model.input_crop=false")
    if config.model.crop_scale != 1 and not (config.model.input_crop and isinstance(config.model.crop_scale, int)
                                             and config.model.crop_scale >= 1):
        raise NjfError(f"model.crop_scale={config.model.crop_scale!r}: give a whole number of at least 1, "
                       "with model.input_crop=true (the scale is of the input crop)")
    box_corners = {} if box is None else {"box_low_m": tuple(box[0]), "box_high_m": tuple(box[1])}
    if config.model.jacobian not in JACOBIAN_FORMS:
        raise NjfError(f"model.jacobian={config.model.jacobian!r}: use 'surface' (the default) or 'samples'")
    if config.model.command_input and config.model.jacobian != "surface":
        raise NjfError("model.command_input=true feeds the command to the surface Jacobian's MLP: "
                       "keep model.jacobian='surface'")
    checked_widths(config.model.encoder_widths)
    checked_refine_blocks(config.model.encoder_refine_blocks, config.model.feature_dim)
    checked_stage_blocks(config.model.encoder_stage_blocks, tuple(config.model.encoder_widths))
    encoder_size = tuple(side * config.model.crop_scale for side in index["resolution"])
    field_config = FieldConfig(n_commands=n_commands, scene_depth_m=typical_depth, scene_scale_m=scale,
                               near_m=near, far_m=far, input_size=encoder_size, **world_coordinates,
                               **box_corners, **asdict(config.model))
    torch.manual_seed(config.seed)
    field = NeuralJacobianField(field_config)
    step_module = TrainingStep(field, LossWeights(
        rgb=config.rgb_weight, depth=config.depth_weight, flow=config.flow_weight,
        input_depth=config.input_depth_weight, empty=config.empty_weight, depth_loss=config.depth_loss,
        free_space=config.free_space_weight, free_space_margin_m=config.free_space_margin_m))
    model = torch.nn.parallel.DistributedDataParallel(step_module) if world > 1 else step_module
    generator = torch.Generator().manual_seed(config.seed * 1000 + rank)
    start, epoch, position = 0, 0, 0
    if checkpoint is not None:
        field.load_state_dict(checkpoint["model"])
        start, epoch, position = checkpoint["step"], checkpoint["epoch"], checkpoint["position"]
        generator.set_state(checkpoint["generators"][rank])
        torch.set_rng_state(checkpoint["torch_rng"])
    optimizer, scheduler, jacobian_phase = _make_optimizer(field, config, start)
    if checkpoint is not None and checkpoint["jacobian_phase"] == jacobian_phase:
        optimizer.load_state_dict(checkpoint["optimizer"])
    stream = SampleStream(indexes, config, epoch, position)
    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run / "config.json", to_json(config))
        write_json_atomic(run / "model.json", {
            "field": asdict(field_config), "command_names": index["command_names"],
            "command_normalisation": index["command_normalisation"], "resolution": index["resolution"],
            "near_m": near, "far_m": far, "robot_box": None if sample_box is None else {"low": sample_box[0], "high": sample_box[1]},
            "inference_coarse_samples": config.inference_coarse_samples,
            "inference_fine_samples": config.inference_fine_samples, "dataset": str(dataset.root.resolve()),
            "also_datasets": also_roots,
            "shard_inputs": index["inputs"],
            "input_resolution": index.get("input_resolution") if config.model.input_crop else None,
            "sources": index["sources"]})
    end = min(config.steps, until) if until is not None else config.steps
    rays_per_step = config.batch_size * config.rays_per_image * world
    seconds_before = _metrics_kept_to(run, start) if rank == 0 and checkpoint is not None else 0.0
    last_log, last_log_step, started = time.perf_counter(), start, time.perf_counter()
    losses = {}
    cache_noticed = False
    if progress is not None:
        progress.start(start, end)
    for step in range(start, end):
        if config.jacobian_phase_start is not None and step == config.jacobian_phase_start:
            optimizer, scheduler, jacobian_phase = _make_optimizer(field, config, step)
        batch = make_batch(collate(stream.take(config.batch_size)), rays=config.rays_per_image,
                           robot_fraction=config.robot_ray_fraction, coarse=config.coarse_samples,
                           fine=config.fine_samples, near=near, far=far, depth_sigma=config.depth_sigma_m,
                           background_probability=config.background_probability,
                           patch_probability=config.patch_probability,
                           recolour_probability=config.recolour_probability, generator=generator,
                           input_view_fraction=config.input_view_fraction, box=box_tensors,
                           large_inputs=config.model.input_crop, moving_fraction=config.moving_ray_fraction)
        if not cache_noticed and stream.epochs_finished:
            cache_noticed = True
            notice = stream.cache_notice()
            if notice is not None and rank == 0 and progress is not None:
                progress.notice(notice)
        losses = model(batch)
        if not torch.isfinite(losses["total"]):
            last = latest_checkpoint(run)
            raise NjfError(f"the loss became {losses['total'].item()} at step {step}; nothing was saved for it "
                           f"(last good checkpoint: {last or 'none'}); lower learning_rate and resume")
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        optimizer.step()
        scheduler.step()
        done = step + 1
        if rank == 0 and (done % config.log_every == 0 or done == end):
            now = time.perf_counter()
            record = {"step": done, **{k: float(v.detach()) for k, v in losses.items()},
                      "learning_rate": scheduler.get_last_lr()[0], "jacobian_phase": jacobian_phase,
                      "box_ray_fraction": float(batch.hit.float().mean()),  # of this step's rays, those sampled
                      "rays_per_s": rays_per_step * (done - last_log_step) / max(now - last_log, 1e-9),
                      "seconds": seconds_before + now - started}  # training time, across resumes
            with open(run / "metrics.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
            last_log, last_log_step = now, done
            if progress is not None:
                progress.update(done, record)
        if rank == 0 and (done % config.checkpoint_every == 0 or done == end):
            generators = [generator.get_state()]
            if world > 1:
                generators = [None] * world
                torch.distributed.all_gather_object(generators, generator.get_state())
            _save_checkpoint(run, {"step": done, "model": field.state_dict(), "optimizer": optimizer.state_dict(),
                                   "jacobian_phase": jacobian_phase, "generators": generators,
                                   "torch_rng": torch.get_rng_state(), "epoch": stream.epoch,
                                   "position": stream.position, "config": to_json(config),
                                   "field_config": asdict(field_config), "n_commands": n_commands,
                                   "also_datasets": also_roots})
        elif world > 1 and (done % config.checkpoint_every == 0 or done == end):
            torch.distributed.all_gather_object([None] * world, generator.get_state())
    if progress is not None:
        progress.finish()
    summary = {"run": str(run), "steps": end, "final_loss": {k: float(v.detach()) for k, v in losses.items()},
               "seconds": time.perf_counter() - started, "world_size": world}
    if world > 1:  # DDP keeps replicas equal; check it rather than trust it
        checksums = [None] * world
        torch.distributed.all_gather_object(checksums, float(sum(p.double().sum() for p in field.parameters())))
        summary["ranks_in_sync"] = len(set(checksums)) == 1
        # The DDP wrapper holds the process group and sits in reference cycles (the last losses' graph may
        # reach it too), so left alone it outlives destroy_process_group and gloo is torn down at
        # interpreter exit, when the peer may have gone, which can abort the process. Release it here,
        # while both ranks are still connected, then leave together.
        del model, losses
        gc.collect()
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return summary
