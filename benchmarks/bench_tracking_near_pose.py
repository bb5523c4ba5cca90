"""The loop's tracker near a task's last pose, with and without its weighted refinement, against the sim's truth.

    python benchmarks/bench_tracking_near_pose.py DATASET --task NAME [--run RUN] [--sigmas 0.003,0.01,0.03,0.1]
        [--trials 6] [--seed 0] [--steps last|every:N|K,K,...]

Where the loop spends most of its commands, at the last reference step a fraction of a pixel from
the target, what the tracker reads decides where the loop stops. The task's reference video is
filmed as `njf eval-control` films it (the dataset gives the rig and robot); then, ``--trials``
times per ``--sigmas`` value, the robot is sent to the last reference command plus Gaussian noise of
that standard deviation per channel (normalised units) and the live frame is read by the loop's
tracker (`closed_loop.locate`): Lucas-Kanade alone ("plain") and refined on the template's robot
pixels ("weighted"; with ``--levels``, also coarse to fine over each of those numbers of scales).
Scored on the points that truly lie on the robot and are seen: the true RMS distance to the targets,
the RMS the tracker reads (what the loop's threshold compares), the median error against the truth,
and the median share of the true motion read (points moving more than 0.05 px; 1 is exact, 0 reads
no motion). Model pixels throughout.

``--steps`` moves the test along the path: each chosen reference step in turn is the pose the robot
is sent near and the frame tracked from (``every:N``, every Nth step from the first; or a list
of steps), which measures the tracker while the loop is on its way, a pixel or more behind its
target, where it spends most of its commands before the last step.

The robot mask that weights the windows: with ``--run``, the run's field's (as the loop renders it,
`closed_loop.keep_robot_points`, over the run's kept points); without, the sim's segmentation of the
reference frame averaged down to the model's resolution, standing in for a field's. Prints
JSON naming the machine; evaluation only.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager, nullcontext
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

from njf_data.dataset import Dataset  # noqa: E402
from njf_model.closed_loop import (SimWorld, Views, film_size, keep_robot_points, load_task, locate,  # noqa: E402
                                   make_reference, model_camera)
from njf_model.control_eval import DEFAULT_TRACK_SCALE  # noqa: E402
from njf_model.inference import TrainedModel  # noqa: E402

MOVING_PX = 0.05  # points truly this far from their target count for the share read


def score(found, seen, truth, targets) -> dict:
    true, read = truth[seen] - targets[seen], found[seen] - targets[seen]
    moving = np.linalg.norm(true, axis=1) > MOVING_PX
    share = (read[moving] * true[moving]).sum(1) / (true[moving] ** 2).sum(1)
    return {"true_rms_px": float(np.sqrt(np.mean((true ** 2).sum(1)))),
            "read_rms_px": float(np.sqrt(np.mean((read ** 2).sum(1)))),
            "error_px_median": float(np.median(np.linalg.norm(found[seen] - truth[seen], axis=1))),
            "share_read_median": float(np.median(share)) if share.size else None, "points": int(seen.sum())}


def reference_steps(text: str, count: int) -> list[int]:
    """The reference steps ``--steps`` names, of ``count``."""
    if text == "last":
        return [count - 1]
    if text.startswith("every:"):
        return list(range(0, count, max(1, int(text.split(":", 1)[1]))))
    steps = [int(v) for v in text.split(",")]
    if not all(0 <= k < count for k in steps):
        raise SystemExit(f"--steps {text}: the task has reference steps 0-{count - 1}")
    return steps


@contextmanager
def filming_masks(world: SimWorld, size: tuple[int, int], masks: list):
    """While inside, each frame ``world`` films also appends the sim's robot mask, averaged down to
    ``size`` (W, H), to ``masks``."""
    frame = world.frame

    def filming():
        clean = world.renderer.render(world.robot.data, world.camera, rgb=False, depth=True, segmentation=True)
        robot = ((clean.segmentation >= 0) & (clean.depth > 0)).astype(np.float32)
        masks.append(cv2.resize(robot, size, interpolation=cv2.INTER_AREA))
        return frame()

    world.frame = filming
    try:
        yield
    finally:
        world.frame = frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="A sim dataset (its rig and robot).")
    parser.add_argument("--task", required=True)
    parser.add_argument("--run", type=Path, help="A trained run: its field's robot mask and kept points.")
    parser.add_argument("--sigmas", default="0.003,0.01,0.03,0.1")
    parser.add_argument("--trials", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resolution", default="128x96", help="The model's resolution without --run.")
    parser.add_argument("--steps", default="last", help="Reference steps to test at: last, every:N or K,K,...")
    parser.add_argument("--levels", default="1",
                        help="Comma-separated scales of the weighted refinement to score, each its own row "
                             "(closed_loop.MASK_PYRAMID_LEVELS; 1 is the tracking resolution only).")
    args = parser.parse_args()

    manifest = Dataset.open(args.dataset).manifest
    task = load_task(args.task, manifest.robot.name)
    capture = manifest.cameras[0]
    model = TrainedModel.load(args.run) if args.run else None
    size = tuple(model.resolution) if model else tuple(int(v) for v in args.resolution.split("x"))
    scale = task.track_scale or DEFAULT_TRACK_SCALE
    views = Views.at_scale(size, scale, model.input_resolution if model else size)
    world = SimWorld.for_task(task, manifest.robot.name, task.camera, len(manifest.cameras), capture.width,
                              capture.height, "clean", args.seed, reference=True,
                              film_size=film_size(views.track_size, (capture.width, capture.height)))
    rng = np.random.default_rng(args.seed)
    try:
        steps = reference_steps(args.steps, len(task.commands))
        masks = []  # the sim's, filmed with the reference when there is no run's field to render them
        with filming_masks(world, size, masks) if model is None else nullcontext():
            # twice the points the task wants, as `njf eval-control` picks them
            reference = make_reference(world, task, views, seed=args.seed, truth=True, points=2 * task.points)
        if model:
            K, pose = model_camera(world, model, args.dataset)
            weighted = keep_robot_points(reference, model, K, pose, task.points, mask_size=size)
        else:
            weighted = replace(reference, masks=np.stack(masks))
        plain = replace(weighted, masks=None)
        trackers = {"plain": (plain, None)}
        for levels in (int(v) for v in args.levels.split(",")):
            trackers["weighted" if levels == 1 else f"weighted-{levels}-levels"] = (weighted, levels)
        rows = []
        for sigma in (float(s) for s in args.sigmas.split(",")):
            scores = {name: [] for name in trackers}
            for k in steps:
                for _ in range(args.trials):
                    world.send(np.clip(task.commands[k] + rng.normal(0, sigma, len(world.low)), -1, 1))
                    truth, seen = weighted.truth.locate(k, world, size)
                    live = views.track_gray(world.frame())
                    for name, (ref, levels) in trackers.items():
                        found, tracked = locate(ref, k, live, views, levels=levels)
                        scores[name].append(score(found, seen & tracked, truth, weighted.tracks[:, k]))
            row = {"sigma": sigma}
            for name, trials in scores.items():
                row[name] = {key: float(np.mean([t[key] for t in trials if t[key] is not None]))
                             for key in trials[0]}
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    finally:
        world.close()
    print(json.dumps({"benchmark": "tracking_near_pose", "machine": machine(),
                      "command": "python benchmarks/bench_tracking_near_pose.py " + " ".join(sys.argv[1:]),
                      "dataset": str(args.dataset), "task": task.name, "camera": task.camera,
                      "run": str(args.run) if args.run else None,
                      "mask": "the run's field" if args.run else "the sim's segmentation at the model's resolution",
                      "resolution": list(size), "track_resolution": list(views.track_size),
                      "reference_points": len(weighted.tracks), "reference_steps": steps, "trials": args.trials,
                      "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
