"""`njf demo`: the whole pipeline on a bundled sim robot, ending in a report a person can read.

The demo folder::

    DIR/dataset/         the dataset (every data stage through the stage runner)
    DIR/run/             the training run (checkpoints; an interrupted run is resumed)
    DIR/eval/            calibration.json, motion.json (vs the sim's truth), depth-flow/metrics.json
    DIR/visualize/       the Jacobian, motion and depth pictures of one held-out sample
    DIR/control/         eval-control's metrics and plots, one set per task
    DIR/demo.json        what each step did: seconds, computed or reused, its key and command
    DIR/report.html      the report (njf_model/report.py)

Each step calls the library function its `njf` command calls, with the plan's settings, so
every number in the report can be reproduced by the command shown beside it. The data stages
resume through the runner; training resumes from the run's latest checkpoint (with a time
budget, it trains in slices: `train(..., until=)` and resume, which are exact); the model-side
steps (evaluation, pictures, control) are recorded in demo.json with a key of their options
and the checkpoint they used, and are skipped when that key and their outputs are still there.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from njf_data.dataset import SHARDS_DIR, Dataset
from njf_data.errors import NjfError
from njf_data.jsonio import sha256_json, write_json_atomic
from njf_data.progress import NullProgress, Progress

TASKS_DIR = Path(__file__).parent / "tasks"
RECORD_FILE = "demo.json"
DESCRIPTIONS = {"data-stages": "capture, calibrate, extract-flow, segment, track, shard (through the stage runner)"}
SIM_DRIVER = "njf_data.sim.driver:SimDriver"


@dataclass(frozen=True)
class DemoPlan:
    """Every size the demo chooses; `demo_plan` gives the two bundled presets."""

    robot: str
    cameras: int
    episodes: int
    steps: int
    calibration_views: int
    width: int = 640
    height: int = 480
    test_fraction: float = 0.2
    resolution: tuple[int, int] = (128, 96)
    train_steps: int | None = None  # None: the training default (njf_model/config.py)
    train_budget_s: float | None = None  # stop training after this many seconds (at a checkpoint); None: never
    train_settings: tuple[str, ...] = ()  # extra `--set KEY=VALUE` for train
    eval_samples: int = 3
    tasks: tuple[str, ...] = ()
    control_scenarios: tuple[str, ...] = ("clean", "occluded", "background")
    control_max_steps: int | None = None  # None: the task's own limit
    workers: int = 2

    def to_json(self) -> dict:
        return asdict(self)


def robot_tasks(robot: str) -> tuple[str, ...]:
    """The names of the bundled control tasks for ``robot``, sorted."""
    names = []
    for path in sorted(TASKS_DIR.glob("*.json")):
        task = json.loads(path.read_text())
        if task.get("robot") == robot:
            names.append(task["name"])
    return tuple(names)


def demo_plan(robot: str | None = None, quick: bool = False) -> DemoPlan:
    """The demo's sizes: ``quick`` fits 10 minutes on two cores, the default 90 (docs/demo.md)."""
    if quick:
        # The finger learns in minutes; the board needs 640x480 to be detected (320x240 fails), and four
        # cameras make a rig worth a picture while flow and evaluation stay cheap.
        robot = robot or "finger"
        return DemoPlan(robot=robot, cameras=4, episodes=3, steps=8, calibration_views=8, test_fraction=0.34,
                        train_steps=400, train_budget_s=210, eval_samples=1, tasks=robot_tasks(robot)[:1],
                        control_scenarios=("clean", "occluded") if robot == "finger" else ("clean",),
                        control_max_steps=None if robot == "finger" else 60)
    robot = robot or "poppy-arm"
    # Issue 7's benchmark size: 12 cameras, 400 captured steps, the training defaults; two control
    # scenarios per task keep the whole under 90 minutes (docs/demo.md has the estimate).
    return DemoPlan(robot=robot, cameras=12, episodes=20, steps=20, calibration_views=10, tasks=robot_tasks(robot),
                    control_scenarios=("clean", "occluded"))


def step_commands(plan: DemoPlan, out: Path) -> dict[str, str]:
    """The `njf` command line that reproduces each step of the demo (shown in the report)."""
    data, run, w = out / "dataset", out / "run", f"--workers {plan.workers}"
    train_sets = "".join(f" --set {s}" for s in plan.train_settings)
    steps = f" --steps {plan.train_steps}" if plan.train_steps else ""
    commands = {
        "capture": f"njf capture sim {data} --robot {plan.robot} --cameras {plan.cameras} --width {plan.width} "
                   f"--height {plan.height} --episodes {plan.episodes} --steps {plan.steps} "
                   f"--calibration-views {plan.calibration_views} {w}",
        "calibrate": f"njf calibrate {data} {w}",
        "eval-calibration": f"njf eval-calibration {data} --json",
        "extract-flow": f"njf extract-flow {data} {w}",
        "segment": f"njf segment {data} {w}",
        "track": f"njf track {data} {w}",
        "eval-motion": f"njf eval-motion {data} --json",
        "shard": f"njf shard {data} --resolution {plan.resolution[0]}x{plan.resolution[1]} "
                 f"--test-fraction {plan.test_fraction} {w}",
        "train": f"njf train {data} --out {run}{steps}{train_sets}",
        "eval-depth-flow": f"njf eval-depth-flow {run} --views input --max-samples {plan.eval_samples} "
                           f"--out {out / 'eval' / 'depth-flow'} --json",
        "visualize": f"njf visualize {run} --sample SAMPLE --out {out / 'visualize'}",
    }
    scenarios = ",".join(plan.control_scenarios)
    limit = f" --max-steps {plan.control_max_steps}" if plan.control_max_steps else ""
    for task in plan.tasks:
        commands[f"control-{task}"] = (f"njf eval-control {run} --task {task} --scenarios {scenarios}{limit} "
                                       f"--out {out / 'control'} --json")
    return commands


def _settings(plan: dict) -> dict:
    """What decides a demo's outputs, as JSON would hold it (the worker count does not)."""
    return json.loads(json.dumps({k: v for k, v in plan.items() if k != "workers"}))


@dataclass
class DemoRecord:
    """demo.json: the plan and, per step, its key, seconds and whether it computed anything."""

    path: Path
    plan: dict
    steps: dict[str, dict] = field(default_factory=dict)

    @classmethod
    def open(cls, out: Path, plan: DemoPlan) -> DemoRecord:
        path = out / RECORD_FILE
        if path.is_file():
            try:
                stored = json.loads(path.read_text())
            except ValueError:
                raise NjfError(f"{path} is not valid JSON; delete it (the demo then re-checks every step)") from None
            if _settings(stored.get("plan", {})) != _settings(plan.to_json()):
                raise NjfError(f"{out} holds a demo made with other settings ({stored.get('plan', {}).get('robot')}, "
                               "other sizes); choose another --out, or delete the folder to start afresh")
            return cls(path, plan.to_json(), stored.get("steps", {}))
        return cls(path, plan.to_json())

    def done(self, name: str, key: str, outputs: list[str]) -> bool:
        entry = self.steps.get(name)
        return bool(entry and entry.get("key") == key and all(Path(p).exists() for p in outputs))

    def commit(self, name: str, **entry) -> None:
        self.steps[name] = entry
        write_json_atomic(self.path, {"plan": self.plan, "steps": self.steps})


class DemoLog:
    """Where the demo reports: a line per step, a progress bar per data stage and for training."""

    def __init__(self, line: Callable[[str], None] = lambda _: None,
                 stage_progress: Callable[[], Progress] = NullProgress, train_progress=None):
        self.line, self.stage_progress, self.train_progress = line, stage_progress, train_progress


def _checkpoint_key(run: Path) -> dict:
    from njf_model.train import latest_checkpoint

    checkpoint = latest_checkpoint(run)
    if checkpoint is None:
        raise NjfError(f"{run} has no checkpoint; the train step did not finish")
    return {"file": checkpoint.name, "bytes": checkpoint.stat().st_size}


def _data_stages(plan: DemoPlan, data: Path, log: DemoLog, command_line: str) -> list[tuple[str, object]]:
    """Run the runner's stages in order; return (name, RunResult) for each."""
    from njf_data.calibration.stage import run_calibration
    from njf_data.capture.stage import run_capture
    from njf_data.masks.stage import run_segment, segment_params
    from njf_data.motion.flow import DEFAULT_METHOD, flow_params
    from njf_data.motion.stages import run_extract_flow
    from njf_data.motion.track_stage import run_track, track_params
    from njf_data.shards.stage import SHARD, SHARD_INDEX
    from njf_data.sim.driver import sim_driver_options
    from njf_data.stages import run_stage

    results = []
    options = sim_driver_options(plan.robot, None, cameras=plan.cameras, width=plan.width, height=plan.height,
                                 depth_noise=True, jacobian_every=1)
    params = {"driver": SIM_DRIVER, "driver_options": options, "episodes": plan.episodes, "steps": plan.steps,
              "seed": 0, "calibration_views": plan.calibration_views, "delta_fraction": 0.1}
    dataset, result = run_capture(data, params, command_line=command_line, workers=plan.workers,
                                  progress=log.stage_progress())
    results.append(("capture", result))
    detected, solved, _ = run_calibration(dataset, workers=plan.workers, progress=log.stage_progress())
    results += [("detect-board", detected), ("calibrate", solved)]
    results.append(("extract-flow", run_extract_flow(dataset, flow_params(DEFAULT_METHOD), workers=plan.workers,
                                                     progress=log.stage_progress())))
    results.append(("segment", run_segment(dataset, segment_params(), workers=plan.workers,
                                           progress=log.stage_progress())))
    results.append(("track", run_track(dataset, track_params(), workers=plan.workers, progress=log.stage_progress())))
    shard_params = {"resolution": list(plan.resolution), "input_scale": 1.0, "test_fraction": plan.test_fraction,
                    "split_seed": 0, "shard_size_mb": 256.0, "camera_source": "calibration",
                    "flow_source": "extract-flow", "mask_source": "segment"}
    progress = log.stage_progress()
    results.append(("shard", run_stage(dataset, SHARD, shard_params, workers=plan.workers, progress=progress)))
    results.append(("shard-index", run_stage(dataset, SHARD_INDEX, {}, progress=progress)))
    return results


TRAIN_SLICE_STEPS = 50  # with a time budget, train at most this many steps at a time, then check the clock
FIRST_SLICE_STEPS = 10  # the first slice measures the step time


def _train(plan: DemoPlan, data: Path, run: Path, log: DemoLog) -> dict:
    """Train, or resume the run's checkpoint, up to the plan's steps or its time budget."""
    from njf_model.config import load_config
    from njf_model.train import latest_checkpoint, train

    config = load_config(None, list(plan.train_settings) + ([f"steps={plan.train_steps}"] if plan.train_steps else []))
    step = 0
    if latest_checkpoint(run) is not None:
        stored = json.loads((run / "config.json").read_text())
        if stored.get("steps") != config.steps:
            raise NjfError(f"{run} holds a run of {stored.get('steps')} steps, the demo wants {config.steps}; "
                           "choose another --out")
        step = json.loads((run / "checkpoints" / "latest.json").read_text())["step"]
    if plan.train_budget_s is None:
        if step < config.steps:
            train(data, run, config, resume=step > 0, progress=log.train_progress)
        return {"steps": config.steps}
    # The schedule is the configured one; a budget that ends first stops with the rate not yet decayed.
    started, seconds_per_step = time.perf_counter(), None
    while step < config.steps:  # at least one slice, so there is always a checkpoint to evaluate
        left = plan.train_budget_s - (time.perf_counter() - started)
        # Aim each slice at the end of the budget from the measured step time (the first is short, to measure it).
        size = FIRST_SLICE_STEPS if seconds_per_step is None else int(left / seconds_per_step)
        until = min(step + max(1, min(size, TRAIN_SLICE_STEPS)), config.steps)
        t0 = time.perf_counter()
        train(data, run, config, resume=step > 0, until=until, progress=log.train_progress)
        seconds_per_step, step = (time.perf_counter() - t0) / (until - step), until
        if time.perf_counter() - started + seconds_per_step >= plan.train_budget_s:
            break
    if step < config.steps:
        log.line(f"train: stopped at step {step} of {config.steps}: the {plan.train_budget_s:.0f}s budget is spent")
    return {"steps": step, "stopped_by_budget": step < config.steps}


def _test_sample(data: Path) -> tuple[str, int]:
    """The first held-out sample (episode, step): what the pictures show."""
    from njf_data.shards import ShardIndex

    index = ShardIndex.open(Dataset.open(data).path(SHARDS_DIR)).index
    test = set(index["split"]["test"]) or set(index["split"]["train"])
    sample = next(s for s in index["samples"] if s["episode"] in test)
    return sample["episode"], int(sample["step"])


def _write_json(path: Path, document: dict) -> dict:
    write_json_atomic(path, document)
    return {}


def _stage_key(dataset: Dataset, name: str) -> str | None:
    from njf_data.stages import read_record

    record = read_record(dataset, name)
    return record.key if record else None


def run_demo(out: Path | str, plan: DemoPlan, *, log: DemoLog | None = None, command_line: str = "") -> dict:
    """Run every step of ``plan`` into ``out`` (resuming what is there), write the report; a summary."""
    from njf_data.calibration.evaluate import evaluate_calibration
    from njf_data.motion.evaluate import evaluate_motion
    from njf_model.control_eval import control, write_pictures
    from njf_model.evaluate import EvalOptions, evaluate
    from njf_model.evaluate_report import write_report
    from njf_model.report import write_demo_report
    from njf_model.visualize import visualize

    log = log or DemoLog()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data, run, evals, pictures = out / "dataset", out / "run", out / "eval", out / "visualize"
    record = DemoRecord.open(out, plan)
    commands = step_commands(plan, out)
    started = time.perf_counter()

    def step(name: str, compute: Callable[[], dict], key: object = None, outputs: tuple[Path, ...] = (),
             optional: bool = False) -> None:
        """Run one step, or reuse it when its key and outputs are unchanged; record it in demo.json.

        An ``optional`` step (pictures) that fails is recorded with its error and the demo goes on:
        the report shows what it made and says what went wrong."""
        key_hash = sha256_json({"step": name, "key": key})
        if key is not None and record.done(name, key_hash, [str(p) for p in outputs]):
            log.line(f"{name}: unchanged since the last run, reused")
            record.steps[name]["computed"] = False
            return
        log.line(f"{name}: {commands.get(name, DESCRIPTIONS.get(name, 'running'))}")
        t0 = time.perf_counter()
        try:
            extra = compute() or {}
        except NjfError as e:
            if not optional:
                raise
            log.line(f"{name}: FAILED: {e}")
            extra = {"error": str(e)}
        seconds = time.perf_counter() - t0
        if extra.get("computed") is False and name in record.steps:  # nothing redone: keep the times it took
            record.steps[name]["computed"] = False
            log.line(f"{name}: unchanged, reused ({seconds:.1f}s to check)")
            return
        record.commit(name, key=key_hash, seconds=round(seconds, 2), computed=extra.pop("computed", True),
                      command=commands.get(name, ""), outputs=[str(p) for p in outputs], **extra)
        log.line(f"{name}: done in {seconds:.1f}s")

    def data_stages() -> dict:
        results = _data_stages(plan, data, log, command_line)
        return {"computed": any(r.computed for _, r in results),
                "stages": {n: {"computed": r.computed, "skipped": r.skipped, "seconds": round(r.seconds, 2)}
                           for n, r in results}}

    def depth_flow() -> dict:
        write_report(evaluate(run, data, EvalOptions(split="test", views="input", max_samples=plan.eval_samples)),
                     evals / "depth-flow")
        return {}

    def control_task(task: str) -> dict:
        def line(scenario, name, summary):
            log.line(f"  {task} {scenario} {name}: {summary['steps']} steps, final marker error "
                     f"{summary['final_marker_error_mm']:.2f} mm ({summary['stop_reason']})")

        document, shown = control(run, task, dataset=data, scenarios=plan.control_scenarios,
                                  controllers=("njf", "broyden"), max_steps=plan.control_max_steps, progress=line)
        write_pictures(document, shown, out / "control")
        return {}

    step("data-stages", data_stages)  # always entered: the runner itself skips committed units
    dataset = Dataset.open(data)
    shard_key = _stage_key(dataset, "shard-index")
    step("eval-calibration", lambda: _write_json(evals / "calibration.json", evaluate_calibration(dataset)),
         key=_stage_key(dataset, "calibrate"), outputs=(evals / "calibration.json",))
    step("eval-motion", lambda: _write_json(evals / "motion.json", evaluate_motion(data)),
         key=[_stage_key(dataset, s) for s in ("extract-flow", "segment", "track")], outputs=(evals / "motion.json",))
    step("train", lambda: _train(plan, data, run, log), key={"steps": plan.train_steps, "budget": plan.train_budget_s,
                                                              "settings": plan.train_settings, "shards": shard_key},
         outputs=(run / "checkpoints" / "latest.json",))
    if record.steps["train"].get("stopped_by_budget"):  # the same weights: resumed slices are exact
        commands["train"] += f" --until {record.steps['train']['steps']}"
        record.steps["train"]["command"] = commands["train"]
    checkpoint = _checkpoint_key(run)
    step("eval-depth-flow", depth_flow, key={"checkpoint": checkpoint, "samples": plan.eval_samples},
         outputs=(evals / "depth-flow" / "metrics.json",))
    episode, sample_step = _test_sample(data)
    commands["visualize"] = commands["visualize"].replace("SAMPLE", f"{episode}:{sample_step}")
    step("visualize", lambda: visualize(run, episode, sample_step, None, data, pictures) and {},
         key={"checkpoint": checkpoint, "sample": [episode, sample_step]}, outputs=(pictures / "jacobian.png",),
         optional=True)
    for task in plan.tasks:
        step(f"control-{task}", lambda task=task: control_task(task),
             key={"checkpoint": checkpoint, "scenarios": plan.control_scenarios, "max_steps": plan.control_max_steps},
             outputs=(out / "control" / f"control-{task}.json",))
    report = write_demo_report(out, plan, commands, record.steps)
    seconds = round(time.perf_counter() - started, 2)
    log.line(f"report: {report} (demo took {seconds:.0f}s)")
    return {"out": str(out), "report": str(report), "seconds": seconds, "steps": record.steps}
