"""The demo's report: one self-contained HTML page (images inline as PNG data), no script, no server.

Sections, each read from the files the demo's steps wrote (a missing file is said, not hidden):
the steps and their times; calibration per camera beside the sim's truth, with a rig picture;
motion quality (flow, tracks, masks); depth and flow of the trained model on held-out data; the
Jacobian pictures; closed-loop control beside the Broyden baseline. Every table names the
command that reproduces its numbers, and every number with a target in the issues is shown
beside it, marked met or not met. Targets were set for poppy-arm at the benchmark's size, so a
quick run on the finger is only indicative; the page says so.
"""

from __future__ import annotations

import base64
import html
import json
import platform
import re
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

from njf_model.rig_picture import draw_rig

REPORT_FILE = "report.html"

# (target value, "max" if the measure must not exceed it / "min" if it must reach it, where it was set)
TARGETS = {
    "rms_px": (0.3, "max", "issue 4"), "center_mm": (1.0, "max", "issue 4"), "rotation_deg": (0.1, "max", "issue 4"),
    "flow_epe_robot_px": (1.0, "max", "issue 5"), "track_position_accuracy": (0.85, "min", "issue 5"),
    "mask_iou": (0.90, "min", "issue 5"), "depth_robot_mm": (5.0, "max", "issue 7"),
    "flow_robot_px": (0.5, "max", "issue 7"), "rays_per_s": (5000.0, "min", "issue 7"),
    "control_mm": (3.0, "max", "issue 9"), "loop_hz": (30.0, "min", "issue 9"),
}

STYLE = """
body { font-family: system-ui, sans-serif; margin: 24px auto; max-width: 1100px; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { border-bottom: 2px solid #ddd; padding-bottom: 4px; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 8px 0 4px; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; } th { background: #f2f2f2; }
td.num { text-align: right; white-space: nowrap; }
code { background: #f4f4f4; padding: 1px 4px; font-size: 0.85em; word-break: break-all; }
.cmd { color: #555; font-size: 0.85em; margin: 2px 0 12px; } .met { color: #1a7f37; font-weight: 600; }
.missed { color: #c62828; font-weight: 600; } .note { color: #555; font-size: 0.9em; }
img { max-width: 100%; border: 1px solid #ddd; margin: 6px 0; } .missing { color: #c62828; }
"""


def _e(value: object) -> str:
    return html.escape(str(value))


def _fmt(value: float | None, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _verdict(value: float | None, target: str, digits: int = 3) -> str:
    """The measured value with its target and whether it is met, as table cells' HTML."""
    bound, sense, source = TARGETS[target]
    goal = f'</td><td class="num">{"≤" if sense == "max" else "≥"} {bound:g} ({source})</td><td class="num">'
    if value is None:
        return f"–{goal}–"
    met = value <= bound if sense == "max" else value >= bound
    mark = '<span class="met">met</span>' if met else '<span class="missed">not met</span>'
    return f"{value:.{digits}f}{goal}{mark}"


NUMBER = re.compile(r"^(–|[-+]?\d[\d,.]*( ± [\d.]+)?)(</td>|$)")


def _align(value: object) -> str:
    """Numbers (and the measured cell of a target row) right-aligned; words and commands left."""
    return ' class="num"' if NUMBER.match(str(value)) else ""


def _table(header: list[str], rows: list[list[str]], raw: bool = False) -> str:
    """An HTML table; cells are escaped unless ``raw`` (cells already HTML)."""
    cell = (lambda v: str(v)) if raw else _e
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td{_align(v)}>{cell(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _command(text: str) -> str:
    return f'<p class="cmd">reproduce: <code>{_e(text)}</code></p>'


def _image(path: Path, alt: str) -> str:
    """The PNG inline as data, so the page stands alone; a visible note when it is missing."""
    if not path.is_file():
        return f'<p class="missing">missing picture: {_e(path)}</p>'
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(path.read_bytes()).decode()}">'


def _png(picture: np.ndarray, alt: str) -> str:
    ok, data = cv2.imencode(".png", picture)
    if not ok:
        return f'<p class="missing">could not encode the picture: {_e(alt)}</p>'
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{base64.b64encode(data.tobytes()).decode()}">'


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _missing(what: str, path: Path) -> str:
    return f'<p class="missing">{_e(what)}: not available ({_e(path)} was not written; the step did not run)</p>'


STAGE_COMMANDS = {"detect-board": "calibrate", "shard-index": "shard"}  # runner stages run by another's command


def steps_section(steps: dict[str, dict], commands: dict[str, str]) -> str:
    rows = []
    for name, entry in steps.items():
        state = "computed" if entry.get("computed", True) else "reused (unchanged)"
        if entry.get("error"):
            state = f"failed: {entry['error']}"
        if entry.get("stopped_by_budget"):
            state += f"; stopped by its time budget at step {entry['steps']}"
        if name == "data-stages":  # one row per runner stage, with its units computed and reused
            for stage, result in entry.get("stages", {}).items():
                units = f"{result['computed']} units computed, {result['skipped']} reused"
                rows.append([stage, _fmt(result["seconds"], 1), units if entry.get("computed", True) else
                             f"reused (unchanged; when made: {units})",
                             commands.get(STAGE_COMMANDS.get(stage, stage), "")])
            continue
        rows.append([name, _fmt(entry.get("seconds"), 1), state, entry.get("command", "")])
    total = sum(e.get("seconds", 0) for e in steps.values())
    now = sum(e.get("seconds", 0) for e in steps.values() if e.get("computed", True))
    return ("<h2>Steps</h2>" + _table(["step", "seconds (when made)", "this run", "command"], rows)
            + f'<p class="note">All steps took {total:.0f} s when they were made; {now:.0f} s of them were '
              "computed in this run, the rest reused. Data stages go through the stage runner (cached, resumable); "
              "training resumes from its latest checkpoint.</p>")


def calibration_section(out: Path, commands: dict) -> str:
    cameras = _read(out / "dataset" / "calibration" / "cameras.json")
    truth = _read(out / "eval" / "calibration.json")
    parts = ["<h2>Calibration</h2>"]
    if cameras is None:
        return parts[0] + _missing("calibration", out / "dataset" / "calibration" / "cameras.json")
    errors = {c["id"]: c for c in (truth or {}).get("cameras", [])}
    rows = []
    for c in cameras["cameras"]:
        e, t = c["reprojection_error_px"], errors.get(c["id"], {})
        rows.append([c["id"], c["views_used"], c["corners_used"], c["outliers_rejected"], _fmt(e["rms"]),
                     _fmt(e["median"]), _fmt(e["p90"]), _fmt(e["max"]), _fmt(t.get("center_error_mm")),
                     _fmt(t.get("rotation_error_deg"), 4)])
    parts.append(_table(["camera", "views", "corners", "outliers", "RMS px", "median px", "p90 px", "max px",
                         "centre error mm", "rotation error deg"], rows))
    parts.append(_command(commands["calibrate"]) + _command(commands["eval-calibration"]) if truth else
                 _command(commands["calibrate"]))
    summary = [["worst camera RMS reprojection (px)", _verdict(cameras["summary"]["rms_reprojection_px"], "rms_px")]]
    if truth:
        summary += [["median camera centre error (mm)", _verdict(truth["median_center_error_mm"], "center_mm")],
                    ["median rotation error (deg)", _verdict(truth["median_rotation_error_deg"], "rotation_deg", 4)]]
    parts.append(_table(["measure", "measured", "target", ""], summary, raw=True))
    for missing in cameras.get("missing_cameras", []):
        parts.append(f'<p class="missing">camera {_e(missing["id"])} left out: {_e(missing["reason"])}</p>')
    parts.append(_png(draw_rig(cameras["cameras"]), "the calibrated rig"))
    return "".join(parts)


MOTION_COLUMNS = [("flow EPE robot px", "flow_epe_robot_px", 3), ("flow EPE all px", "flow_epe_all_px", 4),
                  ("flow > 3 px robot", "flow_outlier_rate_robot", 3),
                  ("track position acc.", "track_position_accuracy", 3),
                  ("occlusion acc.", "track_occlusion_accuracy", 3), ("average Jaccard", "track_average_jaccard", 3),
                  ("mask IoU", "mask_iou", 3)]


def motion_section(out: Path, commands: dict) -> str:
    report = _read(out / "eval" / "motion.json")
    if report is None:
        return "<h2>Motion: flow, tracks, masks</h2>" + _missing("motion quality", out / "eval" / "motion.json")
    oracle = " <strong>(oracle: ground-truth flow)</strong>" if report.get("flow_oracle") else ""
    headline = [[label, _verdict(report.get(key), key)] for label, key in
                (("flow EPE, robot pixels (px)", "flow_epe_robot_px"),
                 ("track position accuracy", "track_position_accuracy"), ("mask IoU", "mask_iou"))]
    rows = [[name] + [_fmt(r.get(key), digits) for _, key, digits in MOTION_COLUMNS]
            for name, r in list(report["per_camera"].items()) + [("all", report)]]
    return (f"<h2>Motion: flow, tracks, masks</h2><p>Flow method {_e(report['flow_method'])}{oracle}, against the "
            "sim's ground truth.</p>" + _table(["measure", "measured", "target", ""], headline, raw=True)
            + _table(["camera"] + [c for c, _, _ in MOTION_COLUMNS], rows)
            + _command(f"{commands['extract-flow']}; {commands['segment']}; {commands['track']}")
            + _command(commands["eval-motion"]))


def training_section(out: Path, commands: dict) -> str:
    lines = []
    try:
        lines = [json.loads(line) for line in (out / "run" / "metrics.jsonl").read_text().splitlines() if line]
    except (OSError, ValueError):
        pass
    if not lines:
        return "<h2>Training</h2>" + _missing("training metrics", out / "run" / "metrics.jsonl")
    rates = [r["rays_per_s"] for r in lines[1:]] or [lines[0]["rays_per_s"]]
    last = lines[-1]
    rows = [["steps", str(last["step"]), "", ""], ["final loss (rgb / depth / flow)",
            f"{last['total']:.4f} ({last['rgb']:.4f} / {last['depth']:.4f} / {last['flow']:.3f})", "", ""],
            ["median training rays/s", _verdict(float(np.median(rates)), "rays_per_s", 0)]]
    return ("<h2>Training</h2>" + _table(["measure", "value", "target", ""], rows, raw=True)
            + _png(loss_curve(lines), "training loss") + _command(commands["train"]))


def loss_curve(lines: list[dict], width: int = 640, height: int = 240) -> np.ndarray:
    """The total training loss over steps (log scale), BGR."""
    picture = np.full((height, width, 3), 255, np.uint8)
    steps = np.array([r["step"] for r in lines], float)
    loss = np.log10(np.maximum([r["total"] for r in lines], 1e-6))
    left, right, top, bottom = 60, 20, 24, 30
    low, high = loss.min(), max(loss.max(), loss.min() + 1e-3)
    xs = left + (steps / max(steps.max(), 1)) * (width - left - right)
    ys = top + (high - loss) / (high - low) * (height - top - bottom)
    cv2.rectangle(picture, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    cv2.polylines(picture, [np.stack([xs, ys], 1).astype(np.int32)], False, (200, 90, 30), 2, cv2.LINE_AA)
    for value, y in ((high, top), (low, height - bottom)):
        cv2.putText(picture, f"{10 ** value:.3g}", (4, int(y) + 4), 0, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(picture, f"step {int(steps.max())}", (width - right - 70, height - 10), 0, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(picture, "total training loss (log scale)", (left, 16), 0, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return picture


def depth_flow_section(out: Path, commands: dict) -> str:
    from njf_model.evaluate_report import TABLE_HEADER, table_rows

    path = out / "eval" / "depth-flow" / "metrics.json"
    document = _read(path)
    if document is None:
        return "<h2>Depth and flow on held-out data</h2>" + _missing("depth and flow", path)
    d = document
    headline = [["depth error, robot pixels (mm)", _verdict(d["depth_error_robot_mm"], "depth_robot_mm", 1)],
                ["depth error, all pixels (mm)", f"{_fmt(d['depth_error_all_mm'], 1)}</td><td></td><td>"],
                ["flow error, robot pixels (px)", _verdict(d["flow_error_robot_px"], "flow_robot_px")],
                ["flow error, all pixels (px)", f"{_fmt(d['flow_error_all_px'])}</td><td></td><td>"]]
    zero = d["metrics"].get(f"flow_{d['headline_reference']}_robot_px", {}).get("zero_motion", {}).get("overall")
    if zero and zero.get("mean") is not None:  # the bar the flow must clear to show the Jacobian learnt anything
        headline.append(["baseline: zero-motion flow, robot pixels (px)", f"{zero['mean']:.3f}</td><td></td><td>"])
    parts = [f"<h2>Depth and flow on held-out data</h2><p>Run at step {d['checkpoint_step']} on the {_e(d['split'])} "
             f"split: {d['samples']} samples, {d['images']} rendered images ({_e(d['views'])} views) at "
             f"{d['resolution'][0]}x{d['resolution'][1]}, against {_e(d['headline_reference'])}. Mean ± std over "
             "images; 'zero motion' and 'training mean' are baselines the model should beat.</p>",
             _table(["measure", "measured", "target", ""], headline, raw=True), _table(TABLE_HEADER, table_rows(d))]
    if d.get("jacobian"):
        j = d["jacobian"]
        parts.append(_table(["marker Jacobians", "relative Frobenius error", "cosine"],
                            [[f"{j['markers']} markers", _fmt(j["relative_frobenius"]["mean"]),
                              _fmt(j["cosine"]["mean"])]]))
    return "".join(parts) + _command(commands["eval-depth-flow"])


def pictures_section(out: Path, commands: dict, steps: dict) -> str:
    folder = out / "visualize"
    captions = {"jacobian.png": "the Jacobian field coloured by command channel (the paper's Fig. 2)",
                "motion.png": "predicted motion beside the reference flow, then per channel",
                "depth.png": "predicted depth | measured depth | error"}
    parts = ["<h2>Jacobian field pictures</h2>"]
    if steps.get("visualize", {}).get("error"):
        parts.append(f'<p class="missing">njf visualize failed: {_e(steps["visualize"]["error"])}</p>')
    for name, caption in captions.items():
        parts.append(f"<p>{_e(caption)}</p>{_image(folder / name, caption)}")
    return "".join(parts) + _command(commands["visualize"])


def control_section(out: Path, commands: dict, tasks: tuple[str, ...]) -> str:
    parts = ["<h2>Closed-loop control from one camera</h2>"]
    for task in tasks:
        path = out / "control" / f"control-{task}.json"
        document = _read(path)
        if document is None:
            parts.append(_missing(f"control task {task}", path))
            continue
        rows = []
        for scenario, entry in document["scenarios"].items():
            for name, r in (("njf", entry), ("broyden baseline", entry.get("baseline"))):
                if not r or "steps" not in r:
                    continue
                rows.append([scenario, name, _verdict(r["final_marker_error_mm"], "control_mm", 2),
                             _fmt(r["final_tip_error_mm"], 2), str(r["steps"]), _e(r["stop_reason"]),
                             f"{r['reference_steps_done']}/{r['reference_steps']}",
                             f"{_fmt(r.get('final_rms_px'), 2)} / {_fmt(r.get('final_true_rms_px'), 2)}",
                             _verdict(r["loop_hz"], "loop_hz", 1) if r["loop_hz"] else "–</td><td></td><td>"])
        parts.append(f"<h3>{_e(task)} on {_e(document['robot'])} from {_e(document['camera'])} "
                     f"(checkpoint {document['checkpoint_step']})</h3>")
        parts.append(_table(["scenario", "controller", "final marker error mm", "target", "", "tip mm", "steps",
                             "stop", "reference steps", "end rms px: read / true", "loop Hz", "target", ""], rows,
                            raw=True))
        parts.append("<p>'read' is the RMS distance of the tracked points to their last targets as the loop's "
                     "tracker measured it; 'true' is the same from the sim's truth about the points: where the "
                     "two differ, the tracker let the loop stop early (docs/control.md).</p>")
        parts.append(_command(commands.get(f"control-{task}", "")))
        for scenario in document["scenarios"]:
            parts.append(_image(out / "control" / f"control-{task}-{scenario}.png", f"{task} {scenario}"))
        parts.append("<p>The NJF controller's clean run (live points green, targets red):</p>"
                     + _image(out / "control" / f"control-{task}-clean-sheet.png", f"{task} contact sheet"))
    return "".join(parts)


def render_report(out: Path, plan: dict, commands: dict[str, str], steps: dict[str, dict]) -> str:
    """The page's HTML from the files under ``out`` (the demo folder's layout, njf_model/demo.py)."""
    made = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    quick_note = ("" if plan["robot"] == "poppy-arm" and plan["cameras"] >= 12 else
                  '<p class="note">This is a small run (a quick demo): the targets were set for poppy-arm with 12 '
                  "cameras and 400 captured steps, so 'met' and 'not met' here are indicative only.</p>")
    head = (f"<h1>njf demo: {_e(plan['robot'])}</h1><p>{plan['cameras']} cameras at {plan['width']}x{plan['height']}, "
            f"{plan['episodes']} episodes of {plan['steps']} random commands, {plan['calibration_views']} "
            f"calibration views; training at {plan['resolution'][0]}x{plan['resolution'][1]}. Made {made} on "
            f"{_e(platform.node())} ({_e(platform.processor() or platform.machine())}). Every table names the "
            "command that reproduces it; errors are against the sim's ground truth.</p>" + quick_note)
    body = [head, steps_section(steps, commands), calibration_section(out, commands), motion_section(out, commands),
            training_section(out, commands), depth_flow_section(out, commands), pictures_section(out, commands, steps),
            control_section(out, commands, tuple(plan["tasks"]))]
    return ('<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>njf demo report</title>'
            f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>\n")


def write_demo_report(out: Path | str, plan, commands: dict[str, str], steps: dict[str, dict]) -> Path:
    """Write DIR/report.html atomically; return its path."""
    out = Path(out)
    plan = plan.to_json() if hasattr(plan, "to_json") else plan
    path = out / REPORT_FILE
    partial = path.with_suffix(".html.partial")
    partial.write_text(render_report(out, plan, commands, steps), encoding="utf-8")
    partial.replace(path)
    return path
