"""The deployed loop's tracker against the sim's truth, robot body by robot body, at every step of one loop.

    python benchmarks/bench_tracking_in_loop.py RUN --task square [--seed 0] [--refine-levels 1]

One `njf eval-control`-style NJF loop (cam03 for poppy's tasks, the clean scene, the loop's own
tracker) in which every call of the tracker (`closed_loop.locate`) is also scored against where the
sim says the reference points truly are. Per step and per robot body (the sim's body index of the
point in the reference frame being tracked): the points scored (found, seen, kept on the robot),
the true RMS distance to their targets, the RMS the tracker reads, the median error against the
truth, and the median share of the true motion read (points truly more than 0.05 model px from
their target; 1 is exact, 0 reads none of it). Model pixels throughout.

A loop that drifts through a joint the tracker cannot read shows it here: the bodies that joint
moves read a small share while their true distance grows. ``--refine-levels``: the scales of the
tracker's weighted refinement. Prints one JSON object naming the machine; evaluation only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import njf_model.closed_loop as closed_loop  # noqa: E402
from bench_tracking_near_pose import score  # noqa: E402
from machine import machine  # noqa: E402
from njf_data.dataset import Dataset  # noqa: E402
from njf_model.control_eval import DEFAULT_TRACK_SCALE  # noqa: E402
from njf_model.inference import TrainedModel  # noqa: E402


def body_scores(found, tracked, truth, seen, targets, bodies) -> dict:
    """{body: bench_tracking_near_pose.score} over the points found, seen and on that body."""
    use = tracked & seen & (bodies >= 0)
    return {int(body): score(found, use & (bodies == body), truth, targets) for body in np.unique(bodies[use])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--task", default="square")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--refine-levels", type=int, default=closed_loop.MASK_PYRAMID_LEVELS)
    args = parser.parse_args()
    torch.set_num_threads(1)

    model = TrainedModel.load(args.run)
    root = Path(model.meta["dataset"])
    manifest = Dataset.open(root).manifest
    task = closed_loop.load_task(args.task, manifest.robot.name)
    capture = manifest.cameras[0]
    size = tuple(model.resolution)
    scale = task.track_scale or DEFAULT_TRACK_SCALE
    views = closed_loop.Views.at_scale(size, scale, model.input_resolution)
    rig = (manifest.robot.name, task.camera, len(manifest.cameras), capture.width, capture.height)
    film = closed_loop.film_size(views.track_size, (capture.width, capture.height))  # as njf eval-control films
    filmed = closed_loop.SimWorld.for_task(task, *rig, "clean", args.seed, reference=True, film_size=film)
    try:
        K, pose = closed_loop.model_camera(filmed, model, root)
        reference = closed_loop.tracked_reference(filmed, task, views, model, K, pose, seed=args.seed)
    finally:
        filmed.close()

    world = closed_loop.SimWorld.for_task(task, *rig, "clean", args.seed, film_size=film)
    steps, tracker = [], closed_loop.locate

    def scored_locate(ref, k, live_gray, views_, **options):
        found, tracked = tracker(ref, k, live_gray, views_, **options)
        truth, seen = ref.truth.locate(k, world, size)
        on_robot = ref.on_robot[:, k] if ref.on_robot is not None else np.ones(len(tracked), bool)
        scores = body_scores(found, tracked & on_robot, truth, seen, ref.tracks[:, k], ref.truth.bodies[k])
        steps.append({"reference_step": int(k), "lost": int((~tracked & seen & on_robot).sum()), "bodies": scores})
        return found, tracked

    closed_loop.locate = scored_locate
    try:
        result = closed_loop.run_loop(world, reference, task, views, "njf", model=model, K=K, world_from_camera=pose,
                                      seed=args.seed, tracking="lk", refine_levels=args.refine_levels)
    finally:
        closed_loop.locate = tracker
        world.close()
    final_mm = float(np.linalg.norm(result.final_markers - reference.markers[-1], axis=1).mean() * 1e3)
    print(json.dumps({"benchmark": "tracking_in_loop", "machine": machine(),
                      "command": "python benchmarks/bench_tracking_in_loop.py " + " ".join(sys.argv[1:]),
                      "run": str(args.run), "checkpoint_step": model.step, "task": task.name, "camera": task.camera,
                      "seed": args.seed, "refine_levels": args.refine_levels, "final_marker_error_mm": final_mm,
                      "stop_reason": result.stop_reason, "steps": steps}, indent=1))


if __name__ == "__main__":
    main()
