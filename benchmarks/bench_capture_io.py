"""Episode MCAP write and read throughput, in camera-frames per second.

    python benchmarks/bench_capture_io.py [--width 640 --height 480 --cameras 12 --observations 6]

Frames are smooth synthetic images with texture (PNG size close to rendered scenes), and
depth with a gradient plus noise. Prints JSON with the machine named.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

from njf_data.capture import CameraInfo, EpisodeWriter, read_episode  # noqa: E402


def synthetic_frame(rng: np.random.Generator, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:height, 0:width]
    base = (np.stack([xx * 255 / width, yy * 255 / height, (xx + yy) % 255], -1)).astype(np.uint8)
    rgb = np.clip(base + rng.integers(0, 24, base.shape), 0, 255).astype(np.uint8)
    depth = (800 + yy * 2 + rng.integers(0, 5, (height, width))).astype(np.uint16)
    return rgb, depth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--cameras", type=int, default=12)
    parser.add_argument("--observations", type=int, default=6)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    K = np.array([[600.0, 0, (args.width - 1) / 2], [0, 600.0, (args.height - 1) / 2], [0, 0, 1]])
    cameras = [CameraInfo(f"cam{i:02d}", args.width, args.height, K, np.zeros(5)) for i in range(args.cameras)]
    frames = {c.camera_id: synthetic_frame(rng, args.width, args.height) for c in cameras}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "episode.mcap"
        started = time.perf_counter()
        with EpisodeWriter(path, episode_id="episode-0000", phase="robot", command_names=["a", "b"],
                           cameras=cameras) as writer:
            for t in range(args.observations):
                writer.write_observation(1 + t, [0.0, 0.0], frames)
        write_s = time.perf_counter() - started
        started = time.perf_counter()
        read_episode(path)
        read_s = time.perf_counter() - started
        size = path.stat().st_size
    n = args.cameras * args.observations
    print(json.dumps({"benchmark": "capture_io", "machine": machine(), "width": args.width, "height": args.height,
                      "camera_frames": n, "write_camera_frames_per_s": round(n / write_s, 1),
                      "read_camera_frames_per_s": round(n / read_s, 1),
                      "bytes_per_camera_frame": size // n}, indent=2))


if __name__ == "__main__":
    main()
