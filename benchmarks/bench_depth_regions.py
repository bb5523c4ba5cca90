"""Where a run's held-out depth error on the robot is: silhouette, depth edges or the links' inside.

    python benchmarks/bench_depth_regions.py RUN --dataset D [--step N] [--samples 4] [--split test] [--threads 1]

``--split train`` scores training samples instead, to tell underfitting from poor generalisation.
Each sample is encoded from each of its cameras and rendered into that same camera (as
`njf eval-depth-flow --views input` does). Every robot pixel with the sim's robot depth is put in
one region: `silhouette` (a 4-neighbour is off the robot), `depth_edge` (a 4-neighbour on the robot
lies over 2 cm away in depth: one link in front of another) or `interior`. Per region: its share of
the pixels and of the summed error, mean and median |error| in mm, the share over 20 mm, and of
those how many the model put behind the truth (the rest are in front of it). The same robot pixels
are also split by the robot body the sim drew there (`links`: share of pixels and of the error, mean
and median mm), since a link's depth depends on the pose of every link before it, and by whether the
sim's surface point there lies outside the run's robot box (`outside_box`, overall and per link):
rays are sampled only inside the box, so such a pixel cannot be rendered at its depth. Pixels are pooled over
all images, so the overall mean differs a little from eval-depth-flow's mean of per-image means.
Prints JSON naming the machine. Evaluation only: sim ground truth.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

from njf_data.errors import NjfError  # noqa: E402
from njf_model.evaluate import EvalOptions, Evaluator, evaluation_samples, valid_depth  # noqa: E402
from njf_model.inference import TrainedModel  # noqa: E402
from njf_model.train import checkpoint_at  # noqa: E402
from njf_model.allocator import keep_freed_memory  # noqa: E402

REGIONS = ("silhouette", "depth_edge", "interior")
DEPTH_EDGE_M = 0.02
LARGE_MM = 20.0


def regions(robot: np.ndarray, depth: np.ndarray) -> dict[str, np.ndarray]:
    """The three regions of the robot pixels (H, W) given the robot's depth (H, W) in metres."""
    height, width = robot.shape
    padded_robot = np.pad(robot, 1, constant_values=False)
    padded_depth = np.pad(depth, 1, mode="edge")
    silhouette, edge = np.zeros_like(robot), np.zeros_like(robot)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        neighbour_robot = padded_robot[1 + dy:1 + dy + height, 1 + dx:1 + dx + width]
        neighbour_depth = padded_depth[1 + dy:1 + dy + height, 1 + dx:1 + dx + width]
        silhouette |= ~neighbour_robot
        edge |= neighbour_robot & (np.abs(neighbour_depth - depth) > DEPTH_EDGE_M)
    return {"silhouette": robot & silhouette, "depth_edge": robot & ~silhouette & edge,
            "interior": robot & ~silhouette & ~edge}


def outside_summary(error: np.ndarray, outside: np.ndarray, pooled: np.ndarray) -> dict:
    """Of these pixels' |errors| (mm), those whose surface lies outside the box: their share of the
    pixels, their mean error, and their share of the error summed over ``pooled``."""
    return {"pixel_share": float(outside.mean()) if outside.size else 0.0,
            "mean_mm": float(error[outside].mean()) if outside.any() else None,
            "error_share_of_all": float(error[outside].sum() / pooled.sum())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--dataset", type=Path, required=True, help="A sim capture with shards.")
    parser.add_argument("--split", default="test", choices=("test", "train"),
                        help="Which split's samples: the held-out ones, or training ones (does the model fit them?).")
    parser.add_argument("--step", type=int, help="The checkpoint's step [default: the latest].")
    parser.add_argument("--samples", type=int, default=4, help="Samples, spread over the split as eval-depth-flow spreads them.")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    keep_freed_memory()  # whole images are rendered: as the njf command, reuse freed memory
    torch.set_num_threads(args.threads)
    try:
        checkpoint = checkpoint_at(args.run, args.step) if args.step is not None else None
    except NjfError as error:
        parser.error(str(error))
    model = TrainedModel.load(args.run, checkpoint)
    evaluator = Evaluator(model, args.dataset, EvalOptions(split=args.split, views="input", max_samples=args.samples))
    if not evaluator.has_truth:
        sys.exit(f"error: {args.dataset} has no sim ground truth (groundtruth/); use a capture from `njf capture sim`")
    signed: dict[str, list[np.ndarray]] = {name: [] for name in REGIONS}
    by_link: dict[str, list[np.ndarray]] = {}
    outside_by_link: dict[str, list[np.ndarray]] = {}
    for sample in evaluation_samples(evaluator.folder, args.split, args.samples):
        episode_truth = evaluator.truth(sample.episode)
        truth = episode_truth.observation(sample.step)
        for i in range(len(sample.camera_ids)):
            encoding = evaluator.encode(model.input_image(sample, i), sample.K[i], sample.world_from_camera[i],
                                        sample.command)
            depth, _ = evaluator.render(encoding, sample.K[i], sample.world_from_camera[i])
            robot, reference = truth["robot"][i], truth["depth"][i]
            valid = valid_depth(reference, robot, model.far)
            signed_error_mm = (depth - reference) * 1000.0
            for name, where in regions(robot, reference).items():
                signed[name].append(signed_error_mm[where & valid])
            body = truth["body"][i]
            outside = model.outside_box(reference, sample.K[i], sample.world_from_camera[i])
            for index, link in enumerate(episode_truth.body_names):
                by_link.setdefault(link, []).append(np.abs(signed_error_mm[valid & (body == index)]))
                outside_by_link.setdefault(link, []).append(outside[valid & (body == index)])
    signed_mm = {name: np.concatenate(values) for name, values in signed.items()}
    pooled = np.abs(np.concatenate(list(signed_mm.values())))
    result = {}
    for name in REGIONS:
        sign = signed_mm[name]
        error = np.abs(sign)
        large = error > LARGE_MM
        result[name] = {"pixel_share": float(error.size / pooled.size), "error_share": float(error.sum() / pooled.sum()),
                        "mean_mm": float(error.mean()), "median_mm": float(np.median(error)),
                        "share_over_20mm": float(large.mean()),
                        "behind_truth_share_of_over_20mm": float((sign[large] > 0).mean()) if large.any() else None}
    links = {}
    for link, values in by_link.items():
        error, out = np.concatenate(values), np.concatenate(outside_by_link[link])
        if error.size:
            links[link] = {"pixel_share": float(error.size / pooled.size), "error_share": float(error.sum() / pooled.sum()),
                           "mean_mm": float(error.mean()), "median_mm": float(np.median(error)),
                           "outside_box": outside_summary(error, out, pooled)}
    all_errors = np.concatenate([np.concatenate(v) for v in by_link.values()])
    all_outside = np.concatenate([np.concatenate(v) for v in outside_by_link.values()])
    worst = np.sort(pooled)[int(0.95 * pooled.size):]
    print(json.dumps({"benchmark": "depth_regions", "machine": machine(),
                      "command": "python benchmarks/bench_depth_regions.py " + " ".join(sys.argv[1:]),
                      "run": str(args.run), "checkpoint_step": model.step, "dataset": str(args.dataset),
                      "split": args.split, "samples": args.samples, "robot_pixels": int(pooled.size), "mean_mm": float(pooled.mean()),
                      "median_mm": float(np.median(pooled)), "worst_5pct_error_share": float(worst.sum() / pooled.sum()),
                      "regions": result, "outside_box": outside_summary(all_errors, all_outside, all_errors),
                      "links": links}, indent=1))


if __name__ == "__main__":
    main()
