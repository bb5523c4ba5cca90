"""What tracker the closed loop needs: the loop with the sim's true point positions, corrupted
the way a tracker errs, against the final marker error it reaches.

    python benchmarks/bench_tracker_tolerance.py RUN --task square [--seeds 0,1,2]
        [--errors 1:0,1:0.1,1:0.3,0.7:0,0.5:0] [--set max_damping_scale=16] [--baseline] [--track-scale S]
        [--scenario clean] [--max-advance N]

Each error ``SHRINK:NOISE`` reports every point at ``target + SHRINK (true - target)`` plus Gaussian
noise of NOISE model px per axis and step (njf_model.closed_loop.OracleError): SHRINK < 1 is the
bias Lucas-Kanade has on a thin link over a textured table (benchmarks/bench_tracking.py measures
how much of the motion it recovers), NOISE its jitter. ``1:0`` is the exact oracle. The NJF
controller runs with the defaults (``--set NAME=VALUE`` changes a ControlParams field), in the clean
scene (``--scenario``: another, e.g. ``background``, which measures the model's robustness to the change
apart from the tracker's), one loop per seed; with ``--baseline`` the Broyden baseline runs on the same corrupted points.
``--track-scale`` overrides the task's tracking resolution, which also places the reference points
(a 3-px grid at that resolution), so the loops at two scales control different points.
``--max-advance`` overrides the task's ``max_advance`` (the most reference steps advanced on one frame).
Prints one JSON object naming the machine; evaluation only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from machine import machine  # noqa: E402
from njf_data.errors import NjfError  # noqa: E402
from njf_model.closed_loop import SCENARIOS, OracleError  # noqa: E402
from njf_model.config import convert_setting  # noqa: E402
from njf_model.control import ControlParams  # noqa: E402
from njf_model.control_eval import control  # noqa: E402


def parse_errors(text: str) -> list[tuple[float, float]]:
    try:
        return [(float(shrink), float(noise)) for shrink, noise in (item.split(":") for item in text.split(","))]
    except ValueError:
        raise SystemExit(f"--errors {text!r}: give SHRINK:NOISE pairs separated by commas, e.g. 1:0,0.7:0")


def parse_params(items: list[str]) -> ControlParams:
    """ControlParams with ``NAME=VALUE`` changes, each converted as `njf train --set` converts its settings."""
    types = {f.name: str(f.type) for f in fields(ControlParams)}
    changes = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in types:
            raise SystemExit(f"--set {item!r}: no control parameter {name!r}; known: {', '.join(types)}")
        try:
            changes[name] = convert_setting(value, types[name], name)
        except NjfError as e:
            raise SystemExit(f"--set {item!r}: {e}") from None
    return replace(ControlParams(), **changes)


def summary(seed: int, result: dict) -> dict:
    return {"seed": seed, "final_marker_error_mm": result["final_marker_error_mm"], "steps": result["steps"],
            "reference_steps_done": result["reference_steps_done"], "reference_steps": result["reference_steps"],
            "stop_reason": result["stop_reason"], "reached": result["reached"],
            # at the last frame: what the loop read, what was truly left, the tracker's median error (model px)
            "final_rms_px": result.get("final_rms_px"), "final_true_rms_px": result.get("final_true_rms_px"),
            "final_tracking_error_px": result.get("final_tracking_error_px"),
            # per hinge, degrees: a loop ending off with one joint far out (the hand turned) reads apart from a spread one
            "final_joint_errors_deg": result.get("final_joint_errors_deg"),
            "contradicted_matches": result.get("contradicted_matches"), "image_steps": result.get("image_steps")}


def controller_results(entry: dict, controllers: tuple[str, ...]):
    """(name, result) of each controller that ran, from one scenario's entry of the control metrics
    (the NJF loop's figures at its top level, the baseline's under ``baseline``)."""
    for name, result in (("njf", entry), ("broyden", entry.get("baseline"))):
        if name in controllers:
            yield name, result


def aggregate(loops: list[dict]) -> dict:
    """The loops' mean final error with its standard error, and their median. Poppy's loops spread
    10-20 mm from seed to seed, so a difference between two settings' means smaller than about twice
    the standard error can be chance: compare them loop by loop over the same seeds."""
    errors = np.array([loop["final_marker_error_mm"] for loop in loops], dtype=np.float64)
    sem = float(errors.std(ddof=1) / np.sqrt(len(errors))) if len(errors) > 1 else None
    return {"mean_final_marker_error_mm": float(errors.mean()), "sem_final_marker_error_mm": sem,
            "median_final_marker_error_mm": float(np.median(errors)),
            "reached": sum(loop["reached"] for loop in loops), "loops": loops}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--task", default="square")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--errors", default="1:0,1:0.1,1:0.3,0.7:0,0.5:0")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("--baseline", action="store_true", help="also run the Broyden baseline")
    parser.add_argument("--track-scale", type=float, help="tracking resolution / the run's [default: the task's]")
    parser.add_argument("--scenario", default="clean", choices=SCENARIOS)
    parser.add_argument("--max-advance", type=int, help="most reference steps advanced per frame [default: the task's]")
    args = parser.parse_args()
    params = parse_params(args.set)
    seeds = [int(s) for s in args.seeds.split(",")]
    controllers = ("njf", "broyden") if args.baseline else ("njf",)
    rows, started = [], time.perf_counter()
    for shrink, noise in parse_errors(args.errors):
        loops = {name: [] for name in controllers}
        for seed in seeds:
            document, _ = control(args.run, args.task, seed=seed, controllers=controllers, tracking="oracle",
                                  params=params, oracle_error=OracleError(shrink, noise, seed),
                                  track_scale=args.track_scale, scenarios=(args.scenario,),
                                  max_advance=args.max_advance)
            scenario = document["scenarios"][args.scenario]
            for name, result in controller_results(scenario, controllers):
                loops[name].append(summary(seed, result))
                print(json.dumps({"controller": name, "shrink": shrink, "noise_px": noise} | loops[name][-1]),
                      file=sys.stderr, flush=True)
        row = {"shrink": shrink, "noise_px": noise} | aggregate(loops["njf"])
        if args.baseline:
            row["baseline"] = aggregate(loops["broyden"])
        rows.append(row)
    print(json.dumps({"benchmark": "tracker_tolerance", "machine": machine(), "run": str(args.run),
                      "checkpoint_step": document["checkpoint_step"], "task": args.task, "scenario": args.scenario,
                      "seeds": seeds, "max_advance": document["max_advance"],
                      "track_resolution": document["track_resolution"],
                      "params": params.to_json(), "wall_s": time.perf_counter() - started, "errors": rows,
                      "command": "python benchmarks/bench_tracker_tolerance.py " + " ".join(sys.argv[1:])},
                     indent=2))


if __name__ == "__main__":
    main()
