"""The closed loop's point tracker against the sim's truth, on a task's reference video.

    python benchmarks/bench_tracking.py DATASET --task NAME [--gaps 1,2,4,8] [--track-scale 2.5]

The task's reference video is filmed by its camera as `njf eval-control` films it, with the sim's
truth about every reference point (`njf_model.closed_loop.PointTruth`). For frame pairs (k, k + gap)
spread over the video, the points that lie on the robot in frame k are tracked from frame k into
frame k + gap by the loop's own tracker (`closed_loop.locate`: Lucas-Kanade from the reference
frame, forward-backward check) and, for comparison, by DIS dense flow (`njf extract-flow`'s
estimator) sampled at the points; both are compared with where those body points truly are.

Per gap and tracker: the median error (model pixels) over the points it reports, the share it
reports, and the share of the true motion it recovers (median over points that truly move more
than a pixel of (tracked displacement . true displacement) / |true displacement|^2: 1 is exact,
0 reports no motion). Printed as JSON naming the machine. Evaluation only: no model is needed,
the loop's controllers never see the truth.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

from njf_data.dataset import Dataset  # noqa: E402
from njf_data.motion.flow import dis_estimator  # noqa: E402
from njf_data.motion.tracking import sample_flow  # noqa: E402
from njf_model.closed_loop import SimWorld, Views, load_task, locate, make_reference  # noqa: E402

MOVING_PX = 1.0  # points moving at least this far (model pixels) count for the recovered share


DIS = dis_estimator()  # the estimator the reference's own tracks are chained with (make_reference)


def dis_tracker(reference, k: int, j: int, views: Views) -> tuple[np.ndarray, np.ndarray]:
    """Reference frame k's points in frame j by DIS flow k -> j (all reported)."""
    a, b = reference.gray[k], reference.gray[j]
    field = DIS(np.repeat(a[..., None], 3, -1), np.repeat(b[..., None], 3, -1))
    queries = views.to_track(reference.tracks[:, k])
    return views.to_model(queries + sample_flow(field, queries)), np.ones(len(queries), bool)


def loop_tracker(reference, k: int, j: int, views: Views) -> tuple[np.ndarray, np.ndarray]:
    return locate(reference, k, reference.gray[j], views)


TRACKERS = {"loop_lk": loop_tracker, "dis": dis_tracker}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path, help="A sim dataset (its rig and robot).")
    parser.add_argument("--task", required=True)
    parser.add_argument("--gaps", default="1,2,4,8", help="Frame gaps k -> k + gap [default: 1,2,4,8].")
    parser.add_argument("--pairs", type=int, default=12, help="Frame pairs per gap, spread over the video.")
    parser.add_argument("--resolution", default="128x96", help="The model's resolution WIDTHxHEIGHT.")
    parser.add_argument("--track-scale", type=float, default=2.5, help="As `njf eval-control` tracks.")
    args = parser.parse_args()

    manifest = Dataset.open(args.dataset).manifest
    task = load_task(args.task, manifest.robot.name)
    capture = manifest.cameras[0]
    size = tuple(int(v) for v in args.resolution.split("x"))
    scale = task.track_scale or args.track_scale
    views = Views.at_scale(size, scale, size)
    world = SimWorld.for_task(task, manifest.robot.name, task.camera, len(manifest.cameras), capture.width,
                              capture.height, "clean", 0, reference=True)
    try:
        reference = make_reference(world, task, views, truth=True)
        camera = world.camera.scaled(*size)
    finally:
        world.close()
    truth, frames = reference.truth, len(reference.commands)

    rows = []
    for gap in (int(g) for g in args.gaps.split(",")):
        starts = sorted(set(np.linspace(0, frames - 1 - gap, args.pairs).round().astype(int).tolist())) \
            if frames > gap else []
        per_tracker = {name: {"errors": [], "reported": [], "recovered": []} for name in TRACKERS}
        true_motion = []
        for k in starts:
            on = truth.bodies[k] >= 0
            truly = truth.project(k, truth.poses[k + gap], camera)
            motion = truly - reference.tracks[:, k]
            true_motion.append(np.linalg.norm(motion[on], axis=1))
            for name, tracker in TRACKERS.items():
                found, reported = tracker(reference, k, k + gap, views)
                used = on & reported
                stats = per_tracker[name]
                stats["errors"].append(np.linalg.norm(found - truly, axis=1)[used])
                stats["reported"].append(used.sum() / max(on.sum(), 1))
                moving = used & (np.linalg.norm(motion, axis=1) >= MOVING_PX)
                tracked = found[moving] - reference.tracks[moving, k]
                stats["recovered"].append((tracked * motion[moving]).sum(1) / (motion[moving] ** 2).sum(1))
        row = {"gap": gap, "pairs": len(starts),
               "true_motion_px_median": float(np.median(np.concatenate(true_motion))) if true_motion else None}
        for name, stats in per_tracker.items():
            errors, recovered = np.concatenate(stats["errors"]), np.concatenate(stats["recovered"])
            row[name] = {"error_px_median": float(np.median(errors)) if errors.size else None,
                         "error_px_mean": float(np.mean(errors)) if errors.size else None,
                         "reported_share": float(np.mean(stats["reported"])),
                         "moving_points": int(recovered.size),
                         "motion_recovered_median": float(np.median(recovered)) if recovered.size else None}
        rows.append(row)
    print(json.dumps({"benchmark": "tracking", "machine": machine(),
                      "command": "python benchmarks/bench_tracking.py " + " ".join(sys.argv[1:]),
                      "dataset": str(args.dataset), "task": task.name, "camera": task.camera,
                      "resolution": list(size), "track_resolution": list(views.track_size),
                      "reference_points": len(reference.tracks), "gaps": rows}, indent=1))


if __name__ == "__main__":
    main()
