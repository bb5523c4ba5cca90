"""Long-term point tracks through an episode's frames.

Frames of an episode are far apart in time (the robot settles between commands), so a
point can move tens of pixels from one frame to the next. Two methods:

- ``flow`` (default): each step moves a point by the dense flow t -> t+1 sampled
  bilinearly at its position (flow chaining). Visible at t+1 while it is inside the image
  and on the robot mask of t+1 (dilated by ``mask_margin_px``), when masks are given.
- ``lk``: the flow's prediction refined by pyramidal Lucas-Kanade and checked by tracking
  back to frame t: a point that does not come back within ``fb_px`` is not visible at t+1
  and is carried on by the flow, so it is re-acquired once the check passes again.

Measured on the poppy arm (docs/motion.md), chaining the DIS flow is the more accurate:
LK windows on the robot's thin, weakly textured links take in the static background and
pull points back. Steps before a query's frame (queries given at t > 0) use Lucas-Kanade
without a flow prediction, with two more pyramid levels, in both methods.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from njf_data.motion.storage import Tracks


@dataclass(frozen=True)
class TrackParams:
    method: str = "flow"       # "flow" (chaining) or "lk" (flow-initialised Lucas-Kanade)
    points: int = 256          # query points sampled on the robot mask of the first frame
    spacing_px: int = 4        # at least this far apart
    erode_px: int = 2          # this far inside the mask (not on its uncertain edge)
    window_px: int = 21        # Lucas-Kanade window
    levels: int = 3            # Lucas-Kanade pyramid levels above full resolution
    fb_px: float = 1.0         # forward-backward threshold (lk)
    mask_margin_px: int = 2    # visible while within this of the robot mask (flow)
    seed: int = 0

    def to_json(self) -> dict:
        return dict(self.__dict__)


def sample_queries(mask: np.ndarray, params: TrackParams, rng: np.random.Generator) -> np.ndarray:
    """(N, 2) float32 integer pixel positions (x, y) inside ``mask``, spread out, in a seeded order."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * params.erode_px + 1,) * 2)
    inside = cv2.erode(mask.astype(np.uint8), kernel) > 0
    if not inside.any():
        inside = mask.astype(bool)
    ys, xs = np.nonzero(inside)
    order = rng.permutation(len(xs))
    taken = np.zeros(mask.shape, bool)
    chosen = []
    r = params.spacing_px // 2
    for i in order:  # greedy Poisson-disc-like thinning
        x, y = xs[i], ys[i]
        if taken[y, x]:
            continue
        chosen.append((x, y))
        taken[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1] = True
        if len(chosen) == params.points:
            break
    return np.array(chosen, np.float32).reshape(-1, 2)


def sample_flow(flow: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear flow (N, 2) at sub-pixel points (N, 2) from flow (H, W, 2)."""
    # OpenCV's remap takes maps of fewer than 32767 columns: the points go in rows of at most this many.
    n = len(points)
    if n == 0:
        return np.zeros((0, 2), np.float32)
    columns = min(n, _REMAP_COLUMNS)
    padded = np.zeros((-(-n // columns) * columns, 2), np.float32)
    padded[:n] = points
    map_x = padded[:, 0].reshape(-1, columns)
    map_y = padded[:, 1].reshape(-1, columns)
    sampled = cv2.remap(flow, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(-1, 2)[:n]


_REMAP_COLUMNS = 4096


def _step(source: np.ndarray, target: np.ndarray, points: np.ndarray, predicted: np.ndarray, levels: int,
          params: TrackParams) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``predicted`` (N, 2) in target from ``points`` in source; (positions, passed the checks)."""
    height, width = source.shape
    window = (params.window_px, params.window_px)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p0 = points.reshape(-1, 1, 2).astype(np.float32)
    forward, ok_forward, _ = cv2.calcOpticalFlowPyrLK(source, target, p0, predicted.reshape(-1, 1, 2).copy(),
                                                      winSize=window, maxLevel=levels, criteria=criteria,
                                                      flags=flags)
    backward, ok_backward, _ = cv2.calcOpticalFlowPyrLK(target, source, forward, p0.copy(), winSize=window,
                                                        maxLevel=levels, criteria=criteria, flags=flags)
    forward, backward = forward.reshape(-1, 2), backward.reshape(-1, 2)
    inside = (forward[:, 0] >= 0) & (forward[:, 0] <= width - 1) & (forward[:, 1] >= 0) & \
             (forward[:, 1] <= height - 1)
    good = (ok_forward.ravel() == 1) & (ok_backward.ravel() == 1) & inside & \
        (np.linalg.norm(backward - points, axis=1) < params.fb_px)
    return np.where(good[:, None], forward, predicted), good


def _on_mask(mask: np.ndarray | None, points: np.ndarray, margin: int) -> np.ndarray:
    height, width = mask.shape if mask is not None else (0, 0)
    if mask is None:
        return np.ones(len(points), bool)
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8)) > 0
    x = np.clip(np.rint(points[:, 0]).astype(int), 0, width - 1)
    y = np.clip(np.rint(points[:, 1]).astype(int), 0, height - 1)
    return grown[y, x]


def track_points(gray: np.ndarray, flow: np.ndarray, query_frame: np.ndarray, query_xy: np.ndarray,
                 params: TrackParams = TrackParams(), masks: np.ndarray | None = None) -> Tracks:
    """Tracks of N queries through gray (T+1, H, W) uint8 frames with flow (T, H, W, 2) and,
    optionally, robot masks (T+1, H, W) for the visibility of the ``flow`` method."""
    if params.method not in ("flow", "lk"):
        raise ValueError(f"unknown tracking method {params.method!r}")
    frames = len(gray)
    height, width = gray.shape[1:]
    n = len(query_xy)
    positions = np.zeros((n, frames, 2), np.float32)
    visible = np.zeros((n, frames), bool)
    for start in np.unique(query_frame):
        rows = np.nonzero(query_frame == start)[0]
        positions[rows, start] = query_xy[rows]
        visible[rows, start] = True
        current = query_xy[rows].astype(np.float32)
        for t in range(start, frames - 1):  # forward, predicted by the flow
            predicted = current + sample_flow(flow[t], current)
            if params.method == "lk":
                current, good = _step(gray[t], gray[t + 1], current, predicted, params.levels, params)
            else:
                inside = (predicted[:, 0] >= 0) & (predicted[:, 0] <= width - 1) & (predicted[:, 1] >= 0) & \
                    (predicted[:, 1] <= height - 1)
                mask = masks[t + 1] if masks is not None else None
                current, good = predicted, inside & _on_mask(mask, predicted, params.mask_margin_px)
            positions[rows, t + 1], visible[rows, t + 1] = current, good
        current = query_xy[rows].astype(np.float32)
        for t in range(start, 0, -1):  # backward, Lucas-Kanade alone
            current, good = _step(gray[t], gray[t - 1], current, current.copy(), params.levels + 2, params)
            positions[rows, t - 1], visible[rows, t - 1] = current, good
    np.clip(positions[..., 0], 0, width - 1, out=positions[..., 0])
    np.clip(positions[..., 1], 0, height - 1, out=positions[..., 1])
    return Tracks(positions, visible, query_frame.astype(np.int32), query_xy.astype(np.float32))
