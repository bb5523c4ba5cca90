"""The model's 2D Jacobians of a task's tracked points against the sim's, along the task's reference.

    python benchmarks/bench_task_jacobians.py RUN --task NAME [--steps 0,20,42] [--epsilon 0.05]
        [--offset CHANNEL=DELTA ...]

For each chosen reference step: the sim robot is commanded to that step's command and settles; the
reference's points that lie on the robot (the sim's truth, `njf_model.closed_loop.PointTruth`)
are placed where they truly are; the model encodes the control camera's frame and renders their
2D Jacobians (as the controller does); the sim's are central finite differences of the same
points' true positions under ±epsilon per channel. ``--offset m6=0.5`` adds 0.5 (normalised units) to
that channel's command at every step, clipped to the safe range: the Jacobians away from the path, where
a loop that has let a joint drift must find its way back. Prints, per step and channel, the cosine
between the two (over the points the model sees) and the ratio of their sizes, as JSON naming
the machine. Evaluation only: a diagnosis of where the learnt Jacobian misleads the controller.

Per step also the command directions ordered by how much the points' image moves per millimetre
the markers move (``directions``, weakest first): the generalised eigenvectors of the sim's point
Jacobian against its marker Jacobian, each scaled to move the markers 1 mm RMS, with the points'
true RMS image motion along it (model px), the model's, and the cosine between the two motions.
Along the weakest direction a loop that reads its points to within e px RMS can leave the markers
e / px_rms_per_mm mm from the target (docs/control-history.md, "The previous frame's positions, and what
one camera can see").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

from njf_data.dataset import Dataset  # noqa: E402
from njf_data.errors import NjfError  # noqa: E402
from njf_data.sim import SimRobot  # noqa: E402
from njf_model.closed_loop import (SimWorld, Views, film_size, load_task, make_reference, model_camera,  # noqa: E402
                                   oracle_reference)
from njf_model.config import convert_setting  # noqa: E402
from njf_model.control import projection_jacobians, surface_jacobians  # noqa: E402
from njf_model.inference import TrainedModel  # noqa: E402


def directions(true: np.ndarray, markers: np.ndarray, learnt: np.ndarray) -> list[dict]:
    """The command directions from the least to the most visible per millimetre (module docstring), from
    the sim's point Jacobian ``true`` (2S, n) px per unit, its marker Jacobian ``markers`` (3M, n) mm per
    unit and the model's point Jacobian ``learnt`` (2S, n)."""
    points, count = len(true) // 2, len(markers) // 3
    image = true.T @ true / points      # du^T image du: mean squared image motion of a point, px^2
    marker = markers.T @ markers / count  # du^T marker du: mean squared marker motion, mm^2
    # generalised symmetric eigenproblem image v = w marker v, through marker's Cholesky factor
    inverse = np.linalg.inv(np.linalg.cholesky(marker))
    values, vectors = np.linalg.eigh(inverse @ image @ inverse.T)
    rows = []
    for value, v in zip(values, (inverse.T @ vectors).T):  # each v moves the markers 1 mm RMS
        seen, predicted = true @ v, learnt @ v
        norms = np.linalg.norm(seen) * np.linalg.norm(predicted)
        rows.append({"px_rms_per_mm": float(np.sqrt(max(value, 0.0))),
                     "model_px_rms_per_mm": float(np.linalg.norm(predicted) / np.sqrt(points)),
                     "model_cosine": float(seen @ predicted / norms) if norms > 0 else None,
                     "command_per_mm": v.tolist()})
    return rows


def command_offset(items: list[str], names: list[str]) -> np.ndarray:
    """(n,) the ``CHANNEL=DELTA`` items as an offset per command channel; an unknown channel is an error."""
    offset = np.zeros(len(names))
    for item in items:
        name, _, value = item.partition("=")
        if name not in names:
            raise SystemExit(f"--offset {item!r}: no command channel {name!r}; known: {', '.join(names)}")
        try:
            offset[names.index(name)] += convert_setting(value, "float", name)
        except NjfError as e:
            raise SystemExit(f"--offset {item!r}: {e}") from None
    return offset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--task", required=True)
    parser.add_argument("--steps", help="Comma-separated reference steps [default: five spread over the task].")
    parser.add_argument("--epsilon", type=float, default=0.05, help="Finite-difference step, normalised units.")
    parser.add_argument("--track-scale", type=float, default=2.5)
    parser.add_argument("--offset", action="append", default=[], metavar="CHANNEL=DELTA",
                        help="Add DELTA (normalised) to CHANNEL's command at every step (repeatable).")
    args = parser.parse_args()
    torch.set_num_threads(1)

    model = TrainedModel.load(args.run)
    dataset = Path(model.meta["dataset"])
    manifest = Dataset.open(dataset).manifest
    task = load_task(args.task, manifest.robot.name)
    offset = command_offset(args.offset, [c.name for c in manifest.robot.commands])  # before the slow part
    capture = manifest.cameras[0]
    size = tuple(model.resolution)
    views = Views.at_scale(size, args.track_scale, model.input_resolution)
    world = SimWorld.for_task(task, manifest.robot.name, task.camera, len(manifest.cameras), capture.width,
                              capture.height, "clean", 0, reference=True,
                              film_size=film_size(views.track_size, (capture.width, capture.height)))
    reference = oracle_reference(make_reference(world, task, views, truth=True), world, views)
    K, pose = model_camera(world, model, dataset)
    K_t, pose_t = torch.as_tensor(K, dtype=torch.float32), torch.as_tensor(pose, dtype=torch.float32)
    count = len(task.commands)
    steps = [int(s) for s in args.steps.split(",")] if args.steps else \
        sorted(set(np.linspace(0, count - 1, 5).round().astype(int).tolist()))
    world.robot = SimRobot(world.scene, seed=0)

    def true_positions():
        return reference.truth.locate(0, world, size)

    rows = []
    for k in steps:
        u = np.clip(task.commands[k] + offset, -1.0, 1.0)
        world.send(u)
        world.robot.settle(max_time=3.0)
        points, seen = true_positions()
        encoding = model.encode(views.input_image(world.frame()), K, pose, u)
        surface, J3, _, opacity = surface_jacobians(model.field.bind(encoding), K_t, pose_t, points, model.near,
                                                    model.far, coarse=model.coarse, fine=model.fine, box=model.box)
        learnt = projection_jacobians(surface, J3, K_t, pose_t).numpy().astype(np.float64)
        used = seen & (opacity.numpy() >= 0.5)
        channels, true_columns, marker_columns = [], [], []
        for c in range(len(u)):
            moved = []
            for sign in (1.0, -1.0):
                v = u.copy()
                v[c] = np.clip(v[c] + sign * args.epsilon, -1.0, 1.0)
                world.send(v)
                world.robot.settle(max_time=3.0)
                moved.append((true_positions()[0], v[c], world.markers.positions(world.robot) * 1e3))
            true = (moved[0][0] - moved[1][0]) / (moved[0][1] - moved[1][1])  # (N, 2) px per unit
            true_columns.append(true[used].ravel())
            marker_columns.append(((moved[0][2] - moved[1][2]) / (moved[0][1] - moved[1][1])).ravel())  # mm per unit
            a, b = learnt[used, :, c].ravel(), true[used].ravel()
            norm_a, norm_b = np.linalg.norm(a), np.linalg.norm(b)
            channels.append({"channel": manifest.robot.commands[c].name,
                             "cosine": float(a @ b / (norm_a * norm_b)) if norm_a > 0 and norm_b > 0 else None,
                             "size_ratio": float(norm_a / norm_b) if norm_b > 0 else None,
                             "true_px_per_unit": float(norm_b / np.sqrt(max(used.sum(), 1)))})
        world.send(u)
        world.robot.settle(max_time=3.0)
        rows.append({"reference_step": k, "command": u.round(4).tolist(), "points": int(used.sum()), "channels": channels,
                     "directions": directions(np.stack(true_columns, 1), np.stack(marker_columns, 1),
                                              learnt[used].reshape(-1, len(u)))})
    world.close()
    print(json.dumps({"benchmark": "task_jacobians", "machine": machine(),
                      "command": "python benchmarks/bench_task_jacobians.py " + " ".join(sys.argv[1:]),
                      "run": str(args.run), "checkpoint_step": model.step, "task": task.name, "camera": task.camera,
                      "epsilon": args.epsilon, "offset": offset.tolist(), "steps": rows}, indent=1))


if __name__ == "__main__":
    main()
