"""The figures docs/benchmarks.md shows from each benchmark's JSON: (what, figure) rows, targets beside.

One function per benchmark name of run_all.py; each reads only keys its script prints.
"""

from __future__ import annotations


def _f(value, digits: int = 1) -> str:
    return "–" if value is None else f"{value:,.{digits}f}"


def sim(r: dict) -> list[tuple[str, str]]:
    return [(f"sim render {x['robot']} {x['resolution']}", f"{_f(x['fps_rgb_depth_noise'])} camera-frames/s with "
             f"depth noise ({_f(x['fps_rgb_depth'])} render alone; target >= 50 at 640x480)") for x in r["results"]]


def capture_io(r: dict) -> list[tuple[str, str]]:
    return [(f"episode MCAP write / read, {r['width']}x{r['height']}",
             f"{_f(r['write_camera_frames_per_s'])} / {_f(r['read_camera_frames_per_s'])} camera-frames/s, "
             f"{r['bytes_per_camera_frame'] / 1e6:.2f} MB per camera-frame")]


def capture_sim(r: dict) -> list[tuple[str, str]]:
    return [(f"`njf capture sim` {x['robot']} {x['cameras']} cameras {x['width']}x{x['height']}, "
             f"{x['observations']} observations{', ground truth' if x['ground_truth'] else ''}",
             f"{_f(x['camera_frames_per_s'])} camera-frames/s, peak {x['peak_rss_mb']} MB") for x in r["results"]]


def calibrate(r: dict) -> list[tuple[str, str]]:
    rig, t = r["rig"], r["targets"]
    return [(f"calibration, {rig['cameras']} cameras, {rig['views']} board views",
             f"worst RMS {r['rms_reprojection_px']:.3f} px (target < {t['rms_reprojection_px']}), median centre "
             f"{r['median_center_error_mm']:.2f} mm (< {t['median_center_error_mm']}), median rotation "
             f"{r['median_rotation_error_deg']:.3f} deg (< {t['median_rotation_error_deg']}), "
             f"{r['seconds']['calibrate']:.1f} s (< {t['seconds']})")]


def motion(r: dict) -> list[tuple[str, str]]:
    size = f"{r['resolution'][0]}x{r['resolution'][1]}, {r['cameras']} cameras"
    return [(f"flow {name}, {size}", f"{_f(m['pairs_per_second'])} pairs/s, EPE robot {m['flow_epe_robot_px']:.3f} px"
             + (" (target <= 1.0)" if name == "dis-fine" else "")) for name, m in r["methods"].items()]


def shards(r: dict) -> list[tuple[str, str]]:
    return [(f"shard read, {r['resolution'][0]}x{r['resolution'][1]}, {r['cameras']} cameras",
             f"{_f(r['samples_per_s'])} samples/s; {_f(r['samples_per_s_verified'])} verified; "
             f"{_f(r['samples_per_s_shuffled_64'])} with a 64-sample shuffle buffer")]


def train(r: dict) -> list[tuple[str, str]]:
    return [(f"training throughput ({r['rays_per_step']} rays/step, {r['samples_per_ray']} samples/ray, "
             f"{r['threads']} threads)", f"{r['rays_per_s']:,} rays/s (target >= 5,000), "
             f"{r['seconds_per_step']:.3f} s/step, peak {r['peak_rss_mb']} MB")]


def _error(x: dict, se: str) -> str:
    """ ± the standard error over the held-out samples, where the row has one."""
    return f" ± {_f(x[se], 3 if se.endswith('px') else 2)}" if x.get(se) is not None else ""


def budgets(r: dict) -> list[tuple[str, str]]:
    return [(f"accuracy after {x['budget_min']:g} min of training (step {x['step']})",
             f"depth robot {_f(x['depth_error_robot_mm'])}{_error(x, 'depth_error_robot_se_mm')} mm (target <= 5), "
             f"all {_f(x['depth_error_all_mm'])} mm; flow robot {_f(x['flow_error_robot_px'], 3)}"
             f"{_error(x, 'flow_error_robot_se_px')} px (target <= 0.5), all {_f(x['flow_error_all_px'], 3)} px"
             + (f"; Jacobian rel. error {x['jacobian_relative_error']:.2f}" if x.get("jacobian_relative_error")
                is not None else "")) for x in r["rows"]]


def inference(r: dict) -> list[tuple[str, str]]:
    size = f"{r['resolution'][0]}x{r['resolution'][1]}"
    return [(f"inference, {size}, {r['samples_per_ray']} samples/ray, {r['threads']} threads",
             f"encode {_f(r['encode_ms'])} ms; render {_f(r['render_ms_per_image'], 0)} ms per image "
             f"({_f(r['render_with_flow_ms_per_image'], 0)} with flow)")]


def control(r: dict) -> list[tuple[str, str]]:
    ms = r["median_ms"]
    return [(f"control loop, {r['points']} points, {r['resolution'][0]}x{r['resolution'][1]}, {r['threads']} thread(s)",
             f"{_f(r['loop_hz'])} Hz (target >= 30): tracking {_f(ms['track'])} ms, encode {_f(ms['encode'])}, "
             f"render {_f(ms['render'])}, solve {_f(ms['solve'], 2)} ms")]


SUMMARIES = {"sim": sim, "capture_io": capture_io, "capture_sim": capture_sim, "calibrate": calibrate,
             "motion": motion, "shards": shards, "train": train, "budgets": budgets, "inference": inference,
             "control": control}
