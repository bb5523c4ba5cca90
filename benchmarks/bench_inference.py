"""Inference speed: milliseconds per encoded input image and per rendered image at 128x96.

Times the inference API (njf_model.inference.TrainedModel) as evaluation and control use it:
one encode per input image; a whole image's rays rendered in batches, with and without flow.
With ``--run`` a trained run is timed on the first held-out sample of the dataset it was trained
on (its image and camera: a made-up camera would miss the run's robot box, and rays that miss it are
not sampled); otherwise a field of the default configuration with untrained weights (same cost),
``--commands`` channels and a random image before a box in front of the camera. The JSON names the
share of the image's rays that cross the box (``box_ray_fraction``): only those are sampled.

    PYTHONPATH=. python benchmarks/bench_inference.py [--run RUN] [--repeats 3] [--threads N] [--chunk RAYS]

Prints one JSON object naming the machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from machine import add_allocator_option, apply_allocator_option, machine  # noqa: E402
from njf_model.config import TrainConfig  # noqa: E402
from njf_model.field import FieldConfig, NeuralJacobianField  # noqa: E402
from njf_model.bounds import ray_bounds  # noqa: E402
from njf_model.cameras import pixel_rays  # noqa: E402
from njf_model.evaluate import evaluation_samples  # noqa: E402
from njf_model.inference import RENDER_CHUNK_RAYS, TrainedModel, image_pixels  # noqa: E402


def default_model(commands: int, width: int, height: int, box_centre_m=(0.0, 0.0, 0.6)) -> TrainedModel:
    """The default configuration, untrained, with a 30 cm robot box at ``box_centre_m`` (world) that the
    input crop frames, and input views at twice the resolution, as `njf shard` keeps them."""
    config = TrainConfig()
    torch.manual_seed(0)
    low, high = np.subtract(box_centre_m, 0.15).tolist(), np.add(box_centre_m, 0.15).tolist()
    field = NeuralJacobianField(FieldConfig(n_commands=commands, scene_depth_m=0.6, scene_scale_m=0.3,
                                            box_low_m=tuple(low), box_high_m=tuple(high),
                                            input_size=(width, height), **asdict(config.model)))
    meta = {"near_m": 0.3, "far_m": 0.9, "inference_coarse_samples": config.inference_coarse_samples,
            "inference_fine_samples": config.inference_fine_samples,
            "command_names": [f"u{k}" for k in range(commands)], "resolution": [width, height],
            "robot_box": {"low": low, "high": high}, "input_resolution": [2 * width, 2 * height]}
    return TrainedModel(field, meta, 0)


def timed(function, repeats: int) -> float:
    """Median milliseconds of ``repeats`` calls after one warm-up call."""
    function()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(1000 * (time.perf_counter() - started))
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, help="A trained run folder (default: an untrained default field).")
    parser.add_argument("--commands", type=int, default=6, help="Command channels of the default field.")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's choice).")
    parser.add_argument("--chunk", type=int, default=RENDER_CHUNK_RAYS,
                        help=f"Rays rendered at a time (default: the API's, {RENDER_CHUNK_RAYS}).")
    add_allocator_option(parser)
    args = parser.parse_args()
    apply_allocator_option(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    width, height = 128, 96
    model = TrainedModel.load(args.run) if args.run else default_model(args.commands, width, height)
    width, height = model.resolution
    if args.run:
        folder = Path(model.meta["dataset"]) / "shards"
        if not (folder / "index.json").is_file():
            sys.exit(f"error: {folder} holds no shards; the run's dataset must be where it was trained")
        sample = evaluation_samples(folder, "test", 1)[0]
        image, K, pose = model.input_image(sample, 0), sample.K[0], sample.world_from_camera[0]
    else:
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, (*model.input_resolution[::-1], 3), dtype=np.uint8)
        f = 1.2 * width
        K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
        pose = np.eye(4)
    pixels = image_pixels(width, height)
    origins, directions = pixel_rays(torch.as_tensor(K, dtype=torch.float32)[None],
                                     torch.as_tensor(pose, dtype=torch.float32)[None], pixels[None])
    hit = ray_bounds(origins, directions, model.box, model.near, model.far)[2]
    delta = np.full(len(model.command_names), 0.1)
    command = np.zeros(len(model.command_names))  # read only by a run trained with model.command_input
    encoding = model.encode(image, K, pose, command)
    result = {
        "benchmark": "inference", "machine": machine(), "threads": torch.get_num_threads(),
        "system_allocator": args.system_allocator,
        "model": str(args.run) if args.run else "default config, untrained weights",
        "resolution": [width, height], "input_resolution": list(model.input_resolution),
        "rays_per_image": width * height, "box_ray_fraction": round(float(hit.float().mean()), 4),
        "samples_per_ray": model.coarse + model.fine, "commands": len(model.command_names), "chunk_rays": args.chunk,
        "encode_ms": timed(lambda: model.encode(image, K, pose, command), args.repeats),
        "render_ms_per_image": timed(lambda: model.render(encoding, K, pose, pixels, chunk=args.chunk), args.repeats),
        "render_with_flow_ms_per_image": timed(
            lambda: model.render(encoding, K, pose, pixels, delta=delta, chunk=args.chunk), args.repeats),
    }
    result["rays_per_s"] = result["rays_per_image"] / (result["render_with_flow_ms_per_image"] / 1000)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
