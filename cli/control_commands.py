"""`njf control` and `njf eval-control`: closed-loop control from one camera in the sim."""

from __future__ import annotations

from pathlib import Path

import click
from rich.table import Table

from njf_cli.common import AppContext, json_option, print_json

run_argument = click.argument("run", type=click.Path(path_type=Path, file_okay=False, exists=True))


def control_options(func):
    """Options both commands share."""
    options = [
        click.option("--task", "task", required=True,
                     help="A bundled task (square, fist, roll-payload, grasp, ... or a file stem like poppy-square) or a task JSON."),
        click.option("--camera", help="The control camera's id in the dataset's rig [default: the task's]."),
        click.option("--dataset", type=click.Path(path_type=Path, file_okay=False),
                     help="The dataset the run was trained on (default: the one model.json names)."),
        click.option("--method", type=click.Choice(["dls", "gradient"]), default="dls",
                     help="Solver: damped least squares on the command bounds, or the paper's gradient method."),
        click.option("--targets", type=click.Choice(["2d", "3d"]), help="Image or world targets [default: the task's]."),
        click.option("--max-steps", type=click.IntRange(min=1), help="Step limit [default: the task's]."),
        click.option("--damping", type=click.FloatRange(min=0), default=0.02, help="Damping relative to JᵀJ."),
        click.option("--fixed-damping", is_flag=True,
                     help="Keep the damping fixed instead of growing it after steps that fall short of the "
                          "error reduction they predicted (the NJF controller's trust region)."),
        click.option("--damping-patience", type=click.IntRange(min=0), default=0,
                     help="Start the grown damping again after this many steps in a row at its cap (0: never). "
                          "An experiment for noisy trackers: with the old trust region (--judge-sigmas 0) it helped "
                          "poppy's square at 0.1 px of noise, not MIT (docs/control.md)."),
        click.option("--judge-sigmas", type=click.FloatRange(min=0), default=2.0,
                     help="The trust region grows the damping after a step only if it fell short of its predicted "
                          "error reduction by more than this many standard errors of the measured reduction (0: "
                          "on the ratio alone, as before). Keeps a noisy tracker's jitter from stalling the loop."),
        click.option("--min-points", type=click.IntRange(min=0), default=0,
                     help="Hold still while fewer points than this take part in the solve (0: never). Stops a "
                          "loop whose tracker lost the robot from driving it to its limits; can also stall one."),
        click.option("--robust-px", type=click.FloatRange(min=0), default=0.0,
                     help="Huber scale of the solve, in the run's pixels: a point whose desired motion is longer "
                          "counts less (0: plain least squares). NJF's solve only: the Broyden baseline, which it "
                          "made worse, keeps plain least squares. Measured in docs/control.md."),
        click.option("--max-step", type=click.FloatRange(min=1e-4, max=2), default=0.08,
                     help="Largest command change per channel per step (normalised)."),
        click.option("--correction", type=click.FloatRange(min=0, max=1), default=0.2,
                     help="Rate of the online Broyden correction of the model's 2D Jacobians from the motion "
                          "observed (0: off, the paper's controller). Used only while it predicts the tracked "
                          "motion better than the model alone (see --always-correct)."),
        click.option("--always-correct", is_flag=True, default=False,
                     help="Use the corrected Jacobians as soon as they are learnt, not only while they "
                          "predict better than the model's."),
        click.option("--tracking", type=click.Choice(["lk", "lk-plain", "oracle"]), default="lk",
                     help="lk: the loop's tracker (Lucas-Kanade refined on the pixels the run's field shows "
                          "as robot); lk-plain: Lucas-Kanade alone; oracle: the sim's true point positions "
                          "(measures the controller apart from the tracker; sim only, never a deployable setting)."),
        click.option("--refine-levels", type=click.IntRange(min=1),
                     help="Scales the tracker's weighted refinement runs over, coarse to fine (1: the tracking "
                          "resolution only) [default: the task's, else 1]. 3 follows a link further than one window; measured in "
                          "docs/control-history.md (forty-fifth session)."),
        click.option("--live-check-px", type=click.FloatRange(min=0),
                     help="Judge each reference match against where the live video takes the point; a match "
                          "further than this many px off is contradicted (0: off) [default: the task's]."),
        click.option("--live-check-action", type=click.Choice(["drop", "follow"]),
                     help="What a contradicted match becomes: not seen, or where the live video took the point "
                          "[default: the task's]."),
        click.option("--final-alignment", type=click.Choice(["points", "image"]),
                     help="What the last reference step servos on: the tracked points, or the live image's "
                          "difference from the last reference frame [default: the task's; poppy's tasks: image, "
                          "with --image-from-px 0.3 --live-check-px 1 --live-check-action follow --refine-levels 3, "
                          "docs/control.md]."),
        click.option("--image-from-px", type=click.FloatRange(min=0),
                     help="With --final-alignment image: the image step takes over once the points' RMS is "
                          "under this many px, and hands back over twice it (0: at once) [default: the task's]."),
        click.option("--overlap-encode/--serial-encode", default=True, show_default=True,
                     help="Encode each frame on a second thread while its points are tracked (the same "
                          "commands; on two cores a step takes the longer of the two, not their sum), or "
                          "one after the other."),
        click.option("--seed", type=int, default=0, show_default=True,
                     help="Seed of the loop: the sim robot's noise (backlash, jitter) in the loop and in the filmed reference. "
                          "A loop's outcome varies with it by 10-20 mm on poppy; benchmarks/bench_control_loops.py "
                          "runs several."),
        click.option("--out", type=click.Path(path_type=Path, file_okay=False),
                     help="Folder for the metrics JSON, plots and contact sheet (default: RUN/control)."),
        click.option("--quiet", is_flag=True, help="No progress output."),
        json_option,
    ]
    for option in reversed(options):
        func = option(func)
    return func


def _run(run, task, camera, dataset, method, targets, max_steps, damping, fixed_damping, damping_patience, judge_sigmas,
         min_points, robust_px, max_step, correction, always_correct, tracking, refine_levels, live_check_px,
         live_check_action, final_alignment, image_from_px, overlap_encode, seed, out, quiet,
         as_json, scenarios, controllers):
    from njf_model.control import ControlParams
    from njf_model.control_eval import control, write_pictures

    def progress(scenario, name, summary):
        if not quiet and not as_json:
            click.echo(f"{scenario} {name}: {summary['steps']} steps, final marker error "
                       f"{summary['final_marker_error_mm']:.2f} mm ({summary['stop_reason']})", err=True)

    params = ControlParams(method=method, damping=damping, max_step=max_step, adaptive_damping=not fixed_damping,
                           damping_patience=damping_patience, judge_sigmas=judge_sigmas, min_points=min_points,
                           robust_px=robust_px, correction=correction, gate_correction=not always_correct)
    document, pictures = control(run, task, dataset=dataset, camera=camera, scenarios=scenarios,
                                 controllers=controllers, params=params, max_steps=max_steps, targets=targets,
                                 progress=progress, tracking=tracking, refine_levels=refine_levels,
                                 live_check_px=live_check_px, live_check_action=live_check_action,
                                 final_alignment=final_alignment, image_from_px=image_from_px,
                                 overlap_encode=overlap_encode, seed=seed)
    paths = write_pictures(document, pictures, out or run / "control")
    return document, paths


def _table(document: dict) -> Table:
    table = Table(title=f"{document['task']} on {document['robot']} from {document['camera']} "
                        f"(checkpoint {document['checkpoint_step']})")
    for column in ("scenario", "controller", "final marker mm", "tip mm", "fingertips mm", "joints deg",
                   "command err", "steps", "stop", "ref steps", "rms px (true)", "Hz"):
        table.add_column(column)
    for scenario, entry in document["scenarios"].items():
        for name, r in (("njf", entry), ("broyden", entry.get("baseline"))):
            if not r or "steps" not in r:
                continue
            joints, tips = r["final_joint_error_deg"], r.get("final_fingertip_error_mm")
            table.add_row(scenario, name, f"{r['final_marker_error_mm']:.2f}", f"{r['final_tip_error_mm']:.2f}",
                          "-" if tips is None else f"{tips:.2f}", _joints(joints, r.get("final_joint_errors_deg")),
                          f"{r.get('final_command_error', float('nan')):.3f}", str(r["steps"]), r["stop_reason"],
                          f"{r['reference_steps_done']}/{r['reference_steps']}", _rms(r),
                          "-" if r["loop_hz"] is None else f"{r['loop_hz']:.1f}")
    return table


def _joints(mean: float | None, per_joint: dict | None) -> str:
    """The mean joint error and, in brackets, the worst joint's: one joint far off (a hand turned the other
    way) hides in the mean."""
    if mean is None:
        return "-"
    if not per_joint:
        return f"{mean:.2f}"
    worst = max(per_joint, key=per_joint.get)
    return f"{mean:.2f} ({worst} {per_joint[worst]:.1f})"


def _rms(r: dict) -> str:
    """The loop's own final RMS distance to the targets, and in brackets the true one (sim truth)."""
    seen, true = r.get("final_rms_px"), r.get("final_true_rms_px")
    if seen is None:
        return "-"
    return f"{seen:.2f}" + ("" if true is None else f" ({true:.2f})")


@click.command("control")
@run_argument
@control_options
@click.pass_obj
def control_command(app: AppContext, run: Path, **options) -> None:
    """Run RUN's controller in closed loop on a task in the sim, from one camera."""
    document, paths = _run(run, **options, scenarios=("clean",), controllers=("njf",))
    if options["as_json"]:
        print_json(document)
        return
    app.console.print(_table(document))
    app.console.print("wrote " + ", ".join(str(p) for p in paths.values()))


@click.command("eval-control")
@run_argument
@control_options
@click.option("--scenarios", default="clean,occluded,background", show_default=True,
              help="Comma-separated: clean, occluded (posts between camera and robot), background (another table "
                   "colour), texture (another table texture).")
@click.option("--no-baseline", is_flag=True, help="Skip the Broyden baseline.")
@click.pass_obj
def eval_control(app: AppContext, run: Path, scenarios: str, no_baseline: bool, **options) -> None:
    """Measure RUN's closed-loop control on a task (Extended Data Table 1) beside the Broyden baseline."""
    from njf_model.closed_loop import SCENARIOS

    chosen = tuple(s.strip() for s in scenarios.split(",") if s.strip())
    unknown = [s for s in chosen if s not in SCENARIOS]
    if unknown or not chosen:
        raise click.BadParameter(f"unknown scenario(s) {', '.join(unknown)}; choose from {', '.join(SCENARIOS)}",
                                 param_hint="--scenarios")
    controllers = ("njf",) if no_baseline else ("njf", "broyden")
    document, paths = _run(run, **options, scenarios=chosen, controllers=controllers)
    if options["as_json"]:
        print_json(document)
        return
    app.console.print(_table(document))
    app.console.print("wrote " + ", ".join(str(p) for p in paths.values()))


def register(group: click.Group) -> None:
    group.add_command(control_command)
    group.add_command(eval_control)
