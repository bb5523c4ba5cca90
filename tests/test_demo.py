"""`njf demo`: its plans, its commands, a tiny end-to-end run, and resuming it."""

from __future__ import annotations

import json
import shlex
import warnings
from dataclasses import replace
from pathlib import Path

import pytest

from njf_data.errors import NjfError
from njf_model import demo as demo_module
from njf_model.demo import DemoPlan, demo_plan, robot_tasks, run_demo, step_commands

# The smallest plan that still calibrates (the board needs 640x480) and reaches control: ~1 minute.
TINY = DemoPlan(robot="finger", cameras=2, episodes=2, steps=2, calibration_views=6, test_fraction=0.5,
                resolution=(32, 24), train_steps=4, train_budget_s=1e-6,
                train_settings=("batch_size=2", "rays_per_image=96", "coarse_samples=10", "fine_samples=4",
                                "model.width=32", "model.feature_dim=16", "model.encoder_widths=[8,16,16]",
                                "log_every=1", "inference_coarse_samples=16", "inference_fine_samples=8"),
                eval_samples=1, tasks=("poses",), control_scenarios=("clean",), control_max_steps=3, workers=1)


def test_the_quick_plan_is_the_finger_and_the_default_is_issue_7s_poppy_arm() -> None:
    quick, default = demo_plan(quick=True), demo_plan()
    assert quick.robot == "finger" and quick.tasks == ("poses",) and quick.train_budget_s is not None
    assert default.robot == "poppy-arm" and default.cameras == 12 and default.episodes * default.steps >= 400
    assert default.train_steps is None and default.train_budget_s is None  # the training defaults
    assert set(robot_tasks("poppy-arm")) == {"square", "mit"} == set(default.tasks)


def _resolve(argv: list[str]):
    """The click command an `njf ...` line names, parsed (options checked) without running it."""
    from njf_cli.main import cli

    command, name, ctx = cli, "njf", None
    while True:
        ctx = command.make_context(name, argv, parent=ctx)
        if not hasattr(command, "resolve_command"):
            return ctx
        with warnings.catch_warnings():  # click 8.2 deprecates protected_args; 8.1 still needs it
            warnings.simplefilter("ignore", DeprecationWarning)
            name, command, argv = command.resolve_command(ctx, ctx.protected_args + ctx.args)


@pytest.mark.parametrize("plan", [demo_plan(quick=True), demo_plan(), TINY], ids=["quick", "default", "tiny"])
def test_every_reproducing_command_is_a_valid_njf_command_line(plan, tmp_path: Path) -> None:
    for folder in ("dataset", "run"):
        (tmp_path / folder).mkdir()
    commands = step_commands(plan, tmp_path)
    commands["visualize"] = commands["visualize"].replace("SAMPLE", "episode-0001:0")
    assert {"capture", "calibrate", "extract-flow", "segment", "track", "shard", "train", "eval-depth-flow"} <= set(
        commands)
    for line in commands.values():
        words = shlex.split(line)
        assert words[0] == "njf"
        _resolve(words[1:])  # raises click.UsageError / BadParameter on a wrong option


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo") / "tiny"
    lines: list[str] = []
    slice_steps, demo_module.TRAIN_SLICE_STEPS = demo_module.TRAIN_SLICE_STEPS, 2  # so the budget stops it at 2 of 4
    try:
        summary = run_demo(out, TINY, log=demo_module.DemoLog(line=lines.append))
    finally:
        demo_module.TRAIN_SLICE_STEPS = slice_steps
    return out, summary | {"lines": lines}


def test_a_tiny_demo_runs_every_step_and_writes_the_report(tiny_demo) -> None:
    out, summary = tiny_demo
    assert list(summary["steps"]) == ["data-stages", "eval-calibration", "eval-motion", "train", "eval-depth-flow",
                                      "visualize", "control-poses"]
    assert all(s["computed"] for s in summary["steps"].values())
    stages = summary["steps"]["data-stages"]["stages"]
    assert set(stages) == {"capture", "detect-board", "calibrate", "extract-flow", "segment", "track", "shard",
                           "shard-index"}
    # the budget stopped training after its first slice, and the command says how to get the same weights
    assert summary["steps"]["train"]["stopped_by_budget"] is True
    assert summary["steps"]["train"]["steps"] == 2
    assert summary["steps"]["train"]["command"].endswith("--until 2")
    assert any("budget is spent" in line for line in summary["lines"])
    page = (out / "report.html").read_text()
    assert "<h2>Calibration</h2>" in page and "control-poses" not in page.split("<h2>Steps</h2>")[0]
    assert "not available" not in page  # every section found its files
    error = summary["steps"]["visualize"].get("error")  # a 2-step model may render no surface for the point cloud
    assert error is None or "njf visualize failed" in page
    for path in ("eval/calibration.json", "eval/motion.json", "eval/depth-flow/metrics.json",
                 "visualize/jacobian.png", "control/control-poses.json", "control/control-poses-clean.png"):
        assert (out / path).is_file(), path


def test_a_rerun_reuses_every_step_and_a_lost_output_is_redone(tiny_demo) -> None:
    out, _ = tiny_demo
    again = run_demo(out, TINY)
    assert [n for n, s in again["steps"].items() if s["computed"]] == []
    (out / "eval" / "depth-flow" / "metrics.json").unlink()
    third = run_demo(out, TINY)
    assert [n for n, s in third["steps"].items() if s["computed"]] == ["eval-depth-flow"]
    assert json.loads((out / "demo.json").read_text())["plan"]["robot"] == "finger"


def test_a_demo_folder_made_with_other_settings_is_one_clear_error(tiny_demo) -> None:
    out, _ = tiny_demo
    with pytest.raises(NjfError, match="other settings"):
        run_demo(out, replace(TINY, episodes=3))


def test_the_command_refuses_a_folder_of_another_demo_in_one_line(tiny_demo, capsys) -> None:
    from njf_cli.main import main

    out, _ = tiny_demo
    with pytest.raises(SystemExit) as exit_info:
        main(["demo", "--quick", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 1
    assert err.startswith("error: ") and "other settings" in err and len(err.strip().splitlines()) == 1
