"""Robot masks for every observation of one camera, from motion and the static background.

The robot is what moves under the random commands, plus the static structure it stands on
and is attached to (its base). Per episode and camera:

1. **Motion seeds** from the flow: in frame t, pixels whose flow t -> t+1 exceeds
   ``motion_px`` and whose colour changes between t and t+1 (by more than
   ``change_levels``: estimated flow bleeds into the static background, which does not
   change), and the places where such pixels of frame t-1 land.
2. **Static background** from the whole episode: the per-pixel median depth (the robot
   covers any one pixel only briefly), and the support plane, fitted by RANSAC
   to the median depth back-projected with the capture's intrinsics.
3. **Foreground in frame t**: a pixel is nearer than the median depth (by more than the
   depth noise), or, where the background is the support plane, stands more than
   ``height_m`` above it (the test that finds a base that never moves). Both thresholds
   grow with the sensor's depth noise. Colour is not used: the robot's moving shadow
   changes colour as much as the robot does (measured: colour cues lowered the IoU).
4. **Per-frame mask**: the foreground regions that hold a motion seed of the frame (of
   any frame if none moved in it), connected through gaps of up to ``bridge_px``, closed,
   with holes filled.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SegmentParams:
    motion_px: float = 1.0          # flow magnitude that makes a pixel a motion seed
    change_levels: int = 12         # ... if its colour also changes by this much (max channel, 0..255)
    depth_margin: float = 0.02      # nearer than the background by this fraction of its depth,
    depth_noise_per_m2: float = 0.0015  # and by 4 sigma of the sensor's noise, sigma = a z^2 (D415-like)
    height_m: float = 0.003         # above the support plane by this much (after the median filter),
                                   # and by 2 sigma of the depth noise
    plane_tolerance_m: float = 0.5  # background pixels within this of the plane use the height test
    smooth_px: int = 3              # median filter of depth before the tests (3 or 5)
    seed_reach_px: int = 3          # seeds without depth count within this distance of depth foreground
    close_px: int = 2               # closing radius
    bridge_px: int = 4              # regions this close to a seeded region join it
    seed: int = 0                   # RANSAC's random choices

    def to_json(self) -> dict:
        return dict(self.__dict__)


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def back_project(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame points of a z-depth image."""
    height, width = depth_m.shape
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    return np.stack([(u - K[0, 2]) / K[0, 0] * depth_m, (v - K[1, 2]) / K[1, 1] * depth_m, depth_m], axis=-1)


def fit_support_plane(points: np.ndarray, rng: np.random.Generator, *, iterations: int = 200,
                      tolerance_m: float = 0.005) -> np.ndarray | None:
    """RANSAC plane (n, d) with n . x + d = 0, |n| = 1 and the camera (origin) on the positive side."""
    if len(points) < 100:
        return None
    sample = points[rng.choice(len(points), size=min(len(points), 20000), replace=False)]
    best, best_count = None, 0
    for _ in range(iterations):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal /= norm
        count = int((np.abs(sample @ normal - normal @ a) < tolerance_m).sum())
        if count > best_count:
            best, best_count = (normal, -normal @ a), count
    if best is None:
        return None
    inliers = sample[np.abs(sample @ best[0] + best[1]) < tolerance_m]
    centre = inliers.mean(axis=0)
    offsets = inliers - centre
    normal = np.linalg.eigh(offsets.T @ offsets)[1][:, 0]  # least-squares refit on the inliers
    d = -normal @ centre
    return np.append(normal, d) if d > 0 else -np.append(normal, d)


def motion_seeds(rgb: np.ndarray, flow: np.ndarray, motion_px: float, change_levels: int) -> np.ndarray:
    """(T+1, H, W) bool from rgb (T+1, H, W, 3) and flow (T, H, W, 2): pixels that move and change at t,
    and where they land at t+1."""
    steps, height, width = flow.shape[:3]
    seeds = np.zeros((steps + 1, height, width), bool)
    for t in range(steps):
        changed = np.abs(rgb[t + 1].astype(np.int16) - rgb[t]).max(axis=-1) > change_levels
        moving = changed & (np.hypot(flow[t, ..., 0], flow[t, ..., 1]) > motion_px)
        seeds[t] |= moving
        rows, cols = np.nonzero(moving)
        x = np.rint(cols + flow[t, rows, cols, 0]).astype(int)
        y = np.rint(rows + flow[t, rows, cols, 1]).astype(int)
        inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
        seeds[t + 1, y[inside], x[inside]] = True
    return seeds


def valid_median(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-pixel median over axis 0 of the valid values (the lower middle one); 0 where none is valid."""
    ordered = np.sort(np.where(valid, values, np.inf), axis=0)
    count = valid.sum(axis=0)
    middle = np.take_along_axis(ordered, np.maximum(count - 1, 0)[None] // 2, axis=0)[0]
    return np.where(count > 0, middle, 0).astype(np.float32)


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the regions of ~mask that do not touch the image border."""
    padded = np.pad(mask.astype(np.uint8), 1)
    flood = padded.copy()
    cv2.floodFill(flood, np.zeros((flood.shape[0] + 2, flood.shape[1] + 2), np.uint8), (0, 0), 1)
    return (padded | (1 - flood)).astype(bool)[1:-1, 1:-1]


def depth_foreground(depth_m: np.ndarray, K: np.ndarray,
                     params: SegmentParams = SegmentParams()) -> tuple[np.ndarray, np.ndarray, bool]:
    """Steps 2 and 3 of the module's recipe, from depth alone: (foreground, no_depth, plane_found) from
    depth (T+1, H, W) metres and K (3, 3); ``foreground`` and ``no_depth`` (pixels without a depth
    reading after the median filter) are (T+1, H, W) bool."""
    valid = depth_m > 0
    background_depth = valid_median(depth_m, valid)
    plane = fit_support_plane(back_project(background_depth, K)[background_depth > 0],
                              np.random.default_rng(params.seed))
    on_plane = np.zeros(background_depth.shape, bool)
    if plane is not None:
        background_height = back_project(background_depth, K) @ plane[:3] + plane[3]
        on_plane = (background_depth > 0) & (np.abs(background_height) < params.plane_tolerance_m)
    margin = np.maximum(params.depth_margin * background_depth,
                        4 * params.depth_noise_per_m2 * background_depth ** 2)
    height_threshold = np.maximum(params.height_m, 2 * params.depth_noise_per_m2 * background_depth ** 2)
    foreground = np.zeros(depth_m.shape, bool)
    no_depth = np.zeros(depth_m.shape, bool)
    for t in range(len(depth_m)):
        smooth = cv2.medianBlur(np.ascontiguousarray(depth_m[t], np.float32), params.smooth_px)
        foreground[t] = (smooth > 0) & (smooth < background_depth - margin)
        if plane is not None:
            height = back_project(smooth, K) @ plane[:3] + plane[3]
            foreground[t] |= on_plane & (smooth > 0) & (height > height_threshold)
        no_depth[t] = smooth <= 0
    return foreground, no_depth, plane is not None


def segment_episode(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, flow: np.ndarray,
                    params: SegmentParams = SegmentParams()) -> tuple[np.ndarray, dict]:
    """Masks (T+1, H, W) bool from rgb (T+1, H, W, 3) uint8, depth (T+1, H, W) metres, K (3, 3) and
    flow (T, H, W, 2) pixels."""
    seeds = motion_seeds(rgb, flow, params.motion_px, params.change_levels)
    depth_foregrounds, no_depth, plane_found = depth_foreground(depth_m, K, params)
    any_seed = seeds.any(axis=0)
    masks = np.zeros(seeds.shape, bool)
    for t in range(len(depth_m)):
        foreground = depth_foregrounds[t]
        # Motion speaks only where depth cannot (missing depth at silhouettes and thin parts):
        # estimated flow bleeds into the background around moving edges, and shadows move.
        # Only near what depth found: a shadow on a far floor without depth moves too.
        near = cv2.dilate(foreground.astype(np.uint8), _disk(params.seed_reach_px)) > 0
        foreground = (foreground | (seeds[t] & no_depth[t] & near)).astype(np.uint8)
        foreground = cv2.morphologyEx(foreground, cv2.MORPH_CLOSE, _disk(params.close_px))
        # Regions join through small gaps (a joint turning about its own axis barely moves).
        count, labels = cv2.connectedComponents(cv2.dilate(foreground, _disk(params.bridge_px)), connectivity=8)
        keep = np.zeros(count, bool)
        # A frame where nothing moved (a tiny command step) is seeded by the whole episode's motion.
        keep[np.unique(labels[seeds[t] if seeds[t].any() else any_seed])] = True
        keep[0] = False
        masks[t] = fill_holes(keep[labels] & (foreground > 0))
    info = {"plane_found": plane_found, "mean_mask_fraction": round(float(masks.mean()), 6),
            "frames_without_seeds": int((~seeds.any(axis=(1, 2))).sum())}
    return masks, info
