"""Accuracy reached at fixed wall-clock training budgets: depth and flow after 10, 30, 60 minutes.

    python benchmarks/bench_budgets.py DATASET [--budgets 10,30,60] [--eval-samples 3] [--out RUN]
        [--set KEY=VALUE ...] [--quick]

Trains one run at the defaults (plus --set) in slices (`train(..., until=step)` then resume, so
njf_model/train.py needs no time limit of its own) and, whenever the training time reaches the
next budget, evaluates depth and flow on the held-out split (`njf eval-depth-flow --views input
--max-samples N`). Only time spent in train() counts towards a budget; evaluation is not counted.
The learning-rate schedule is the default's (cosine over `steps`), so a budget that ends before
`steps` stops with the rate not yet decayed: this measures what a user gets by stopping early.
`--quick` takes budgets of a few seconds for a smoke run. Prints one JSON object naming the machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # machine.py sits next to this script
from machine import machine  # noqa: E402

from njf_model.config import load_config, to_json  # noqa: E402
from njf_model.evaluate import EvalOptions, evaluate  # noqa: E402
from njf_model.train import train  # noqa: E402

QUICK_BUDGETS_MIN = (0.5, 1.0)
FIRST_SLICE_STEPS = 3  # measures the step time; short, so even a tiny budget is not overrun by much
MAX_SLICE_STEPS = 200  # a slice ends with a checkpoint and a resume replays the loader: keep them few


def _budgets(text: str) -> tuple[float, ...]:
    try:
        values = tuple(sorted(float(v) for v in text.split(",")))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of minutes, e.g. 10,30,60") from None
    if not values or values[0] <= 0:
        raise argparse.ArgumentTypeError("budgets must be positive minutes")
    return values


def measure(dataset: str, run: Path, budgets_min: tuple[float, ...], overrides: list[str], eval_samples: int) -> dict:
    config = load_config(None, overrides)
    rows, trained_s, step, seconds_per_step = [], 0.0, 0, None
    for budget in budgets_min:
        while trained_s < budget * 60 and step < config.steps:
            left = budget * 60 - trained_s
            # Aim each slice at the budget from the measured step time; the first slice is short, to measure it.
            size = FIRST_SLICE_STEPS if seconds_per_step is None else max(1, min(MAX_SLICE_STEPS,
                                                                                 int(left / seconds_per_step)))
            until = min(step + size, config.steps)
            started = time.perf_counter()
            train(dataset, run, config, resume=step > 0, until=until)
            elapsed = time.perf_counter() - started
            trained_s += elapsed
            seconds_per_step = elapsed / (until - step)
            step = until
        if rows and rows[-1]["step"] == step:  # the last slice already ran past this budget too
            rows.append({**rows[-1], "budget_min": budget, "note": "the previous budget's last slice overran this one"})
            continue
        started = time.perf_counter()
        document = evaluate(run, None, EvalOptions(split="test", views="input", max_samples=eval_samples))
        jacobian = document.get("jacobian") or {}
        rows.append({"budget_min": budget, "trained_s": round(trained_s, 1), "step": step,
                     "depth_error_robot_mm": document["depth_error_robot_mm"],
                     "depth_error_all_mm": document["depth_error_all_mm"],
                     "flow_error_robot_px": document["flow_error_robot_px"],
                     "flow_error_all_px": document["flow_error_all_px"],
                     # how far other held-out samples could move the two headlines (evaluate.standard_errors)
                     "depth_error_robot_se_mm": document["standard_errors"]["depth_error_robot_mm"],
                     "flow_error_robot_se_px": document["standard_errors"]["flow_error_robot_px"],
                     "jacobian_relative_error": (jacobian.get("relative_frobenius") or {}).get("mean"),
                     "eval_s": round(time.perf_counter() - started, 1)})
        if step >= config.steps:
            rows[-1]["note"] = f"reached the configured {config.steps} steps before the budget"
    return {"config": to_json(config), "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset")
    parser.add_argument("--budgets", type=_budgets, default=(10.0, 30.0, 60.0), help="minutes of training")
    parser.add_argument("--eval-samples", type=int, default=3, help="held-out samples per evaluation")
    parser.add_argument("--out", type=Path, help="keep the run here (default: a temporary folder)")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--quick", action="store_true", help=f"budgets of {QUICK_BUDGETS_MIN} minutes")
    args = parser.parse_args()
    budgets = QUICK_BUDGETS_MIN if args.quick else args.budgets
    with tempfile.TemporaryDirectory() as scratch:
        run = args.out or Path(scratch) / "run"
        if (run / "checkpoints").exists():
            parser.error(f"{run} already holds a run; give a new --out")
        result = measure(args.dataset, run, budgets, args.overrides, args.eval_samples)
    print(json.dumps({"benchmark": "train_budgets", "machine": machine(),
                      "command": "python benchmarks/bench_budgets.py " + " ".join(sys.argv[1:]),
                      "dataset": args.dataset, "budgets_min": list(budgets), **result}, indent=2))


if __name__ == "__main__":
    main()
