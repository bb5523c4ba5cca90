"""Closed-loop rate: one control step's latency at 128x96 with 200 tracked points.

Times what the loop does per step (njf_model.closed_loop / control): locating the tracked points
in the live frame (``closed_loop.locate``: pyramidal Lucas-Kanade forward and back, at
``--track-scale`` times the model's resolution, then refined on the template's robot pixels, here a
mask that covers every window, so every point is refined; ``--tracking lk-plain``: without the
refinement), encoding the frame (on a second thread while the points are located, as the loop does;
``--serial-encode``: one after the other), rendering the points'
surface Jacobians (depth-guided after the first step) and the bounded damped least-squares solve
(``--final-alignment image``: the solve on the image residual, as the last reference step of a task with
``final_alignment`` "image" runs it). The sim's physics and rendering, which
stand in for the camera and the robot, are not timed. With ``--run`` a trained run is timed;
otherwise a field of the default configuration with untrained weights (the same cost).

    PYTHONPATH=. python benchmarks/bench_control.py [--run RUN] [--points 200] [--threads 1] [--tracking lk|lk-plain]
        [--refine-levels N] [--serial-encode] [--final-alignment points|image]

Prints one JSON object naming the machine and its load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench_inference import default_model  # noqa: E402
from machine import add_allocator_option, apply_allocator_option, machine  # noqa: E402
from njf_model.closed_loop import (FINAL_ALIGNMENTS, MASK_PYRAMID_LEVELS, OVERLAP_ENCODE, Reference,  # noqa: E402
                                   Views, image_target, locate, step_latency_s)
from njf_model.control import ControlParams, JacobianController  # noqa: E402
from njf_model.inference import TrainedModel  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path)
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--track-scale", type=float, default=2.5)
    parser.add_argument("--tracking", choices=("lk", "lk-plain"), default="lk")
    parser.add_argument("--refine-levels", type=int, default=MASK_PYRAMID_LEVELS,
                        help="scales of the weighted refinement, coarse to fine [default: closed_loop's]")
    parser.add_argument("--serial-encode", dest="overlap_encode", action="store_false", default=OVERLAP_ENCODE,
                        help="encode after locating the points, not beside it")
    parser.add_argument("--final-alignment", choices=FINAL_ALIGNMENTS, default="points",
                        help="time the points' solve or the image residual's (the last reference step's)")
    add_allocator_option(parser)
    args = parser.parse_args()
    apply_allocator_option(args)
    torch.set_num_threads(args.threads)
    model = TrainedModel.load(args.run) if args.run else default_model(6, 128, 96, box_centre_m=(0.0, 0.0, 0.0))
    width, height = model.resolution
    tw, th = int(width * args.track_scale), int(height * args.track_scale)
    rng = np.random.default_rng(0)
    K = np.array([[width * 1.2, 0, (width - 1) / 2], [0, width * 1.2, (height - 1) / 2], [0, 0, 1]])
    pose = np.eye(4)
    pose[2, 3] = -(model.near + model.far) / 2
    controller = JacobianController(model, K, pose, ControlParams())
    views = Views((width, height), (tw, th), model.input_resolution)
    frame = rng.integers(0, 256, (th, tw, 3), dtype=np.uint8)
    points = rng.uniform([0, 0], [width - 1, height - 1], (args.points, 2))
    # A one-frame reference: the live frame is it shifted by 2 pixels, so every point has a true match.
    reference = Reference(gray=np.roll(frame, -2, axis=1)[None, ..., 0], images=np.zeros((1, height, width, 3)),
                          tracks=points[:, None, :], markers=np.zeros((1, 0, 3)), joints=np.zeros((1, 0)),
                          commands=np.zeros((1, 0)),
                          masks=np.ones((1, height, width), np.float32) if args.tracking == "lk" else None)
    u = np.zeros(len(model.command_names))
    alignment = dict(image_target=image_target(reference, 0, views), live_gray=frame[..., 0]) \
        if args.final_alignment == "image" else {}
    times = {"track": [], "encode": [], "render": [], "solve": [], "total": []}
    with ThreadPoolExecutor(1, initializer=torch.set_num_threads, initargs=(args.threads,)) as encoder:
        for step in range(args.steps + 1):
            image = rng.integers(0, 256, (*model.input_resolution[::-1], 3), dtype=np.uint8)
            start = time.perf_counter()
            encoding = encoder.submit(controller.encode, image, u) if args.overlap_encode else None
            locate(reference, 0, frame[..., 0], views, levels=args.refine_levels)
            t_track = time.perf_counter() - start
            encoded = encoding.result() if encoding is not None else None
            t_ready = time.perf_counter() - start
            out = controller.step(image, points, points + rng.normal(size=points.shape), np.ones(args.points, bool), u,
                                  encoded=encoded, **alignment)
            if step == 0:
                continue  # the first step renders every ray coarse-to-fine; later ones are depth-guided
            times["track"].append(t_track)
            for name, seconds in out.timings_s.items():
                times[name].append(seconds)
            times["total"].append(step_latency_s(t_track, t_ready if encoded is not None else None, out.timings_s))
    median_ms = {name: statistics.median(v) * 1e3 for name, v in times.items()}
    print(json.dumps({"benchmark": "control_loop", "machine": machine(), "load_average": os.getloadavg(),
                      "system_allocator": args.system_allocator,
                      "threads": args.threads, "tracking": args.tracking,
                      "refine_levels": args.refine_levels, "overlap_encode": args.overlap_encode,
                      "final_alignment": args.final_alignment, "resolution": [width, height], "track_resolution": [tw, th],
                      "points": args.points, "run": str(args.run) if args.run else None,
                      "median_ms": median_ms, "loop_hz": 1000.0 / median_ms["total"],
                      "model_hz": 1000.0 / (median_ms["encode"] + median_ms["render"] + median_ms["solve"])},
                     indent=2))


if __name__ == "__main__":
    main()
