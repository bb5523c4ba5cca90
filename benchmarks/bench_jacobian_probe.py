"""What a run's Jacobian could be taught: an oracle probe on its frozen encoder (sim datasets only).

    python benchmarks/bench_jacobian_probe.py RUN [--dataset D] [--step N] [--teacher jacobians|motion|flow]
        [--position-only] [--joint-input | --command-input] [--extra-dataset D2 | --fit-dataset D2] [--out FILE]

The run's encoder is frozen; a fresh MLP (3 x 256) maps what the run's Jacobian network sees at a point
(the encoder's features at its projection into the input view, its position, its offset from the
encoder's depth estimate) to J (3 x n). It is fitted on the training episodes with one teacher:
`jacobians`, the sim's marker Jacobians themselves; `motion`, each marker's true 3D motion over the
step (J δu against it); `flow`, the shards' flow at robot pixels of the input view, anchored at their
measured surface points (the run's own signal). Then it is scored, like the run's own Jacobian at the
same points, against the sim's marker Jacobians on every visible marker of the held-out episodes:
relative Frobenius error and cosine per channel. A probe that the run matches says the run learns what
its signal holds; a probe that generalises badly even from the true Jacobians says the capture has too
few configurations. `--fit-dataset` fits on another capture's training episodes instead, scored on the
same held-out ones: two captures of as many steps whose poses spread differently compared on equal
terms. `--joint-input` also gives the probe the sim's joint positions at the sample's step (an oracle
input: with `--position-only` too it sees the configuration and the point, not the image), which
tells a capture with too few configurations from features that do not show the configuration.
`--command-input` gives it the sample's command instead (the shards' own, not the sim's truth; with
any teacher): what a Jacobian conditioned on the command it was sent could learn.
Evaluation only: the sim's truth never reaches training. JSON out, machine named.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

from njf_data.errors import NjfError  # noqa: E402
from njf_model.cameras import pixel_rays, to_camera  # noqa: E402
from njf_model.control import projection_jacobians  # noqa: E402
from njf_model.evaluate import EvalOptions, Evaluator, evaluation_samples, jacobian_scores  # noqa: E402
from njf_model.field import _sample_volume, positional_encoding  # noqa: E402
from njf_model.inference import TrainedModel  # noqa: E402
from njf_model.train import checkpoint_at  # noqa: E402

PIXELS_PER_VIEW = 120  # robot pixels drawn per view for the flow teacher
JACOBIAN_SCALE_M = 0.1  # the probe's outputs are J in units of 10 cm per normalised command


class FrozenInputs:
    """The Jacobian network's inputs at world points of one encoded view, from the frozen run."""

    def __init__(self, model: TrainedModel, position_only: bool, configuration: str = ""):
        # configuration: "" (the image alone), "joints" (the sim's, an oracle) or "command" (the shards')
        self.model, self.position_only, self.configuration, self.raw = model, position_only, configuration, {}
        # the encoder's own features, before the field's learnt projections of them: a hook keeps them
        model.field.encoder.register_forward_hook(lambda module, inputs, output: self.raw.__setitem__("f", output))

    def encode(self, sample, i: int):
        return self.model.encode(self.model.input_image(sample, i), sample.K[i], sample.world_from_camera[i],
                                 sample.command)

    @torch.no_grad()
    def __call__(self, encoding, points: torch.Tensor, sample, truth=None) -> torch.Tensor:
        field = self.model.field
        camera_points = to_camera(points[None], encoding.world_from_camera)
        features = _sample_volume(self.raw["f"], encoding, camera_points)[0]
        depth = _sample_volume(encoding.depth, encoding, camera_points)[0]
        position = positional_encoding(field._centred(points[None], camera_points), field.config.frequencies)[0]
        offset = positional_encoding((camera_points[0, :, 2:3] - depth) / field.config.depth_offset_scale_m,
                                     field.config.frequencies)
        if self.position_only:
            features = torch.zeros_like(features)
        parts = [features, position, offset]
        if self.configuration:
            values = truth.state["joint_positions"][sample.step] if self.configuration == "joints" else sample.command
            parts.append(torch.as_tensor(values, dtype=torch.float32).expand(len(points), -1))
        return torch.cat(parts, -1)


def marker_views(evaluator: Evaluator, inputs: FrozenInputs, split: str):
    """Per visible marker view: (probe inputs, the run's own J at the marker, true J, δu, true 3D motion)."""
    rows = {key: [] for key in ("x", "run", "truth", "delta", "motion")}
    for sample in evaluation_samples(evaluator.folder, split, None):
        truth = evaluator.truth(sample.episode)
        for i, camera in enumerate(sample.camera_ids):
            seen = truth.seen_markers(sample.step, camera)
            if seen is None or not seen[2].any():
                continue
            points, jacobians, visible = seen
            after = truth.state["markers"][sample.step + 1]
            encoding = inputs.encode(sample, i)
            world = torch.as_tensor(points[visible], dtype=torch.float32)
            rows["x"].append(inputs(encoding, world, sample, truth))
            with torch.no_grad():
                rows["run"].append(inputs.model.field.query_jacobian(encoding, world[None])[0])
            rows["truth"].append(torch.as_tensor(jacobians[visible], dtype=torch.float32))
            rows["delta"].append(torch.as_tensor(sample.delta, dtype=torch.float32).expand(len(world), -1))
            rows["motion"].append(torch.as_tensor(after[visible] - points[visible], dtype=torch.float32))
    return {key: torch.cat(value) for key, value in rows.items()}


def pixel_flows(evaluator: Evaluator, inputs: FrozenInputs, generator: np.random.Generator):
    """Robot pixels of each training view: (probe inputs, d pixel / d world (2 x 3), δu, the shards' flow)."""
    rows = {key: [] for key in ("x", "projection", "delta", "flow")}
    for sample in evaluation_samples(evaluator.folder, "train", None):
        for i in range(len(sample.camera_ids)):
            depth, flow = sample.depth[i], sample.flow[i]
            ys, xs = np.nonzero(sample.mask[i] & (depth > 0) & np.isfinite(flow).all(-1))
            if len(ys) == 0:
                continue
            pick = generator.choice(len(ys), min(PIXELS_PER_VIEW, len(ys)), replace=False)
            ys, xs = ys[pick], xs[pick]
            K = torch.as_tensor(sample.K[i], dtype=torch.float32)
            pose = torch.as_tensor(sample.world_from_camera[i], dtype=torch.float32)
            pixels = torch.as_tensor(np.stack([xs, ys], -1), dtype=torch.float32)
            origins, directions = pixel_rays(K, pose, pixels)  # directions at camera z = 1: times the z-depth
            world = origins + directions * torch.as_tensor(depth[ys, xs], dtype=torch.float32)[:, None]
            rows["x"].append(inputs(inputs.encode(sample, i), world, sample))
            # d pixel / d world point (2 x 3): the pixel motion of each world axis moved by one
            rows["projection"].append(projection_jacobians(world, torch.eye(3).expand(len(world), 3, 3), K, pose))
            rows["delta"].append(torch.as_tensor(sample.delta, dtype=torch.float32).expand(len(world), -1))
            rows["flow"].append(torch.as_tensor(flow[ys, xs], dtype=torch.float32))
    return {key: torch.cat(value) for key, value in rows.items()}


def fit(train: dict, teacher: str, n: int, iterations: int = 6000, batch: int = 1024) -> tuple[nn.Module, tuple]:
    mean, std = train["x"].mean(0), train["x"].std(0) + 1e-6
    x = (train["x"] - mean) / std
    torch.manual_seed(0)
    width = 256
    probe = nn.Sequential(nn.Linear(x.shape[1], width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                          nn.Linear(width, width), nn.ReLU(), nn.Linear(width, 3 * n))
    optimiser = torch.optim.Adam(probe.parameters(), 1e-3, weight_decay=1e-5)
    for _ in range(iterations):
        index = torch.randint(0, len(x), (batch,))
        J = probe(x[index]).view(-1, 3, n)
        if teacher == "jacobians":
            loss = (J - train["truth"][index] / JACOBIAN_SCALE_M).pow(2).mean()
        elif teacher == "motion":  # in units of 5 mm
            moved = (J * JACOBIAN_SCALE_M @ train["delta"][index, :, None])[..., 0]
            loss = (moved - train["motion"][index]).div(0.005).pow(2).mean()
        else:  # pixels
            moved = J * JACOBIAN_SCALE_M @ train["delta"][index, :, None]
            loss = ((train["projection"][index] @ moved)[..., 0] - train["flow"][index]).pow(2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return probe, (mean, std)


def scores(predicted: torch.Tensor, truth: torch.Tensor) -> dict:
    relative, cosine = jacobian_scores(predicted.double().numpy(), truth.double().numpy())
    return {"relative_frobenius": round(float(np.mean(relative)), 4),
            "cosine_per_channel": [round(float(np.nanmean(cosine[:, k])), 3) for k in range(cosine.shape[1])]}


def sim_evaluator(parser: argparse.ArgumentParser, model: TrainedModel, dataset: Path, split: str,
                  needs_truth: bool = True) -> Evaluator:
    """An evaluator of the run on a capture, refused when the marker teachers or scores need the sim's truth."""
    evaluator = Evaluator(model, dataset, EvalOptions(split=split, views="input"))
    if needs_truth and not evaluator.has_truth:
        parser.error(f"{dataset} has no sim ground truth (groundtruth/): the probe needs the sim's marker Jacobians")
    return evaluator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--dataset", type=Path, help="Sim dataset with shards [default: the run's].")
    parser.add_argument("--step", type=int, help="Checkpoint step [default: the latest].")
    parser.add_argument("--teacher", choices=("jacobians", "motion", "flow"), default="jacobians")
    parser.add_argument("--position-only", action="store_true", help="Zero the image features: position alone.")
    parser.add_argument("--joint-input", action="store_true", help="Also give the probe the sim's joint positions "
                        "(an oracle input; marker teachers only).")
    parser.add_argument("--command-input", action="store_true", help="Also give the probe the sample's command.")
    parser.add_argument("--extra-dataset", type=Path, help="Another sim capture of the robot whose episodes (both "
                        "splits) add training configurations (teacher jacobians or motion).")
    parser.add_argument("--fit-dataset", type=Path, help="Another sim capture of the robot whose training "
                        "episodes the probe is fitted on instead of the dataset's (scored on the dataset's held-out).")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.joint_input and args.command_input:
        parser.error("--joint-input and --command-input are two configurations: give one")
    if args.joint_input and args.teacher == "flow":
        parser.error("--joint-input reads the sim's joints of marker views: use it with --teacher jacobians or motion")
    if args.extra_dataset and args.teacher == "flow":
        parser.error("--extra-dataset adds marker views: use it with --teacher jacobians or motion")
    if args.extra_dataset and args.fit_dataset:
        parser.error("--extra-dataset adds to the dataset's training episodes, --fit-dataset replaces them: give one")
    started = time.perf_counter()
    try:
        checkpoint = checkpoint_at(args.run, args.step) if args.step is not None else None
    except NjfError as error:
        parser.error(str(error))
    model = TrainedModel.load(args.run, checkpoint)
    dataset = args.dataset or Path(model.meta["dataset"])
    evaluator = sim_evaluator(parser, model, dataset, "test")
    configuration = "joints" if args.joint_input else "command" if args.command_input else ""
    inputs = FrozenInputs(model, args.position_only, configuration)
    held_out = marker_views(evaluator, inputs, "test")
    fitted_on = sim_evaluator(parser, model, args.fit_dataset, "train", needs_truth=args.teacher != "flow") \
        if args.fit_dataset else evaluator
    if args.teacher == "flow":
        train = pixel_flows(fitted_on, inputs, np.random.default_rng(0))
    else:
        train = marker_views(fitted_on, inputs, "train")
        if args.extra_dataset:
            extra = sim_evaluator(parser, model, args.extra_dataset, "train")
            more = [marker_views(extra, inputs, split) for split in ("train", "test")]
            train = {key: torch.cat([train[key]] + [m[key] for m in more]) for key in train}
    probe, (mean, std) = fit(train, args.teacher, len(model.command_names))
    with torch.no_grad():
        predicted = probe((held_out["x"] - mean) / std).view(len(held_out["x"]), 3, -1) * JACOBIAN_SCALE_M
    result = {"benchmark": "jacobian_probe", "machine": machine(), "command": " ".join(sys.argv),
              "run": str(args.run), "step": args.step, "dataset": str(dataset), "teacher": args.teacher,
              "position_only": args.position_only, "configuration_input": configuration or None,
              "extra_dataset": str(args.extra_dataset or ""),
              "fit_dataset": str(args.fit_dataset or ""),
              "training_points": len(train["x"]), "held_out_marker_views": len(held_out["x"]),
              "run_at_true_points": scores(held_out["run"], held_out["truth"]),
              "probe": scores(predicted, held_out["truth"]), "seconds": round(time.perf_counter() - started, 1)}
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
