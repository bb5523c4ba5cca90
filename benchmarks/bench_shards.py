"""Shard read throughput: training samples per second from a shard set, with and without checksums.

    python benchmarks/bench_shards.py DATASET/shards [--samples 200]

Prints JSON with the machine named, the resolution and camera count of the shards.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

from njf_data.shards import ShardDataset  # noqa: E402


def rate(folder: str, samples: int, verify: bool, shuffle: int) -> float:
    dataset = ShardDataset(folder, "train", verify=verify, shuffle_buffer=shuffle)
    started, count = time.perf_counter(), 0
    for _ in dataset:
        count += 1
        if count == samples:
            break
    return count / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("shards")
    parser.add_argument("--samples", type=int, default=200)
    args = parser.parse_args()
    index = json.loads((Path(args.shards) / "index.json").read_text())
    print(json.dumps({
        "benchmark": "shard_read", "machine": machine(),
        "command": "python benchmarks/bench_shards.py " + " ".join(sys.argv[1:]),
        "resolution": index["resolution"], "cameras": len(index["camera_ids"]),
        "samples_per_s": round(rate(args.shards, args.samples, verify=False, shuffle=0), 1),
        "samples_per_s_verified": round(rate(args.shards, args.samples, verify=True, shuffle=0), 1),
        "samples_per_s_shuffled_64": round(rate(args.shards, args.samples, verify=False, shuffle=64), 1),
    }, indent=2))


if __name__ == "__main__":
    main()
