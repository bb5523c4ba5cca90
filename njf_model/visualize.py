"""`njf visualize`: pictures of one held-out sample through a trained run, and the occlusion plot.

From one input view (encoded once; every picture comes from the same rendering):

- ``jacobian.png``: input image | the Jacobian field coloured by channel (the paper's Fig. 2):
  each command channel a hue, each pixel the mix of hues weighted by the per-channel sensitivity
  |J_k| of its rendered surface point, brighter where it moves more; a legend of the channels.
- ``motion.png``: predicted motion (arrows) for the sample's δu next to the reference flow, then
  for a unit-ish step of each channel; in the sim the markers' true motion (red) and predicted
  motion (the channel's colour) are drawn over it.
- ``depth.png``: predicted depth | measured depth (same colour range) | |error|.
- ``pointcloud.ply``: the robot's rendered surface points seen from every camera (one encoding
  of the input view), coloured by the Jacobian field (open3d).

Every panel is the training-resolution image scaled by an integer factor (:func:`panel_scale`).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch

from njf_data.errors import NjfError
from njf_model.cameras import project
from njf_model.inference import TrainedModel, image_pixels

LEGEND_HEIGHT = 28
STEP_COMMAND = 0.25  # normalised command step shown per channel in motion.png


def panel_scale(width: int) -> int:
    """Integer up-scaling that makes a panel about 384 px wide."""
    return max(1, round(384 / width))


def write_image(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise NjfError(f"OpenCV could not encode {path}")
    partial = path.with_suffix(".png.partial")
    partial.write_bytes(data.tobytes())
    partial.replace(path)


def channel_colours(n: int) -> np.ndarray:
    """(n, 3) float RGB in [0, 1]: n hues spread around the colour wheel."""
    hsv = np.stack([np.arange(n) * 180 // max(n, 1), np.full(n, 230), np.full(n, 255)], -1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0].astype(float) / 255.0


def channel_mix(sensitivity: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """(N, 3) hues of (N, n) per-channel sensitivities, weighted by their squares."""
    weights = sensitivity ** 2
    return (weights / np.maximum(weights.sum(-1, keepdims=True), 1e-24)) @ colours


def jacobian_colours(jacobian: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """(N, 3) float RGB of points from their Jacobians (N, 3, n): hues mixed by |J_k|^2 (so the
    dominant channel shows), brightness by the total sensitivity relative to its 99th percentile."""
    sensitivity = np.linalg.norm(jacobian, axis=1)
    total = sensitivity.sum(-1)
    mix = channel_mix(sensitivity, colours)
    brightness = np.clip(total / max(np.percentile(total, 99), 1e-12), 0, 1) if total.size else total
    return mix * brightness[:, None]


def _upscale(image: np.ndarray, scale: int) -> np.ndarray:
    return cv2.resize(image, (image.shape[1] * scale, image.shape[0] * scale), interpolation=cv2.INTER_NEAREST)


def _label(panel: np.ndarray, text: str, colour=(255, 255, 255)) -> np.ndarray:
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    panel[:h + 10, :w + 10] = (panel[:h + 10, :w + 10] * 0.3).astype(np.uint8)
    cv2.putText(panel, text, (5, h + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    return panel


def _grid(panels: list[np.ndarray], columns: int) -> np.ndarray:
    height, width = panels[0].shape[:2]
    rows = math.ceil(len(panels) / columns)
    out = np.zeros((rows * height, min(columns, len(panels)) * width, 3), np.uint8)
    for n, panel in enumerate(panels):
        r, c = divmod(n, columns)
        out[r * height:(r + 1) * height, c * width:(c + 1) * width] = panel
    return out


def colour_map(values: np.ndarray, low: float, high: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 RGB (turbo), black where not valid."""
    scaled = np.clip((values - low) / max(high - low, 1e-12), 0, 1)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    if valid is not None:
        rgb[~valid] = 0
    return rgb


def _arrows(panel: np.ndarray, starts: np.ndarray, flows: np.ndarray, scale: int, gain: float, colour,
            thickness: int = 1) -> None:
    for (x, y), (dx, dy) in zip(starts, flows):
        if not np.isfinite([dx, dy]).all():
            continue
        a = (int(round((x + 0.5) * scale)), int(round((y + 0.5) * scale)))
        b = (int(round((x + 0.5 + gain * dx) * scale)), int(round((y + 0.5 + gain * dy) * scale)))
        cv2.arrowedLine(panel, a, b, colour, thickness, cv2.LINE_AA, tipLength=0.3)


def jacobian_picture(image: np.ndarray, jacobian: np.ndarray, names: list[str]) -> np.ndarray:
    """Input image | Jacobian field (H, W, 3, n) over the dimmed image, with a channel legend."""
    height, width = image.shape[:2]
    scale, colours = panel_scale(width), channel_colours(len(names))
    field = jacobian_colours(jacobian.reshape(-1, *jacobian.shape[2:]), colours).reshape(height, width, 3)
    brightness = field.max(-1, keepdims=True)
    overlay = (255 * (field + (1 - brightness) * 0.25 * image / 255.0)).clip(0, 255).astype(np.uint8)
    top = np.concatenate([_label(_upscale(image, scale), "input view"),
                          _label(_upscale(overlay, scale), "Jacobian field by channel")], 1)
    legend = np.zeros((LEGEND_HEIGHT, top.shape[1], 3), np.uint8)
    step = top.shape[1] // max(len(names), 1)
    for k, name in enumerate(names):
        cv2.putText(legend, name, (k * step + 6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    tuple(int(255 * c) for c in colours[k]), 1, cv2.LINE_AA)
    return np.concatenate([top, legend], 0)


def depth_picture(predicted: np.ndarray, measured: np.ndarray, near: float, far: float) -> np.ndarray:
    """Predicted | measured | |error| (mm), each with its range written on it."""
    scale = panel_scale(predicted.shape[1])
    valid = (measured > 0) & (measured <= far)
    error_mm = np.abs(predicted - measured) * 1000.0
    top = float(np.percentile(error_mm[valid], 99)) if valid.any() else 1.0
    panels = [_label(_upscale(colour_map(predicted, near, far), scale), f"predicted {near:.2f}-{far:.2f} m"),
              _label(_upscale(colour_map(measured, near, far, valid), scale), "measured"),
              _label(_upscale(colour_map(error_mm, 0.0, top, valid), scale), f"|error| 0-{top:.0f} mm")]
    return np.concatenate(panels, 1)


def motion_picture(image: np.ndarray, cases: list[dict], columns: int = 4) -> np.ndarray:
    """One panel per case {title, starts (N, 2), predicted (N, 2), reference (N, 2) or None, colour,
    markers: (pixels, predicted, reference) or None}; arrows share one gain, written in each title."""
    scale = panel_scale(image.shape[1])
    lengths = np.concatenate([np.linalg.norm(c["predicted"], axis=-1) for c in cases] + [np.zeros(1)])
    typical = np.percentile(lengths[np.isfinite(lengths)], 90)
    gain = float(np.clip(0.08 * image.shape[1] / max(typical, 1e-6), 1.0, 50.0))
    panels = []
    for case in cases:
        panel = _upscale((image * 0.5).astype(np.uint8), scale)
        if case.get("reference") is not None:
            _arrows(panel, case["starts"], case["reference"], scale, gain, (255, 60, 60))
        _arrows(panel, case["starts"], case["predicted"], scale, gain, case["colour"])
        if case.get("markers") is not None:
            pixels, predicted, reference = case["markers"]
            _arrows(panel, pixels, reference, scale, gain, (255, 60, 60), 2)
            _arrows(panel, pixels, predicted, scale, gain, case["colour"], 2)
        panels.append(_label(panel, f"{case['title']} (x{gain:.0f})"))
    return _grid(panels, columns)


def plot_occlusion_sweep(rows: list[dict], size: tuple[int, int] = (640, 420)) -> np.ndarray:
    """Depth error (mean, std bars; all and robot pixels) vs black-patch mask ratio, as an RGB image."""
    width, height = size
    left, right, top, bottom = 70, 20, 40, 50
    canvas = np.full((height, width, 3), 255, np.uint8)
    series = [("all pixels", "depth_all_mm", (40, 90, 200)), ("robot pixels", "depth_robot_mm", (220, 80, 40))]
    values = [r[k]["mean"] + r[k]["std"] for r in rows for _, k, _ in series if r[k]["mean"] is not None]
    y_max = max(values + [1e-3]) * 1.1
    x_max = max([0.6] + [r["ratio"] for r in rows])
    x_of = lambda ratio: int(left + ratio / x_max * (width - left - right))  # noqa: E731
    y_of = lambda mm: int(height - bottom - mm / y_max * (height - top - bottom))  # noqa: E731
    cv2.line(canvas, (left, height - bottom), (width - right, height - bottom), (0, 0, 0), 1)
    cv2.line(canvas, (left, top), (left, height - bottom), (0, 0, 0), 1)
    for tick in np.linspace(0, x_max, 7):
        cv2.putText(canvas, f"{tick:.1f}", (x_of(tick) - 10, height - bottom + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1, cv2.LINE_AA)
    for tick in np.linspace(0, y_max, 5):
        cv2.putText(canvas, f"{tick:.1f}", (8, y_of(tick) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    for n, (name, key, colour) in enumerate(series):
        points = [(x_of(r["ratio"]) + 3 * n, r[key]["mean"], r[key]["std"]) for r in rows if r[key]["mean"] is not None]
        for x, mean, std in points:
            cv2.line(canvas, (x, y_of(mean - std)), (x, y_of(mean + std)), colour, 1)
            cv2.circle(canvas, (x, y_of(mean)), 4, colour, -1, cv2.LINE_AA)
        for (x0, m0, _), (x1, m1, _) in zip(points, points[1:]):
            cv2.line(canvas, (x0, y_of(m0)), (x1, y_of(m1)), colour, 2, cv2.LINE_AA)
        cv2.putText(canvas, name, (width - right - 130, top + 16 * n), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)
    cv2.putText(canvas, "depth error (mm) vs mask ratio", (left, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(canvas, "mask ratio", (width // 2 - 30, height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    return canvas[..., ::-1].copy()  # drawn in BGR order; RGB out


def _flow_of(surface: torch.Tensor, jacobian: torch.Tensor, delta: np.ndarray, K, pose) -> np.ndarray:
    """Image motion of surface points (N, 3) with Jacobians (N, 3, n) under δu, in camera (K, pose)."""
    K, pose = torch.as_tensor(K, dtype=torch.float32)[None], torch.as_tensor(pose, dtype=torch.float32)[None]
    moved = surface + jacobian @ torch.as_tensor(delta, dtype=torch.float32)
    return (project(moved[None], K, pose)[0] - project(surface[None], K, pose)[0])[0].numpy()


def visualize(run: Path | str, episode: str, step: int, camera: str | None = None, dataset_root: Path | str | None = None,
              out: Path | str | None = None) -> dict[str, str]:
    """Write the pictures and the point cloud of one sample; returns {name: path}."""
    from njf_data.dataset import SHARDS_DIR, Dataset
    from njf_data.shards import ShardIndex
    from njf_model.evaluate import EpisodeTruth, visible_markers

    model = TrainedModel.load(run)
    dataset = Dataset.open(dataset_root or model.meta["dataset"])
    sample = ShardIndex.open(dataset.path(SHARDS_DIR)).read(episode, step)
    camera = camera or sample.camera_ids[0]
    if camera not in sample.camera_ids:
        raise NjfError(f"camera {camera!r} is not in the sample; choose one of {', '.join(sample.camera_ids)}")
    i = sample.camera_ids.index(camera)
    out = Path(out) if out else Path(run) / "visualize" / f"{episode}-{step:06d}-{camera}"
    width, height = model.resolution
    K, pose, image = sample.K[i], sample.world_from_camera[i], sample.rgb[i]
    encoding = model.encode(model.input_image(sample, i), K, pose, sample.command)
    rendered = model.render(encoding, K, pose, image_pixels(width, height), delta=sample.delta)
    names, colours = model.command_names, channel_colours(len(model.command_names))
    paths = {"jacobian": out / "jacobian.png", "motion": out / "motion.png", "depth": out / "depth.png",
             "pointcloud": out / "pointcloud.ply"}
    write_image(paths["jacobian"], jacobian_picture(image, rendered.jacobian.numpy().reshape(height, width, 3, -1),
                                                    names))
    write_image(paths["depth"], depth_picture(rendered.depth.numpy().reshape(height, width), sample.depth[i],
                                              model.near, model.far))
    # motion: arrows on a grid of robot pixels
    step_px = max(1, width // 24)
    grid = np.zeros((height, width), bool)
    grid[::step_px, ::step_px] = True
    chosen = np.flatnonzero((grid & sample.mask[i]).flatten())
    starts = np.stack([chosen % width, chosen // width], -1)
    surface, jacobian = rendered.surface[chosen], rendered.jacobian[chosen]
    truth = EpisodeTruth(dataset.root, episode, sample.camera_ids, (width, height)) \
        if (dataset.root / "groundtruth").is_dir() else None
    seen = truth.seen_markers(step, camera) if truth is not None else None
    markers = None
    if seen is not None and seen[2].any():
        points, gt, visible = seen
        pixels, _ = visible_markers(points, K, pose, np.zeros((height, width)))
        at_markers = model.render(encoding, K, pose, torch.as_tensor(pixels[visible], dtype=torch.float32))
        markers = (pixels[visible], at_markers, torch.as_tensor(points[visible], dtype=torch.float32),
                   torch.as_tensor(gt[visible], dtype=torch.float32))
    cases = [{"title": "sample du: predicted / reference", "starts": starts, "colour": (60, 255, 60),
              "predicted": _flow_of(surface, jacobian, sample.delta, K, pose),
              "reference": sample.flow[i][starts[:, 1], starts[:, 0]]}]
    for k, name in enumerate(names):
        delta = np.zeros(len(names))
        delta[k] = STEP_COMMAND
        case = {"title": f"{name} +{STEP_COMMAND}", "starts": starts, "colour": tuple(int(255 * c) for c in colours[k]),
                "predicted": _flow_of(surface, jacobian, delta, K, pose)}
        if markers is not None:
            pixels, at, points, gt = markers
            case["markers"] = (pixels, _flow_of(at.surface, at.jacobian, delta, K, pose),
                               _flow_of(points, gt, delta, K, pose))
        cases.append(case)
    write_image(paths["motion"], motion_picture(image, cases))
    write_point_cloud(paths["pointcloud"], *robot_points(model, encoding, sample, colours))
    return {name: str(path) for name, path in paths.items()}


def robot_points(model: TrainedModel, encoding, sample, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rendered surface points (P, 3) of every camera's robot pixels, one encoding, and their colours."""
    width, height = model.resolution
    points, jacobians = [], []
    for j in range(len(sample.camera_ids)):
        chosen = np.flatnonzero(sample.mask[j].flatten())
        if chosen.size == 0:
            continue
        pixels = image_pixels(width, height)[torch.as_tensor(chosen)]
        rendered = model.render(encoding, sample.K[j], sample.world_from_camera[j], pixels)
        keep = (rendered.opacity > 0.5).numpy()
        points.append(rendered.surface.numpy()[keep])
        jacobians.append(rendered.jacobian.numpy()[keep])
    if not points or sum(len(p) for p in points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    jacobian = np.concatenate(jacobians)
    return np.concatenate(points), channel_mix(np.linalg.norm(jacobian, axis=1), colours)


def write_point_cloud(path: Path, points: np.ndarray, colours: np.ndarray) -> None:
    """A coloured PLY through open3d (written to a temporary name, then renamed)."""
    import open3d as o3d

    partial = Path(path).with_name(Path(path).stem + ".partial.ply")
    if len(points) == 0:  # nothing rendered opaque (an untrained model): a valid, empty cloud, which open3d will not write
        properties = "".join(f"property double {name}\n" for name in ("x", "y", "z", "red", "green", "blue"))
        partial.write_text(f"ply\nformat ascii 1.0\nelement vertex 0\n{properties}end_header\n")
        partial.replace(path)
        return
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(points.astype(np.float64))
    cloud.colors = o3d.utility.Vector3dVector(np.clip(colours, 0, 1).astype(np.float64))
    if not o3d.io.write_point_cloud(str(partial), cloud, write_ascii=False):
        raise NjfError(f"open3d could not write {path}")
    partial.replace(path)
