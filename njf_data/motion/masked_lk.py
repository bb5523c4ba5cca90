"""Lucas-Kanade with a weighted template: a point's window counts only its robot pixels.

Pyramidal Lucas-Kanade matches the whole square window around a point. On a thin link the window
also holds the table behind it, which does not move with the link, so the estimate falls short of
the link's motion (on poppy's square near the last pose it reports 0.73-0.85 of it). Weighting each
template pixel by how surely it shows the robot removes that pull: with the robot's mask at the
model's resolution, upsampled, the same frames read 0.95 of the motion and half the error
(docs/control-history.md, "A weighted template for the last millimetres").

Translation only, inverse compositional (Baker and Matthews): the template's gradients and its
weighted 2x2 normal matrix are computed once per template frame (:func:`weighted_templates`) and
each live frame costs one bicubic resampling of the windows per iteration (:func:`refine`). It
refines a start close to the answer, a pixel or two (pyramidal Lucas-Kanade's own estimate).
:func:`template_pyramid` and :func:`refine_pyramid` do the same coarse to fine, for a start further
off than a window's half-width: the weights keep the table out of every level.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class WeightedTemplates:
    """Windows around N points of one template frame: what :func:`refine` needs of them."""

    centres: np.ndarray      # (N, 2) template positions, pixels
    values: np.ndarray       # (N, w, w) template intensities
    weighted_grad_x: np.ndarray  # (N, w, w) the template's gradient times each pixel's weight in [0, 1]
    weighted_grad_y: np.ndarray  # (N, w, w)
    weights: np.ndarray      # (N, w, w) each pixel's weight in [0, 1]
    inverse_normal: np.ndarray  # (N, 2, 2) inverse of the weighted Gauss-Newton matrix
    usable: np.ndarray       # (N,) bool: enough weight and gradient in the window to solve for a shift
    offsets: tuple[np.ndarray, np.ndarray]  # (w, w) x and y offsets of a window's pixels


def _windows(image: np.ndarray, centres: np.ndarray, offsets: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(N, w, w) bicubic samples of ``image`` around each centre (bilinear ones pull a subpixel shift towards
    whole pixels); the border repeated outside."""
    ox, oy = offsets
    n, w = len(centres), ox.shape[0]
    map_x = (centres[:, 0, None, None] + ox[None]).reshape(n * w, w).astype(np.float32)
    map_y = (centres[:, 1, None, None] + oy[None]).reshape(n * w, w).astype(np.float32)
    return cv2.remap(image, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE).reshape(n, w, w)


def weighted_templates(gray: np.ndarray, weights: np.ndarray, centres: np.ndarray, radius: int = 6,
                       min_weight: float = 0.15) -> WeightedTemplates:
    """The windows of half-width ``radius`` around ``centres`` (N, 2) in the template frame ``gray``
    (h, w), each pixel weighted by ``weights`` (h, w). A window whose mean weight is under
    ``min_weight`` (a point at the robot's edge, or off it) is not usable."""
    image = np.ascontiguousarray(gray, dtype=np.float32)
    grad_x = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3) / 8.0  # / 8: intensity per pixel
    grad_y = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    steps = np.arange(-radius, radius + 1, dtype=np.float32)
    offsets = tuple(np.meshgrid(steps, steps))
    centres = np.asarray(centres, np.float64)
    values, gx, gy = (_windows(a, centres, offsets) for a in (image, grad_x, grad_y))
    w = _windows(np.ascontiguousarray(weights, dtype=np.float32), centres, offsets)
    normal = np.empty((len(centres), 2, 2))
    normal[:, 0, 0] = (w * gx * gx).sum((1, 2))
    normal[:, 0, 1] = normal[:, 1, 0] = (w * gx * gy).sum((1, 2))
    normal[:, 1, 1] = (w * gy * gy).sum((1, 2))
    # a window with (nearly) no texture in one direction cannot say where it moved along it
    usable = (w.mean(axis=(1, 2)) >= min_weight) & (np.linalg.det(normal) > 1e-6)
    inverse = np.linalg.inv(np.where(usable[:, None, None], normal, np.eye(2)))
    return WeightedTemplates(centres, values, w * gx, w * gy, w, inverse, usable, offsets)


def refine(templates: WeightedTemplates, live_gray: np.ndarray, start: np.ndarray, rows: np.ndarray | None = None,
           iterations: int = 10, tolerance_px: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Where the template windows ``rows`` (default all) lie in ``live_gray``, from ``start`` (R, 2):
    (positions (R, 2), converged (R,) bool). A window that is not usable, or whose estimate did not
    settle to ``tolerance_px`` within ``iterations``, or wandered more than its half-width from
    ``start``, is reported unconverged at its start."""
    rows = np.arange(len(templates.centres)) if rows is None else np.asarray(rows)
    live = np.ascontiguousarray(live_gray, dtype=np.float32)
    values, wgx, wgy = (a[rows] for a in (templates.values, templates.weighted_grad_x, templates.weighted_grad_y))
    inverse = templates.inverse_normal[rows]
    start = np.asarray(start, np.float64)
    position = start.copy()
    moving = templates.usable[rows].copy()
    settled = np.zeros(len(rows), bool)
    for _ in range(iterations):
        if not moving.any():
            break
        active = np.flatnonzero(moving)
        residual = _windows(live, position[active], templates.offsets) - values[active]
        b = np.stack([(wgx[active] * residual).sum((1, 2)), (wgy[active] * residual).sum((1, 2))], axis=-1)
        shift = np.einsum("nij,nj->ni", inverse[active], b)
        position[active] -= shift  # inverse compositional: the template's step, undone on the live side
        done = np.abs(shift).max(axis=1) < tolerance_px
        settled[active[done]] = True
        moving[active[done]] = False
    radius = float(templates.offsets[0].max())
    converged = settled & (np.linalg.norm(position - start, axis=1) <= radius)
    return np.where(converged[:, None], position, start), converged


def residuals(templates: WeightedTemplates, live_gray: np.ndarray, positions: np.ndarray,
              rows: np.ndarray | None = None) -> np.ndarray:
    """(R,) weighted RMS intensity difference between the template windows ``rows`` (default all) and
    ``live_gray`` at ``positions`` (R, 2): how well each window matches there, counting its robot
    pixels only. Infinite for a window with no weight."""
    rows = np.arange(len(templates.centres)) if rows is None else np.asarray(rows)
    live = np.ascontiguousarray(live_gray, dtype=np.float32)
    difference = _windows(live, np.asarray(positions, np.float64), templates.offsets) - templates.values[rows]
    weights = templates.weights[rows]
    total = weights.sum((1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(total > 0, np.sqrt((weights * difference ** 2).sum((1, 2)) / total), np.inf)


def template_pyramid(gray: np.ndarray, weights: np.ndarray, centres: np.ndarray, levels: int, radius: int = 6,
                     min_weight: float = 0.15) -> tuple[WeightedTemplates, ...]:
    """:func:`weighted_templates` at ``levels`` scales, finest first: each level the previous one's
    image and weights through ``cv2.pyrDown`` (half the size; pixel i there is pixel 2i here)."""
    image = np.ascontiguousarray(gray, dtype=np.float32)
    weight = np.ascontiguousarray(weights, dtype=np.float32)
    centres = np.asarray(centres, np.float64)
    pyramid = []
    for level in range(levels):
        pyramid.append(weighted_templates(image, weight, centres / 2 ** level, radius, min_weight))
        image, weight = cv2.pyrDown(image), cv2.pyrDown(weight)
    return tuple(pyramid)


# A coarse level only has to bring the next one within reach: fewer iterations, to a tenth of its own
# pixel (the finest level refines to 0.02). Half the cost of running every level as the finest.
COARSE_ITERATIONS = 8
COARSE_TOLERANCE_PX = 0.1


def refine_pyramid(pyramid: tuple[WeightedTemplates, ...], live_gray: np.ndarray, start: np.ndarray,
                   rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine` coarse to fine over :func:`template_pyramid`'s levels from ``start`` (R, 2),
    finest-level pixels: (positions (R, 2), converged (R,) bool at the finest level). A level that
    does not converge for a point hands its start on to the next finer one."""
    lives = [np.ascontiguousarray(live_gray, dtype=np.float32)]
    for _ in range(len(pyramid) - 1):
        lives.append(cv2.pyrDown(lives[-1]))
    position = np.asarray(start, np.float64) / 2 ** (len(pyramid) - 1)
    for level in reversed(range(1, len(pyramid))):
        position, _ = refine(pyramid[level], lives[level], position, rows, iterations=COARSE_ITERATIONS,
                             tolerance_px=COARSE_TOLERANCE_PX)
        position = position * 2.0
    return refine(pyramid[0], lives[0], position, rows)
