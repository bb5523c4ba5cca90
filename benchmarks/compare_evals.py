"""Did a change help? Two `njf eval-depth-flow --json` documents compared sample by sample.

    python benchmarks/compare_evals.py NEW.json BASELINE.json [--headline depth_error_robot_mm ...]

Both must score the same samples (the same dataset by folder name, split, views and --max-samples).
For each headline: both runs' means over the shared samples, the mean per-sample difference (NEW
minus BASELINE; negative is better for these error metrics) and its standard error, and how many
samples got better and worse. Hard poses are hard for every run, so this standard error is much
smaller than either run's own (`standard_errors` in each document): it is the one to quote when
one run is said to beat another on the same samples. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from njf_data.errors import NjfError
from njf_model.evaluate import HEADLINES, paired_difference

DEFAULT_HEADLINES = ("depth_error_robot_mm", "depth_median_error_robot_mm", "flow_error_robot_px")


def _read(path: Path) -> dict:
    try:
        document = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        sys.exit(f"error: cannot read {path} as an evaluation's JSON ({error}); "
                 "give `njf eval-depth-flow --json`'s output")
    if "records" not in document:
        sys.exit(f"error: {path} holds no per-image records; give `njf eval-depth-flow --json`'s output")
    return document


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("new", type=Path)
    parser.add_argument("baseline", type=Path)
    parser.add_argument("--headline", action="append", choices=sorted(HEADLINES),
                        help=f"Repeat for several [default: {', '.join(DEFAULT_HEADLINES)}].")
    parser.add_argument("--per-sample", action="store_true", help="Also list each sample's difference.")
    args = parser.parse_args()
    new, baseline = _read(args.new), _read(args.baseline)
    results = {}
    for headline in args.headline or DEFAULT_HEADLINES:
        try:
            result = paired_difference(new, baseline, headline)
        except NjfError as error:
            sys.exit(f"error: {error}")
        if not args.per_sample:
            result.pop("per_sample")
        results[headline] = result
    print(json.dumps({"benchmark": "compare_evals", "new": str(args.new), "baseline": str(args.baseline),
                      "new_run": new.get("run"), "baseline_run": baseline.get("run"),
                      "dataset": Path(new["dataset"]).name, "split": new["split"], "views": new["views"],
                      "paired": results}, indent=2))


if __name__ == "__main__":
    main()
