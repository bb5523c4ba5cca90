"""Flow accuracy and speed per method, on a sim dataset at its capture resolution.

For each flow method (DIS presets, Farneback, each on the raw frames, and DIS ``fine`` and Farneback
also with the static background masked as extract-flow does by default) times the estimator on the
first episode's image pairs of the first ``--cameras`` cameras (one thread of Python, OpenCV's own
threads as configured; the masks' cost counted once per camera) and scores it against the
ground-truth flow as eval-motion does (robot pixels hidden at t+1 included): EPE on robot
pixels, per robot body, on all pixels, and the >3 px outlier rate on robot pixels.

    njf capture sim /tmp/poppy --robot poppy-arm --episodes 2 --steps 10 --calibration-views 0
    python benchmarks/bench_motion.py /tmp/poppy [--cameras 12] [--threads 1]

Prints one JSON object naming the machine. Track and mask accuracy come from the stages
themselves: `njf extract-flow`, `njf segment`, `njf track`, then `njf eval-motion --json`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from machine import machine  # noqa: E402
from njf_data.dataset import Dataset  # noqa: E402
from njf_data.motion.flow import DEFAULT_FOREGROUND_MARGIN_PX, DIS_PRESETS, background_masks, dis_estimator, \
    farneback_estimator, masked_flow  # noqa: E402
from njf_data.motion.storage import camera_frames  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--cameras", type=int, default=12)
    parser.add_argument("--threads", type=int, default=0, help="OpenCV threads (0: OpenCV's default)")
    args = parser.parse_args()
    if args.threads:
        cv2.setNumThreads(args.threads)
    dataset = Dataset.open(args.dataset)
    episode = dataset.manifest.episodes_of("robot")[0]
    cameras = dataset.manifest.camera_ids[:args.cameras]
    data = []
    for camera in cameras:
        frames = camera_frames(dataset.root, episode.id, camera)
        truth, body = [], []  # each observation's truth read once for both
        for t in range(episode.steps):
            with np.load(dataset.path(f"groundtruth/{episode.id}/obs-{t:06d}.npz")) as observation:
                index = list(observation["camera_ids"]).index(camera)
                truth.append(observation["flow"][index].astype(np.float32))
                body.append(observation["segmentation"][index])
        scored = [b >= 0 for b in body]
        data.append(([f.rgb for f in frames], np.stack([f.depth_m for f in frames]), frames[0].calibration.K,
                     truth, body, scored))
    with np.load(dataset.path(f"groundtruth/{episode.id}/state.npz")) as state:
        body_names = [str(n) for n in state["body_names"]]
    methods = {f"dis-{p}": (dis_estimator(p), False) for p in DIS_PRESETS} | {
        "farneback": (farneback_estimator(), False),
        "dis-fine-masked": (dis_estimator("fine"), True), "farneback-masked": (farneback_estimator(), True)}
    results = {}
    for name, (estimate, masked) in methods.items():
        seconds, robot_errors, all_errors, body_errors = 0.0, [], [], {}
        for rgb, depth, K, truth, body, scored in data:
            start = time.perf_counter()
            painted, static = background_masks(depth, K, DEFAULT_FOREGROUND_MARGIN_PX) if masked else (None, None)
            seconds += time.perf_counter() - start
            for t in range(len(rgb) - 1):
                start = time.perf_counter()
                flow = (masked_flow(estimate, rgb[t], rgb[t + 1], painted[t], painted[t + 1], static[t]) if masked
                        else estimate(rgb[t], rgb[t + 1]))
                seconds += time.perf_counter() - start
                error = np.linalg.norm(flow - truth[t], axis=-1)
                robot_errors.append(error[scored[t]])
                all_errors.append(error.ravel())
                for b, body_name in enumerate(body_names):
                    body_errors.setdefault(body_name, []).append(error[scored[t] & (body[t] == b)])
        robot_error, all_error = np.concatenate(robot_errors), np.concatenate(all_errors)
        pairs = sum(len(rgb) - 1 for rgb, *_ in data)
        results[name] = {"flow_epe_robot_px": round(float(robot_error.mean()), 4),
                         "flow_epe_all_px": round(float(all_error.mean()), 4),
                         "flow_outlier_rate_robot": round(float((robot_error > 3).mean()), 4),
                         "flow_epe_by_body_px": {n: round(float(np.concatenate(e).mean()), 4)
                                                 for n, e in body_errors.items() if sum(map(len, e))},
                         "pairs": pairs, "pairs_per_second": round(pairs / seconds, 2)}
    height, width = data[0][0][0].shape[:2]
    print(json.dumps({"benchmark": "motion", "machine": machine(), "dataset": str(dataset.root),
                      "robot": dataset.manifest.robot.name, "resolution": [width, height], "cameras": len(cameras),
                      "episode": episode.id, "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(),
                      "methods": results}, indent=2))


if __name__ == "__main__":
    main()
