"""The deployed closed loop (the loop's own tracker) over several loop seeds, with the Broyden baseline
on the same tracked points: final marker error per loop and the means.

    python benchmarks/bench_control_loops.py RUN --task square [--seeds 0,1,2]
        [--scenario clean] [--track-scale S] [--max-advance N] [--live-check-px D] [--live-check-action drop|follow]
        [--final-alignment points|image] [--targets 2d|3d] [--set NAME=VALUE]
        [--no-baseline] [--tracking lk|lk-plain] [--refine-levels N] [--serial-encode]

One `njf eval-control`-style loop per seed and controller (Lucas-Kanade from the reference frame,
refined on the pixels the run's field shows as robot, as `njf eval-control` runs it; ``--tracking
lk-plain`` without the refinement; ``--refine-levels`` sets over how many scales it refines;
``--serial-encode`` encodes each frame after its points are located, not beside it);
``--track-scale`` overrides the task's tracking resolution (its ``track_scale``, else 2.5 times the
run's), ``--max-advance`` the task's ``max_advance`` (the most reference steps advanced on one
frame), ``--live-check-px`` the task's ``live_check_px`` (reference matches the live video contradicts
by more than that are not seen; 0: off), ``--live-check-action`` what such a match becomes (``follow``: where
the live video took the point), ``--final-alignment`` what the last reference step servos on (``image``: the
live frame's difference from the last reference frame), ``--targets`` the task's targets (image points or the reference points lifted to the world),
``--set NAME=VALUE`` changes a ControlParams field as in benchmarks/bench_tracker_tolerance.py. The
loops' spread is large (10-20 mm on poppy), so compare means over the same seeds. Prints one JSON
object naming the machine; evaluation only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_tracker_tolerance import aggregate, controller_results, parse_params, summary  # noqa: E402
from machine import machine  # noqa: E402
from njf_model.closed_loop import (FINAL_ALIGNMENTS, LIVE_CHECK_ACTIONS,  # noqa: E402
                                   OVERLAP_ENCODE, SCENARIOS, TARGET_KINDS)
from njf_model.control_eval import control  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--task", default="square")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--scenario", default="clean", choices=SCENARIOS)
    parser.add_argument("--track-scale", type=float, help="tracking resolution / the run's [default: the task's]")
    parser.add_argument("--max-advance", type=int, help="most reference steps advanced per frame [default: the task's]")
    parser.add_argument("--live-check-px", type=float,
                        help="judge reference matches against the live video beyond this many px [default: the task's]")
    parser.add_argument("--live-check-action", choices=LIVE_CHECK_ACTIONS,
                        help="a contradicted match is dropped or followed [default: the task's]")
    parser.add_argument("--final-alignment", choices=FINAL_ALIGNMENTS,
                        help="the last reference step servoed on the points or on the image [default: the task's]")
    parser.add_argument("--image-from-px", type=float,
                        help="the image step takes over under this points' RMS, model px [default: the task's]")
    parser.add_argument("--targets", choices=TARGET_KINDS, help="image or world targets [default: the task's]")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("--no-baseline", action="store_true", help="the NJF controller only")
    parser.add_argument("--tracking", default="lk", choices=("lk", "lk-plain"),
                        help="the loop's tracker, or Lucas-Kanade without its weighted refinement")
    parser.add_argument("--refine-levels", type=int,
                        help="scales of the weighted refinement, coarse to fine [default: the task's, else closed_loop's]")
    parser.add_argument("--serial-encode", dest="overlap_encode", action="store_false", default=OVERLAP_ENCODE,
                        help="encode each frame after its points are located, not beside it")
    args = parser.parse_args()
    params = parse_params(args.set)
    seeds = [int(s) for s in args.seeds.split(",")]
    controllers = ("njf",) if args.no_baseline else ("njf", "broyden")
    loops, started = {name: [] for name in controllers}, time.perf_counter()
    for seed in seeds:
        document, _ = control(args.run, args.task, seed=seed, controllers=controllers, tracking=args.tracking,
                              scenarios=(args.scenario,), params=params, track_scale=args.track_scale,
                              max_advance=args.max_advance, live_check_px=args.live_check_px,
                              live_check_action=args.live_check_action, final_alignment=args.final_alignment,
                              image_from_px=args.image_from_px, targets=args.targets,
                              refine_levels=args.refine_levels, overlap_encode=args.overlap_encode)
        for name, result in controller_results(document["scenarios"][args.scenario], controllers):
            loops[name].append(summary(seed, result) | {"loop_hz": result.get("loop_hz")})
            print(json.dumps({"controller": name} | loops[name][-1]), file=sys.stderr, flush=True)
    report = {"benchmark": "control_loops", "machine": machine(), "run": str(args.run),
              "checkpoint_step": document["checkpoint_step"], "task": args.task, "scenario": args.scenario,
              "seeds": seeds, "tracking": args.tracking,
              "refine_levels": document["refine_levels"], "overlap_encode": args.overlap_encode,
              "targets": document["targets"], "track_scale": args.track_scale,
              "max_advance": document["max_advance"], "live_check_px": document["live_check_px"],
              "live_check_action": document["live_check_action"], "final_alignment": document["final_alignment"],
              "image_from_px": document["image_from_px"], "track_resolution": document["track_resolution"], "film_resolution": document["film_resolution"],
              "params": params.to_json(),
              "wall_s": time.perf_counter() - started, "njf": aggregate(loops["njf"])}
    if "broyden" in controllers:
        report["baseline"] = aggregate(loops["broyden"])
    report["command"] = "python benchmarks/bench_control_loops.py " + " ".join(sys.argv[1:])
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
