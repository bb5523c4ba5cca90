"""The report of `njf eval-depth-flow`: metrics.json (validated), a Markdown table, the sweep plot.

The table's rows are shared by the Markdown file and the table the command prints.
"""

from __future__ import annotations

import re
from pathlib import Path

from njf_model.evaluate import METRICS_SCHEMA


def _number(value: float | None) -> str:
    return "–" if value is None else f"{value:.3f}"


def _cell(entry: dict | None, digits: int = 3) -> str:
    if not entry or entry["mean"] is None:
        return "–"
    return f"{entry['mean']:.{digits}f} ± {entry['std']:.{digits}f}"


_METRIC_NAME = re.compile(r"(depth|flow)_([a-z]+)_(all|robot_outside_box|robot)_(median_)?(mm|px|capture_px)")
_PIXEL_LABELS = {"all": "all", "robot": "robot", "robot_outside_box": "robot outside box"}


def _metric_label(name: str) -> tuple[str, int]:
    """("depth groundtruth robot (mm)", decimals) of a metric name."""
    quantity, reference, pixels, median, unit = _METRIC_NAME.fullmatch(name).groups()
    statistic = " median" if median else ""
    unit = "px at capture" if unit == "capture_px" else unit
    return f"{quantity} {reference} {_PIXEL_LABELS[pixels]}{statistic} ({unit})", 1 if unit == "mm" else 3


def outside_box_line(document: dict) -> str | None:
    """What share of the robot pixels the run's robot box leaves out, and their depth error (None
    where the metrics file predates the figure or no pixel lies outside)."""
    share = document.get("robot_outside_box_share")
    if not share:
        return None
    return (f"{100 * share:.1f} % of the robot pixels lie outside the run's robot box, where no ray is sampled: "
            f"their depth error is {_number(document.get('depth_error_robot_outside_box_mm'))} mm.")


def precision_line(document: dict) -> str | None:
    """How precisely the samples pin the robot-pixel headlines: their standard errors over the
    samples (None where there are none, as in metrics files written before they were kept)."""
    errors = document.get("standard_errors") or {}
    depth, flow = errors.get("depth_error_robot_mm"), errors.get("flow_error_robot_px")
    if depth is None and flow is None:
        return None
    return (f"Standard error over the {document['samples']} samples (each sample's images averaged first): "
            f"depth robot ± {_number(depth)} mm, flow robot ± {_number(flow)} px.")


TABLE_HEADER = ["metric", "model", "input view", "other views", "zero motion", "training mean"]


def table_rows(document: dict) -> list[list[str]]:
    """The main table (TABLE_HEADER), shared by the Markdown file and the printed table: one row per
    metric, e.g. "depth groundtruth robot (mm)"; mm to 0.1, px to 0.001."""
    rows = []
    for name, predictors in document["metrics"].items():
        label, digits = _metric_label(name)
        model = predictors["model"]
        rows.append([label]
                    + [_cell(model[k], digits) for k in ("overall", "input_view", "other_views")]
                    + [_cell(predictors.get("zero_motion", {}).get("overall"), digits),
                       _cell(predictors["train_mean"]["overall"], digits)])
    return rows


def _markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def markdown_report(document: dict) -> str:
    d = document
    lines = [f"# Depth and flow on the {d['split']} split", "",
             f"Run `{d['run']}` (step {d['checkpoint_step']}) on `{d['dataset']}`: {d['samples']} samples, "
             f"{d['images']} rendered images ({d['views']} views), {d['resolution'][0]}x{d['resolution'][1]} "
             f"(capture {d['capture_resolution'][0]}x{d['capture_resolution'][1]}); sources {d['sources']}. "
             "Mean ± std over rendered images; see docs/evaluation.md.", "",
             f"Headline (against {d['headline_reference']}): depth {_number(d['depth_error_all_mm'])} mm all / "
             f"{_number(d['depth_error_robot_mm'])} mm robot (median {_number(d.get('depth_median_error_robot_mm'))}); flow {_number(d['flow_error_all_px'])} px all / "
             f"{_number(d['flow_error_robot_px'])} px robot.", ""]
    for line in (precision_line(d), outside_box_line(d)):
        if line:
            lines += [line, ""]
    lines += _markdown_table(TABLE_HEADER, table_rows(d)) + ["", "## Per input camera (model)", ""]
    per_camera = [[_metric_label(name)[0]] + [_cell(p["model"]["per_camera"][c], _metric_label(name)[1])
                                              for c in d["cameras"]] for name, p in d["metrics"].items()]
    lines += _markdown_table(["metric"] + d["cameras"], per_camera)
    if d["jacobian"]:
        j = d["jacobian"]
        lines += ["", f"## Marker Jacobians ({j['markers']} visible markers over {j['pairs']} input views)", ""]
        lines += _markdown_table(["relative Frobenius error", "cosine (all channels)"] + d["command_names"],
                                 [[_cell(j["relative_frobenius"]), _cell(j["cosine"])]
                                  + [_cell(j["cosine_per_channel"][c]) for c in d["command_names"]]])
    if d["occlusion_sweep"]:
        lines += ["", f"## Occlusion sweep (depth against {d['occlusion_sweep'][0]['reference']})", ""]
        lines += _markdown_table(["mask ratio", "covered", "depth all (mm)", "depth robot (mm)"],
                                 [[f"{r['ratio']:.2f}", f"{r['achieved_ratio']:.3f}", _cell(r["depth_all_mm"]),
                                   _cell(r["depth_robot_mm"])] for r in d["occlusion_sweep"]])
    t = d["timing"]
    lines += ["", f"Inference: {t['encode_ms']:.1f} ms per encode, {t['render_ms_per_image']:.1f} ms per rendered "
              f"image ({t['threads']} threads); {t['seconds']:.0f} s in all.", ""]
    return "\n".join(lines)


def write_report(document: dict, folder: Path | str) -> dict[str, Path]:
    """metrics.json (validated), metrics.md and, with a sweep, occlusion-sweep.png in ``folder``."""
    from njf_data.jsonio import write_json_atomic
    from njf_model.visualize import plot_occlusion_sweep, write_image

    folder = Path(folder)
    paths = {"metrics": folder / "metrics.json", "markdown": folder / "metrics.md"}
    write_json_atomic(paths["metrics"], document, METRICS_SCHEMA)
    partial = paths["markdown"].with_suffix(".md.partial")
    partial.write_text(markdown_report(document))
    partial.replace(paths["markdown"])
    if document["occlusion_sweep"]:
        paths["sweep"] = folder / "occlusion-sweep.png"
        write_image(paths["sweep"], plot_occlusion_sweep(document["occlusion_sweep"]))
    return paths
