"""Calibration accuracy and speed on the sim's 12-camera poppy-arm rig at 640x480.

Captures a calibration session (unless --dataset names one), runs `njf calibrate` through its
library API (detection + solve, timed together, as the command runs them), then compares
with the ground truth. Targets (issue 4): worst per-camera RMS < 0.3 px, median camera centre
error < 1 mm, median rotation error < 0.1 deg, the whole calibration < 30 s.

    PYTHONPATH=. python benchmarks/bench_calibrate.py [--views 10] [--workers 4] [--seed 0]
        [--refine-intrinsics] [--dataset PATH]

Prints one JSON object naming the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # machine.py sits next to this script

from machine import machine  # noqa: E402

from njf_cli.main import main as njf_main  # noqa: E402
from njf_data.calibration.evaluate import evaluate_calibration  # noqa: E402
from njf_data.calibration.stage import run_calibration  # noqa: E402
from njf_data.dataset import Dataset  # noqa: E402


def capture(root: Path, views: int, seed: int) -> float:
    started = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # keep stdout for the one JSON object
        try:
            njf_main(["capture", "sim", str(root), "--robot", "poppy-arm", "--cameras", "12", "--width", "640",
                      "--height", "480", "--episodes", "1", "--steps", "1", "--calibration-views", str(views),
                      "--seed", str(seed), "--quiet"])
        except SystemExit as e:
            if e.code:
                raise
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=10, help="board poses in the calibration session")
    parser.add_argument("--workers", type=int, default=4, help="processes for the per-camera detection")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--refine-intrinsics", action="store_true")
    parser.add_argument("--dataset", type=Path, help="an existing sim dataset instead of a fresh capture")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as scratch:
        root = args.dataset or Path(scratch) / "poppy12"
        capture_seconds = None if args.dataset else capture(root, args.views, args.seed)
        dataset = Dataset.open(root)
        started = time.perf_counter()
        detected, solved, document = run_calibration(dataset, refine_intrinsics=args.refine_intrinsics,
                                                     force=True, workers=args.workers)
        seconds = time.perf_counter() - started
        report = evaluate_calibration(dataset)
    result = {
        "benchmark": "calibrate",
        "machine": machine(),
        "rig": {"robot": "poppy-arm", "cameras": 12, "width": 640, "height": 480, "views": args.views,
                "seed": args.seed, "refine_intrinsics": args.refine_intrinsics, "workers": args.workers},
        "seconds": {"calibrate": round(seconds, 2), "detect": round(detected.seconds, 2),
                    "solve": round(solved.seconds, 2),
                    "capture": None if capture_seconds is None else round(capture_seconds, 2)},
        "rms_reprojection_px": report["rms_reprojection_px"],
        "median_center_error_mm": round(report["median_center_error_mm"], 4),
        "max_center_error_mm": round(report["max_center_error_mm"], 4),
        "median_rotation_error_deg": round(report["median_rotation_error_deg"], 5),
        "max_rotation_error_deg": round(report["max_rotation_error_deg"], 5),
        "outliers_rejected": document["summary"]["outliers_rejected"],
        "corners_used": document["summary"]["corners_used"],
        "per_camera": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in c.items()}
                       for c in report["cameras"]],
        "targets": {"rms_reprojection_px": 0.3, "median_center_error_mm": 1.0, "median_rotation_error_deg": 0.1,
                    "seconds": 30},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
