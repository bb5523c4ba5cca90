"""`njf control` and `njf eval-control`: run the closed loop in the sim and measure it like the paper's
Extended Data Table 1, beside the Broyden baseline (docs/control.md).

Per controller and scenario: final marker error (mean over the sim's markers, mm, against the
reference's last frame), the tip's, the fingertips' (markers named fingertip_*; none: null), joint
error (degrees, hinge channels), command error (mean |u - u_ref|, normalised), the marker error at
every reference step when the loop advanced past it, steps taken and why it stopped, and the loop
rate (median latency of tracking, encoding, rendering and solving, and of the whole step, whose
encode runs beside its tracking; Hz of that). Also a plot
of the marker error over the steps (as Fig. 4e) and a contact sheet of the NJF run.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.jsonio import validate
from njf_model.closed_loop import (MASK_PYRAMID_LEVELS, OVERLAP_ENCODE, OracleError, SimWorld, Views, film_size,
                                   lift_reference, load_task, make_reference, model_camera, oracle_reference,
                                   run_loop, tracked_reference)
from njf_model.control import ControlParams
from njf_model.inference import TrainedModel

SCHEMA = "control-metrics.schema.json"
COLOURS = {"njf": (40, 110, 230), "broyden": (60, 160, 60)}  # BGR
DEFAULT_TRACK_SCALE = 2.5  # tracking resolution / the run's, for tasks that do not set their own


def _summary(result, reference, world) -> dict:
    errors = np.linalg.norm(result.final_markers - reference.markers[-1], axis=1) * 1e3
    tip = world.markers.names.index("tip") if "tip" in world.markers.names else -1
    joint_error = np.abs(result.final_joints - reference.joints[-1])[world.hinge]
    hinges = [channel.name for channel, hinge in zip(world.scene.channels, world.hinge) if hinge]
    command_error = np.abs(result.final_command - reference.commands[-1])  # normalised units (Table 1d)
    rate = result.timings_ms.get("total")
    return {"final_marker_error_mm": float(errors.mean()), "final_tip_error_mm": float(errors[tip]),
            "final_joint_error_deg": float(np.degrees(joint_error).mean()) if joint_error.size else None,
            "final_joint_errors_deg": dict(zip(hinges, np.degrees(joint_error).tolist())),
            "final_fingertip_error_mm": float(errors[world.fingertips].mean()) if world.fingertips.size else None,
            "final_command_error": float(command_error.mean()),
            "per_step_marker_error_mm": result.per_step_marker_error_mm,
            "mean_step_marker_error_mm": float(np.mean(result.per_step_marker_error_mm))
            if result.per_step_marker_error_mm else None,
            "steps": result.steps, "reached": result.reached, "stop_reason": result.stop_reason,
            "reference_steps_done": result.reference_steps_done, "reference_steps": len(reference.commands),
            "corrected_steps": result.corrected_steps, "skipped_reference_steps": result.skipped_reference_steps,
            "contradicted_matches": result.contradicted_matches, "image_steps": result.image_steps,
            "latency_ms": result.timings_ms, "loop_hz": 1000.0 / rate if rate else None,
            "distance_to_goal": [{k: t[k] for k in ("step", "reference_step", "rms_px", "marker_error_mm",
                                                    "goal_error_mm", "max_joint_error_deg", "tracking_error_px",
                                                    "true_rms_px") if k in t}
                                 for t in result.trace]} | _tracking_summary(result.trace)


def _tracking_summary(trace: list) -> dict:
    """The tracker against the sim's truth: its median error over the steps, and at the end with the
    true RMS distance still to go (what the loop's own rms_px reads as done)."""
    errors = [t["tracking_error_px"] for t in trace if t.get("tracking_error_px") is not None]
    last = trace[-1] if trace else {}
    return {"tracking_error_px": float(np.median(errors)) if errors else None,
            "final_tracking_error_px": last.get("tracking_error_px"), "final_true_rms_px": last.get("true_rms_px"),
            "final_rms_px": last.get("rms_px")}


def control(run, task_name: str, *, dataset=None, camera=None, scenarios=("clean",), controllers=("njf", "broyden"),
            params: ControlParams = ControlParams(), max_steps: int | None = None, targets: str | None = None,
            track_scale: float | None = None, seed: int = 0, threads: int = 1, progress=None,
            tracking: str = "lk", oracle_error: OracleError | None = None,
            max_advance: int | None = None, live_check_px: float | None = None,
            live_check_action: str | None = None, final_alignment: str | None = None,
            image_from_px: float | None = None,
            refine_levels: int | None = None,
            overlap_encode: bool = OVERLAP_ENCODE) -> tuple[dict, dict]:
    """Run the task's closed loop per scenario and controller; (metrics document, pictures' data).
    ``tracking="oracle"`` gives both controllers the sim's true point positions instead of the
    tracker's (njf_model.closed_loop.run_loop): the controller measured apart from the tracker;
    ``oracle_error`` corrupts those positions (closed_loop.OracleError) to measure what it tolerates.
    ``track_scale`` (tracking resolution / the run's) overrides the task's, whose default is 2.5;
    ``max_advance``, ``live_check_px``, ``live_check_action``, ``final_alignment`` and ``image_from_px`` override the task's
    (closed_loop.Task).
    ``refine_levels``: the scales of the tracker's weighted refinement (closed_loop.locate; default
    the task's, else closed_loop.MASK_PYRAMID_LEVELS). ``overlap_encode``: NJF encodes each frame on a second thread
    while its points are tracked (closed_loop.run_loop; the same commands, a shorter step)."""
    if refine_levels is not None and refine_levels < 1:
        raise NjfError(f"refine_levels {refine_levels} must be at least 1 (1: the tracking resolution only)")
    if "njf" not in controllers:  # the metrics document is the NJF loop's, with the baseline beside it
        raise NjfError(f"controllers {tuple(controllers)!r} must include 'njf': the baseline is reported beside it")
    torch.set_num_threads(threads)  # one: on a busy 2-core machine two threads are 3-6x slower (docs/control.md)
    model = TrainedModel.load(run)
    dataset_root = Path(dataset or model.meta["dataset"])
    manifest = Dataset.open(dataset_root).manifest
    task = load_task(task_name, manifest.robot.name)
    # the task's own setting wherever the call passes None (max_steps and targets: wherever it passes nothing)
    overrides = dict(max_advance=max_advance, live_check_px=live_check_px, live_check_action=live_check_action,
                     final_alignment=final_alignment, image_from_px=image_from_px, refine_levels=refine_levels)
    task = replace(task, **({"max_steps": max_steps} if max_steps else {}), **({"targets": targets} if targets else {}),
                   **{name: value for name, value in overrides.items() if value is not None})
    refine_levels = task.refine_levels or MASK_PYRAMID_LEVELS
    capture = manifest.cameras[0]
    camera = camera or task.camera
    size = tuple(model.resolution)
    track_scale = track_scale or task.track_scale or DEFAULT_TRACK_SCALE
    views = Views.at_scale(size, track_scale, model.input_resolution)
    document = {"run": str(run), "checkpoint_step": model.step, "dataset": str(dataset_root), "task": task.name,
                "robot": manifest.robot.name, "camera": camera, "targets": task.targets, "resolution": list(size),
                "track_resolution": list(views.track_size), "tracking": tracking,
                "refine_levels": refine_levels, "overlap_encode": overlap_encode, "seed": seed,
                "params": params.to_json(),
                **({"oracle_error": oracle_error.to_json()} if oracle_error is not None else {}),
                "thresholds_px": {"advance": task.advance_px, "final": task.final_px}, "max_steps": task.max_steps,
                "max_advance": task.max_advance, "advance_after": task.advance_after,
                "final_patience": task.final_patience, "live_check_px": task.live_check_px,
                "live_check_action": task.live_check_action, "final_alignment": task.final_alignment,
                "image_from_px": task.image_from_px, "robot_options": list(task.robot_options), "reference_robot_options": list(task.reference_robot_options),
                "scenarios": {}}
    pictures = {}
    rig = (manifest.robot.name, camera, len(manifest.cameras), capture.width, capture.height)
    # tracking finer than the capture: the sim's control camera films with more pixels, as a real one may
    film = film_size(views.track_size, (capture.width, capture.height))
    document["film_resolution"] = list(film or (capture.width, capture.height))
    # The reference is filmed once, in a clean scene with the nominal robot (the task's
    # reference_robot_options); each loop runs with its scenario and the task's robot options.
    filmed = SimWorld.for_task(task, *rig, "clean", seed, reference=True, film_size=film)
    try:
        K, pose = model_camera(filmed, model, dataset_root)  # the rig does not depend on options or scenario
        if tracking == "oracle":
            reference = oracle_reference(make_reference(filmed, task, views, seed=seed, truth=True), filmed, views)
        else:
            reference = tracked_reference(filmed, task, views, model, K, pose, seed=seed, masks=tracking == "lk")
        if task.targets == "3d" and reference.world_points is None:  # keep_robot_points has lifted its points
            lift_reference(reference, model, K, pose)
    finally:
        filmed.close()
    for scenario in scenarios:
        world = SimWorld.for_task(task, *rig, scenario, seed, film_size=film)
        try:
            runs, results = {}, {}
            for name in controllers:
                started = time.perf_counter()
                results[name] = run_loop(world, reference, task, views, name, model=model, K=K,
                                         world_from_camera=pose, params=params, seed=seed, tracking=tracking,
                                         oracle_error=oracle_error, refine_levels=refine_levels,
                                         overlap_encode=overlap_encode)
                runs[name] = _summary(results[name], reference, world) | {"points": len(reference.tracks),
                                                                          "wall_s": time.perf_counter() - started}
                if progress:
                    progress(scenario, name, runs[name])
        finally:
            world.close()
        entry = dict(runs.get("njf", {}))
        if "broyden" in runs:
            entry["baseline"] = runs["broyden"]
        document["scenarios"][scenario] = entry
        pictures[scenario] = results
    clean = document["scenarios"].get("clean") or next(iter(document["scenarios"].values()))
    for key in ("final_marker_error_mm", "loop_hz", "steps", "baseline"):
        if key in clean:
            document[key] = clean[key]
    validate(document, SCHEMA, "the control metrics")
    return document, pictures


def plot_distance(results: dict, path: Path, title: str, width: int = 640, height: int = 360) -> None:
    """Marker error (mm) to the current reference step over control steps, one line per controller."""
    image = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 30, 40
    series = {n: [(t["step"], t["marker_error_mm"]) for t in r.trace] for n, r in results.items()}
    xs = max(max(s for s, _ in v) for v in series.values()) or 1
    ys = max(max(e for _, e in v) for v in series.values()) or 1
    to_px = lambda s, e: (int(left + s / xs * (width - left - right)),  # noqa: E731
                          int(height - bottom - e / ys * (height - top - bottom)))
    cv2.rectangle(image, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    for fraction in (0, 0.5, 1):
        cv2.putText(image, f"{fraction * ys:.0f}", (5, to_px(0, fraction * ys)[1] + 4), 0, 0.4, (0, 0, 0))
        cv2.putText(image, f"{fraction * xs:.0f}", (to_px(fraction * xs, 0)[0] - 8, height - bottom + 16), 0, 0.4,
                    (0, 0, 0))
    for index, (name, values) in enumerate(series.items()):
        colour = COLOURS.get(name, (0, 0, 0))
        cv2.polylines(image, [np.array([to_px(s, e) for s, e in values], np.int32)], False, colour, 2)
        cv2.putText(image, name, (width - 120, top + 18 + 16 * index), 0, 0.5, colour, 2)
    cv2.putText(image, title, (left, 20), 0, 0.5, (0, 0, 0), 1)
    cv2.putText(image, "control step", (width // 2 - 40, height - 8), 0, 0.45, (0, 0, 0))
    cv2.putText(image, "mm", (10, top - 8), 0, 0.45, (0, 0, 0))
    cv2.imwrite(str(path), image)


def contact_sheet(result, path: Path, columns: int = 4) -> None:
    """The control camera at evenly spaced steps: live points (green) and their targets (red)."""
    images = []
    for step, gray, points, targets in result.snapshots:  # positions in the frame's pixels
        tile = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
        for p, q in zip(points, targets):
            cv2.circle(tile, tuple(int(round(v)) for v in q), 1, (0, 0, 255), -1)
            cv2.circle(tile, tuple(int(round(v)) for v in p), 1, (0, 200, 0), -1)
        cv2.putText(tile, f"step {step}", (3, 12), 0, 0.4, (255, 255, 255), 1)
        images.append(tile)
    if not images:
        return
    while len(images) % columns:
        images.append(np.zeros_like(images[0]))
    cv2.imwrite(str(path), np.vstack([np.hstack(images[i:i + columns]) for i in range(0, len(images), columns)]))


def write_pictures(document: dict, pictures: dict, out: Path) -> dict:
    """The metrics JSON, one distance-to-goal plot per scenario and the NJF clean run's contact sheet."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"metrics": out / f"control-{document['task']}.json"}
    for scenario, results in pictures.items():
        paths[f"plot_{scenario}"] = out / f"control-{document['task']}-{scenario}.png"
        plot_distance(results, paths[f"plot_{scenario}"], f"{document['task']} ({scenario}): marker error to target")
        if "njf" in results and results["njf"].snapshots:
            paths[f"sheet_{scenario}"] = out / f"control-{document['task']}-{scenario}-sheet.png"
            contact_sheet(results["njf"], paths[f"sheet_{scenario}"])
    tmp = paths["metrics"].with_suffix(".json.tmp")
    tmp.write_text(json.dumps(document, indent=2))
    tmp.replace(paths["metrics"])
    return paths
