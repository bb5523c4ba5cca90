"""Two tiny stages for testing the runner.

``square`` writes one file per unit; ``total`` reads square's record and sums it. The
environment steers them without touching their parameters (which would change the key):
NJF_TOY_LOG appends each computed unit's id to a file, NJF_TOY_SLEEP slows each unit,
NJF_TOY_FAIL makes the named unit raise, NJF_TOY_PIDS appends the pid of the process computing
each unit to a file.
"""

from __future__ import annotations

import os
import time

from njf_data.stages import Stage, UnitContext, read_record, register


def square_units(dataset, params) -> list[str]:
    return [f"u{i:02d}" for i in range(params["units"])]


def compute_square(ctx: UnitContext) -> dict:
    log = os.environ.get("NJF_TOY_LOG")
    if log:
        with open(log, "a") as f:
            f.write(ctx.unit + "\n")
    pids = os.environ.get("NJF_TOY_PIDS")
    if pids:
        with open(pids, "a") as f:
            f.write(f"{os.getpid()}\n")
    time.sleep(float(os.environ.get("NJF_TOY_SLEEP", "0")))
    if os.environ.get("NJF_TOY_FAIL") == ctx.unit:
        raise RuntimeError(f"unit {ctx.unit} failed on purpose")
    i = int(ctx.unit[1:])
    value = i * i * ctx.params["scale"]
    ctx.output(f"toy/{ctx.unit}.txt").write_text(f"{i} squared times {ctx.params['scale']} is {value}\n")
    ctx.output(f"toy/bytes/{ctx.unit}.bin").write_bytes(bytes(range(i, i + 50)) * 100)
    return {"value": value}


def total_units(dataset, params) -> list[str]:
    return ["total"]


def compute_total(ctx: UnitContext) -> dict:
    record = read_record(ctx.dataset(), "square")
    total = sum(unit["info"]["value"] for unit in record.units.values())
    ctx.output("toy/total.txt").write_text(f"{total}\n")
    return {"total": total}


SQUARE = register(Stage("square", 1, (), square_units, compute_square, "squares of unit numbers", "toy square"))
TOTAL = register(Stage("total", 1, ("square",), total_units, compute_total, "sum of the squares", "toy total"))
