"""`njf shard`: the dataset's training tuples in WebDataset shards, plus their index.

Two stages. ``shard`` has one unit per shard file; which samples go in which shard is
planned up front (episodes split into train and test by a seeded permutation, then cut
into runs of about ``shard_size_mb``), so an interrupted run resumes at the first missing
shard. Each unit also writes a small part file with its samples' offsets and partial
statistics. ``shard-index`` merges those into ``shards/index.json``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from njf_data.capture import EpisodeReader
from njf_data.commands import normalize, safe_range
from njf_data.dataset import FORMAT_VERSION, SHARDS_DIR, Dataset
from njf_data.errors import StageError
from njf_data.jsonio import read_json, validate
from njf_data.shards import resample, stats
from njf_data.shards.loader import INDEX_NAME, INDEX_SCHEMA
from njf_data.shards.sample import TrainingTuple
from njf_data.shards.sources import open_frames, source_stages
from njf_data.shards.tar import write_shard
from njf_data.stages import Stage, UnitContext, read_record, register

PARTS_DIR = f"{SHARDS_DIR}/parts"
BYTES_PER_PIXEL_ESTIMATE = 10  # rgb 3 + depth 2 + mask 1 + flow 4 (float16 x 2), before PNG compression


def split_episodes(episodes: list[str], test_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """(train, test) episode ids: a seeded permutation; at least one test episode when asked for any."""
    if not 0 <= test_fraction < 1:
        raise StageError(f"--test-fraction must be in [0, 1), got {test_fraction}")
    order = [episodes[i] for i in np.random.default_rng(seed).permutation(len(episodes))]
    n_test = int(round(test_fraction * len(episodes)))
    if test_fraction > 0:
        n_test = max(1, n_test)
    if n_test >= len(episodes) and test_fraction > 0:
        raise StageError(f"{len(episodes)} episode(s) cannot be split with --test-fraction {test_fraction}: "
                         "capture more episodes or use --test-fraction 0")
    return sorted(order[n_test:]), sorted(order[:n_test])


def plan_shards(dataset: Dataset, params: Mapping[str, Any]) -> dict[str, list[tuple[str, int]]]:
    """Unit name -> the (episode, step) samples of that shard, in order."""
    manifest = dataset.manifest
    robot_episodes = manifest.episodes_of("robot")
    train, test = split_episodes([e.id for e in robot_episodes], params["test_fraction"], params["split_seed"])
    steps = {e.id: e.steps for e in robot_episodes}
    width, height = params["resolution"]
    sample_bytes = BYTES_PER_PIXEL_ESTIMATE * width * height * len(manifest.cameras)
    per_shard = max(1, int(params["shard_size_mb"] * 1e6 // sample_bytes))
    plan = {}
    for split, episodes in (("train", train), ("test", test)):
        samples = [(episode, step) for episode in episodes for step in range(steps[episode])]
        for number, start in enumerate(range(0, len(samples), per_shard)):
            plan[f"{split}-{number:06d}"] = samples[start:start + per_shard]
    return plan


def shard_units(dataset: Dataset, params: Mapping[str, Any]) -> list[str]:
    return list(plan_shards(dataset, params))


def shard_inputs(params: Mapping[str, Any]) -> tuple[str, ...]:
    return ("capture",) + source_stages(params)


def _episode_samples(dataset: Dataset, params: Mapping[str, Any], episode: str, steps: set[int]) -> Iterator[TrainingTuple]:
    """Stream the wanted steps of one episode as training tuples at the training resolution."""
    manifest = dataset.manifest
    low, high = safe_range(manifest.robot)
    size = tuple(params["resolution"])
    frames = open_frames(dataset, episode, params)
    cameras = manifest.camera_ids
    previous = None
    with EpisodeReader(dataset.path(next(e.file for e in manifest.episodes if e.id == episode))) as reader:
        for observation in reader.observations():
            if previous is not None and previous.index in steps:
                yield _make_tuple(episode, previous, observation, cameras, frames, size, low, high, params)
            previous = observation


def input_size(size: tuple[int, int], capture_size: tuple[int, int], input_scale: float) -> tuple[int, int]:
    """(width, height) the input view is kept at: ``input_scale`` x the training resolution, at most the
    capture's."""
    scale = min(float(input_scale), capture_size[0] / size[0])
    return int(round(size[0] * scale)), int(round(size[1] * scale))


def _make_tuple(episode, obs, following, cameras, frames, size, low, high, params) -> TrainingTuple:
    rgb, depth, flow, mask, Ks, poses, input_rgb, input_mask = [], [], [], [], [], [], [], []
    wanted = params.get("input_scale", 1)
    for camera in cameras:
        frame = obs.frames[camera]
        s = resample.scale_factor((frame.rgb.shape[1], frame.rgb.shape[0]), size)
        K, world_from_camera = frames.camera(camera)
        robot = frames.mask(camera, obs.index)
        rgb.append(resample.resize_rgb(frame.rgb, size))
        depth.append(resample.resize_depth(frame.depth_m, size, regions=robot))
        flow.append(resample.resize_flow(frames.flow(camera, obs.index), size))
        mask.append(resample.resize_nearest(robot, size))
        Ks.append(resample.scale_intrinsics(K, s))
        poses.append(world_from_camera)
        if wanted > 1:
            large = input_size(size, (frame.rgb.shape[1], frame.rgb.shape[0]), wanted)
            input_rgb.append(resample.resize_rgb(frame.rgb, large))
            input_mask.append(resample.resize_nearest(robot, large))
    u, u_next = normalize(obs.command, low, high), normalize(following.command, low, high)
    larger = bool(input_rgb) and input_rgb[0].shape[1] > size[0]
    return TrainingTuple(episode, obs.index, list(cameras), np.stack(rgb), np.stack(depth), np.stack(flow),
                         np.stack(mask), np.stack(Ks), np.stack(poses), u, u_next - u,
                         params["flow_source"], params["mask_source"],
                         np.stack(input_rgb) if larger else None, np.stack(input_mask) if larger else None,
                         input_rgb[0].shape[1] / size[0] if larger else 1.0)


def compute_shard(ctx: UnitContext) -> dict:
    dataset = ctx.dataset()
    samples = plan_shards(dataset, ctx.params)[ctx.unit]
    by_episode: dict[str, set[int]] = {}
    for episode, step in samples:
        by_episode.setdefault(episode, set()).add(step)
    partial = stats.empty()

    def stream() -> Iterator[TrainingTuple]:
        for episode, steps in by_episode.items():
            for sample in _episode_samples(dataset, ctx.params, episode, steps):
                stats.add(partial, sample)
                yield sample

    entries = write_shard(ctx.output(f"{SHARDS_DIR}/{ctx.unit}.tar"), stream())
    if len(entries) != len(samples):
        raise StageError(f"shard {ctx.unit}: planned {len(samples)} samples, wrote {len(entries)}")
    part = {"shard": ctx.unit, "samples": entries, "stats": partial}
    ctx.output(f"{PARTS_DIR}/{ctx.unit}.json").write_text(json.dumps(part) + "\n")
    return {"samples": len(entries)}


# Version 2: depth resampled within the robot mask's regions (resample.resize_depth).
SHARD = register(Stage("shard", 2, shard_inputs, shard_units, compute_shard,
                       "training tuples in WebDataset tar shards", "njf shard"))


def index_units(dataset: Dataset, params: Mapping[str, Any]) -> list[str]:
    return ["index"]


def compute_index(ctx: UnitContext) -> dict:
    dataset = ctx.dataset()
    record = read_record(dataset, "shard")
    params = record.params
    low, high = safe_range(dataset.manifest.robot)
    train, test = split_episodes([e.id for e in dataset.manifest.episodes_of("robot")], params["test_fraction"],
                                 params["split_seed"])
    shards, samples, partials = [], [], []
    for unit in plan_shards(dataset, params):
        rel = f"{SHARDS_DIR}/{unit}.tar"
        meta = record.units[unit]["outputs"][rel]
        part = read_json(dataset.path(f"{PARTS_DIR}/{unit}.json"))
        shards.append({"file": f"{unit}.tar", "split": unit.split("-")[0], "samples": len(part["samples"]),
                       "bytes": meta["bytes"], "sha256": meta["sha256"]})
        samples += [{**entry, "shard": len(shards) - 1} for entry in part["samples"]]
        partials.append(part["stats"])
    index = {
        "format_version": FORMAT_VERSION,
        "resolution": list(params["resolution"]),
        "camera_ids": dataset.manifest.camera_ids,
        "command_names": dataset.manifest.robot.command_names,
        "command_normalisation": {"safe_min": low.tolist(), "safe_max": high.tolist(),
                                  "rule": "u_norm = 2 (u - safe_min) / (safe_max - safe_min) - 1; "
                                          "delta = u_norm(t+1) - u_norm(t)"},
        "split": {"test_fraction": params["test_fraction"], "seed": params["split_seed"], "train": train,
                  "test": test},
        "sources": {"flow": params["flow_source"], "mask": params["mask_source"], "cameras": params["camera_source"],
                    "oracle": "groundtruth" in (params["flow_source"], params["mask_source"], params["camera_source"])},
        "inputs": {"shard": record.key, **record.inputs},
        "shards": shards,
        "samples": samples,
        "counts": {split: sum(s["samples"] for s in shards if s["split"] == split) for split in ("train", "test")},
        "stats": stats.finalize(stats.merge(partials)),
    }
    capture = dataset.manifest.cameras[0]
    large = input_size(tuple(params["resolution"]), (capture.width, capture.height), params.get("input_scale", 1))
    if large[0] > params["resolution"][0]:
        index["input_resolution"] = list(large)
    validate(index, INDEX_SCHEMA, f"{SHARDS_DIR}/{INDEX_NAME}")
    ctx.output(f"{SHARDS_DIR}/{INDEX_NAME}").write_text(json.dumps(index, indent=1) + "\n")
    return {"train": index["counts"]["train"], "test": index["counts"]["test"]}


SHARD_INDEX = register(Stage("shard-index", 1, ("shard",), index_units, compute_index,
                             "shards/index.json: counts, checksums, split, normalisation, statistics", "njf shard"))
