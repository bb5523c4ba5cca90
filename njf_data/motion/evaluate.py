"""`njf eval-motion`: flow, tracks and masks scored against the sim's ground truth.

- **Flow**: end-point error (px) on robot pixels of frame t (where the true flow is defined,
  occluded ones included), on all pixels (the background is static: true flow 0), and the
  outlier rate (robot pixels with error > 3 px).
- **Tracks**, as TAP-Vid scores them but at the stored resolution (TAP-Vid resizes to
  256 x 256 first, which makes its thresholds 2.5x looser at 640x480): position accuracy
  averaged over thresholds 1, 2, 4, 8, 16 px on frames where the point is truly visible,
  the query frame excluded; occlusion accuracy; average Jaccard. True tracks move each
  query's 3D point (true depth, true camera) with the body it lies on.
- **Masks**: IoU with the sim's robot segmentation, per frame, averaged.

Everything is pooled over episodes and reported per camera too.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from njf_data.dataset import GROUNDTRUTH_DIR, Dataset
from njf_data.errors import NjfError
from njf_data.motion.storage import Tracks, flow_file, mask_file, read_flow, read_masks, tracks_file
from njf_data.sim.groundtruth import OCCLUSION_TOLERANCE_FRACTION, OCCLUSION_TOLERANCE_M
from njf_data.stages import read_record

THRESHOLDS_PX = (1, 2, 4, 8, 16)
OUTLIER_PX = 3.0


class _Truth:
    """One episode's ground truth, loaded lazily."""

    def __init__(self, root: Path, episode: str):
        self.folder = root / GROUNDTRUTH_DIR / episode
        if not self.folder.is_dir():
            raise NjfError(f"{self.folder} is missing; eval-motion needs a sim dataset with ground truth")
        cameras = json.loads((self.folder / "cameras.json").read_text())["cameras"]
        self.cameras = {c["id"]: c for c in cameras}
        with np.load(self.folder / "state.npz") as state:
            self.world_from_body = state["world_from_body"]
        self._obs: dict[int, dict] = {}

    def obs(self, t: int) -> dict:
        if t not in self._obs:
            with np.load(self.folder / f"obs-{t:06d}.npz") as f:
                self._obs[t] = {k: f[k] for k in f.files}
                self._obs[t]["index"] = {c: i for i, c in enumerate(f["camera_ids"])}
        return self._obs[t]

    def frame(self, t: int, camera: str, key: str) -> np.ndarray:
        obs = self.obs(t)
        return obs[key][obs["index"][camera]]


def true_tracks(truth: _Truth, camera: str, tracks: Tracks, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions (N, T, 2), visible (N, T), evaluable (N,)) for the queries of ``tracks``."""
    cam = truth.cameras[camera]
    K, world_from_camera = np.array(cam["K"]), np.array(cam["world_from_camera"])
    camera_from_world = np.linalg.inv(world_from_camera)
    n = len(tracks.query_xy)
    positions = np.zeros((n, frames, 2))
    visible = np.zeros((n, frames), bool)
    evaluable = np.zeros(n, bool)
    for i, (t0, (x, y)) in enumerate(zip(tracks.query_frame, tracks.query_xy)):
        u, v = int(round(x)), int(round(y))
        z = truth.frame(int(t0), camera, "depth")[v, u]
        if z <= 0:
            continue  # the sky: no 3D point to follow
        evaluable[i] = True
        body = truth.frame(int(t0), camera, "segmentation")[v, u]
        point = world_from_camera @ np.array([(x - K[0, 2]) / K[0, 0] * z, (y - K[1, 2]) / K[1, 1] * z, z, 1.0])
        for t in range(frames):
            moved = point if body < 0 else \
                truth.world_from_body[t, body] @ np.linalg.inv(truth.world_from_body[t0, body]) @ point
            p = camera_from_world @ moved
            px, py = K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]
            positions[i, t] = px, py
            depth = truth.frame(t, camera, "depth")
            height, width = depth.shape
            ui, vi = int(round(px)), int(round(py))
            if p[2] > 0 and 0 <= ui < width and 0 <= vi < height:
                rendered = depth[vi, ui]
                visible[i, t] = rendered > 0 and p[2] <= rendered + OCCLUSION_TOLERANCE_M + \
                    OCCLUSION_TOLERANCE_FRACTION * rendered
    return positions, visible, evaluable


def tapvid_counts(pred: np.ndarray, pred_visible: np.ndarray, true: np.ndarray, true_visible: np.ndarray,
                  scored: np.ndarray) -> dict:
    """Sums for the TAP-Vid metrics over the (point, frame) entries where ``scored`` is True."""
    error = np.linalg.norm(pred - true, axis=-1)
    counts = {"occlusion_correct": int((scored & (pred_visible == true_visible)).sum()), "scored": int(scored.sum()),
              "visible": int((scored & true_visible).sum())}
    for d in THRESHOLDS_PX:
        close = error < d
        counts[f"within_{d}"] = int((scored & true_visible & close).sum())
        counts[f"tp_{d}"] = int((scored & true_visible & pred_visible & close).sum())
        counts[f"fp_{d}"] = int((scored & pred_visible & ~(true_visible & close)).sum())
        counts[f"fn_{d}"] = int((scored & true_visible & ~(pred_visible & close)).sum())
    return counts


def tapvid_metrics(counts: dict) -> dict:
    if not counts.get("scored"):
        return {}
    pa = [counts[f"within_{d}"] / max(counts["visible"], 1) for d in THRESHOLDS_PX]
    jaccard = [counts[f"tp_{d}"] / max(counts[f"tp_{d}"] + counts[f"fp_{d}"] + counts[f"fn_{d}"], 1)
               for d in THRESHOLDS_PX]
    return {"track_position_accuracy": float(np.mean(pa)), "track_occlusion_accuracy":
            counts["occlusion_correct"] / counts["scored"], "track_average_jaccard": float(np.mean(jaccard)),
            "track_accuracy_within_1px": pa[0]}


def _add(total: dict, more: dict) -> None:
    for k, v in more.items():
        total[k] = total.get(k, 0) + v


def evaluate_motion(root: Path | str) -> dict:
    """Score every stage of flow, tracks and masks that has run on the sim dataset at ``root``."""
    dataset = Dataset.open(root)
    done = {name: read_record(dataset, name) for name in ("extract-flow", "track", "segment")}
    done = {k: v for k, v in done.items() if v is not None and v.complete}
    if not done:
        raise NjfError(f"{dataset.root} has no finished extract-flow, track or segment stage to evaluate; "
                       "run `njf extract-flow` first")
    sums: dict[str, dict] = defaultdict(dict)  # camera -> sums
    for episode in dataset.manifest.episodes_of("robot"):
        truth = _Truth(dataset.root, episode.id)
        for camera in dataset.manifest.camera_ids:
            s = sums[camera]
            if "extract-flow" in done:
                flow = read_flow(dataset.path(flow_file(episode.id, camera)))
                for t in range(len(flow)):
                    true_flow = truth.frame(t, camera, "flow")
                    robot = truth.frame(t, camera, "segmentation") >= 0
                    error = np.linalg.norm(flow[t] - true_flow, axis=-1)
                    _add(s, {"flow_err_robot": float(error[robot].sum()), "flow_n_robot": int(robot.sum()),
                             "flow_err_all": float(error.sum()), "flow_n_all": int(error.size),
                             "flow_outliers": int((error[robot] > OUTLIER_PX).sum())})
            if "segment" in done:
                masks = read_masks(dataset.path(mask_file(episode.id, camera)))
                for t in range(len(masks)):
                    robot = truth.frame(t, camera, "segmentation") >= 0
                    union = int((masks[t] | robot).sum())
                    _add(s, {"mask_iou_sum": (masks[t] & robot).sum() / union if union else 1.0, "mask_n": 1})
            if "track" in done:
                tracks = Tracks.load(dataset.path(tracks_file(episode.id, camera)))
                true, true_visible, evaluable = true_tracks(truth, camera, tracks, tracks.positions.shape[1])
                scored = evaluable[:, None] & (np.arange(true.shape[1])[None] != tracks.query_frame[:, None])
                _add(s, tapvid_counts(tracks.positions, tracks.visible, true, true_visible, scored))
    report = {"dataset": str(dataset.root), "evaluated": sorted(done),
              "flow_method": done["extract-flow"].params.get("method") if "extract-flow" in done else None,
              "flow_oracle": bool(done["extract-flow"].params.get("oracle")) if "extract-flow" in done else None}
    total: dict = {}
    for s in sums.values():
        _add(total, s)
    report.update(_summary(total))
    report["per_camera"] = {camera: _summary(s) for camera, s in sums.items()}
    return report


def _summary(s: dict) -> dict:
    out: dict = {}
    if s.get("flow_n_all"):
        out["flow_epe_robot_px"] = s["flow_err_robot"] / max(s["flow_n_robot"], 1)
        out["flow_epe_all_px"] = s["flow_err_all"] / s["flow_n_all"]
        out["flow_outlier_rate_robot"] = s["flow_outliers"] / max(s["flow_n_robot"], 1)
    out.update(tapvid_metrics(s))
    if s.get("mask_n"):
        out["mask_iou"] = float(s["mask_iou_sum"] / s["mask_n"])
    for key in ("flow_epe_robot_px", "flow_epe_all_px", "flow_outlier_rate_robot", "track_position_accuracy",
                "track_occlusion_accuracy", "track_average_jaccard", "mask_iou"):
        out.setdefault(key, None)
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in out.items()}
