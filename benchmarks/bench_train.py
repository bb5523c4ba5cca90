"""Training throughput and memory at the defaults: rays per second and peak RSS.

    python benchmarks/bench_train.py DATASET [--steps 30] [--warmup 3] [--threads 2] [--set KEY=VALUE ...]

DATASET must have shards (njf shard). Trains a throwaway run for --steps steps (the first
--warmup are not timed) and prints JSON with the machine named. The loader decodes every
sample's PNGs in the first epoch and keeps them in memory after (loader_cache_mb), so a long
run's steps are faster than the first epoch's: warm up past one epoch (batch_size samples a
step) to time those.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from machine import add_allocator_option, apply_allocator_option, machine  # noqa: E402

from njf_model.config import load_config, to_json  # noqa: E402
from njf_model.train import train  # noqa: E402


class Timer:
    """A progress sink that records when each logged step finished."""

    def __init__(self):
        self.times: list[tuple[int, float]] = []
        self.box_ray_fractions: list[float] = []

    def start(self, step, end):
        pass

    def update(self, step, record):
        self.times.append((step, time.perf_counter()))
        self.box_ray_fractions.append(record["box_ray_fraction"])

    def finish(self):
        pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3, help="steps not timed")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    add_allocator_option(parser)
    args = parser.parse_args()
    apply_allocator_option(args)
    if not 0 < args.warmup < args.steps:
        raise SystemExit(f"--warmup {args.warmup} must be at least 1 and under --steps {args.steps}")
    config = load_config(None, [f"steps={args.steps}", "log_every=1", f"checkpoint_every={10 ** 9}",
                                f"threads={args.threads}", *args.overrides])
    timer = Timer()
    with tempfile.TemporaryDirectory() as tmp:
        train(args.dataset, Path(tmp) / "run", config, allow_stale=True, progress=timer)
    (first_step, first), (last_step, last) = timer.times[args.warmup - 1], timer.times[-1]
    rays = config.batch_size * config.rays_per_image * (last_step - first_step)
    box_ray_fraction = sum(timer.box_ray_fractions) / len(timer.box_ray_fractions)
    print(json.dumps({
        "benchmark": "train_throughput", "machine": machine(), "threads": args.threads, "warmup_steps": args.warmup,
        "system_allocator": args.system_allocator,
        "command": "python benchmarks/bench_train.py " + " ".join(sys.argv[1:]),
        "rays_per_step": config.batch_size * config.rays_per_image,
        "samples_per_ray": config.coarse_samples + config.fine_samples,
        "seconds_per_step": round((last - first) / (last_step - first_step), 4),
        "rays_per_s": round(rays / (last - first)),
        # rays that miss the robot box render nothing and are not sampled (njf_model/render.py)
        "box_ray_fraction": round(box_ray_fraction, 4),
        "box_rays_per_s": round(rays / (last - first) * box_ray_fraction),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "config": to_json(config)}, indent=2))


if __name__ == "__main__":
    main()
