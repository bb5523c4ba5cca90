"""End-to-end `njf capture sim` throughput: camera-frames per second, everything included
(settling, rendering, depth noise, PNG and MCAP writing, ground truth), and peak memory.

    python benchmarks/bench_capture_sim.py [--robot poppy-arm] [--steps 5]

Each configuration runs in a fresh process so its peak RSS is its own. Prints JSON with
the machine named.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

CHILD = """
import json, resource, sys, time
from njf_data.capture.stage import run_capture
from njf_data.sim.driver import sim_driver_options
robot, width, height, cameras, steps, truth, root = sys.argv[1:]
options = sim_driver_options(robot, None, cameras=int(cameras), width=int(width), height=int(height),
                             ground_truth=truth == "1")
params = {"driver": "njf_data.sim.driver:SimDriver", "driver_options": options, "episodes": 1,
          "steps": int(steps), "seed": 0, "calibration_views": 0, "delta_fraction": 0.1}
started = time.perf_counter()
run_capture(root, params)
seconds = time.perf_counter() - started
print(json.dumps({"seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run(robot: str, width: int, height: int, cameras: int, steps: int, truth: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", CHILD, robot, str(width), str(height), str(cameras), str(steps),
                              "1" if truth else "0", str(Path(tmp) / "ds")], check=True, capture_output=True,
                             text=True).stdout
    result = json.loads(out.strip().splitlines()[-1])
    frames = cameras * (steps + 1)
    return {"robot": robot, "width": width, "height": height, "cameras": cameras, "observations": steps + 1,
            "ground_truth": truth, "camera_frames_per_s": round(frames / result["seconds"], 1),
            "seconds": round(result["seconds"], 2), "peak_rss_mb": round(result["peak_rss_mb"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="poppy-arm")
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()
    results = [run(args.robot, 640, 480, 12, args.steps, True), run(args.robot, 640, 480, 12, args.steps, False),
               run(args.robot, 128, 96, 12, args.steps, True),
               # memory must not grow with the episode's length
               run(args.robot, 640, 480, 12, 3 * args.steps, True)]
    print(json.dumps({"benchmark": "capture_sim", "machine": machine(), "workers": 1,
                      "command": "python benchmarks/bench_capture_sim.py " + " ".join(sys.argv[1:]),
                      "results": results}, indent=2))


if __name__ == "__main__":
    main()
