"""Find the board's features in an image, to a small fraction of a pixel.

Tags are found and decoded by OpenCV's ``ArucoDetector``. Its corners, even with sub-pixel
refinement, sit ~0.3 px inside the tag on small tags (measured on ideal, area-sampled tag
images: ``cornerSubPix`` is biased on an L-shaped corner, and the contour method by half a
pixel diagonal). Calibration error grows with that bias, so the corners of a grid board are
refined here from the tag's edges instead: each side's edge is located along its normal to
sub-pixel precision (the centroid of the dark-to-bright gradient, which is unbiased for an
area-sampled or symmetrically blurred step), a line is fitted to each side, and each corner
is the intersection of its two sides. Perspective keeps straight edges straight, so this is
exact up to lens distortion, which over one small tag is negligible.

ChArUco chessboard corners are saddle points, for which ``cornerSubPix`` is unbiased; those
come from OpenCV's ``CharucoDetector`` as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from njf_data.calibration.board import Board

SIDE_SAMPLES = 24  # points per tag side where the edge is located
SIDE_SPAN = (0.15, 0.85)  # the stretch of each side used: near the corners the other side interferes
OFFSET_STEP_PX = 0.1  # resolution of the profile across the edge
REFINE_PASSES = 2  # the second pass samples around the lines of the first
MAX_CORNER_SHIFT_PX = 2.0  # a refinement moving a corner further than this is not trusted
MIN_TAG_SIDE_PX = 6.0  # smaller tags are too small to refine (and decode unreliably)


@dataclass(frozen=True)
class Detection:
    """The board's features found in one image: ``feature_ids`` (N,) and ``pixels`` (N, 2)."""

    feature_ids: np.ndarray
    pixels: np.ndarray
    tags_found: int
    tags_refined: int


def make_detector(board: Board) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # our start point for edge refinement
    return cv2.aruco.ArucoDetector(board.dictionary, params)


def detect_board(board: Board, grey: np.ndarray, detector: cv2.aruco.ArucoDetector | None = None) -> Detection:
    """Detect ``board`` in a uint8 grey image."""
    if board.kind == "charuco":
        return _detect_charuco(board, grey)
    detector = detector or make_detector(board)
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None or len(ids) == 0:
        return Detection(np.zeros(0, int), np.zeros((0, 2)), 0, 0)
    ids = ids.ravel()
    on_board = (ids >= board.first_tag_id) & (ids < board.first_tag_id + board.tag_count)
    corners = np.asarray(corners, np.float64).reshape(-1, 4, 2)[on_board]
    ids = ids[on_board]
    image = grey.astype(np.float32)
    kept_ids, kept_corners = [], []
    for tag_id, tag in zip(ids, corners):
        refined = refine_tag_corners(image, tag)
        if refined is not None:
            kept_ids.append(tag_id)
            kept_corners.append(refined)
    if not kept_ids:
        return Detection(np.zeros(0, int), np.zeros((0, 2)), len(ids), 0)
    feature_ids = board.feature_ids_of_tags(np.array(kept_ids)).ravel()
    return Detection(feature_ids, np.array(kept_corners).reshape(-1, 2), len(ids), len(kept_ids))


def _detect_charuco(board: Board, grey: np.ndarray) -> Detection:
    detector = cv2.aruco.CharucoDetector(board.cv_board)
    charuco_corners, charuco_ids, _, marker_ids = detector.detectBoard(grey)
    tags = 0 if marker_ids is None else len(marker_ids)
    if charuco_ids is None or len(charuco_ids) == 0:
        return Detection(np.zeros(0, int), np.zeros((0, 2)), tags, 0)
    return Detection(charuco_ids.ravel().astype(int), charuco_corners.reshape(-1, 2).astype(np.float64), tags, tags)


def refine_tag_corners(image: np.ndarray, corners: np.ndarray) -> np.ndarray | None:
    """Refine a tag's 4 corners (4, 2) from its edges in a float32 image; None if it cannot."""
    corners = np.asarray(corners, np.float64)
    side_px = np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)
    if side_px.min() < MIN_TAG_SIDE_PX:
        return None
    # Search across each edge within most of one tag cell (a tag is 8 cells across with its
    # border): inside lies the black border, outside the white gap, so the only dark-to-bright
    # step in the window is the tag's edge.
    half_width = float(np.clip(0.8 * side_px.min() / 8, 1.0, 3.0))
    start = corners
    for _ in range(REFINE_PASSES):
        lines = [_fit_side(image, start, side, half_width) for side in range(4)]
        if any(line is None for line in lines):
            return None
        refined = np.array([_intersect(lines[(k - 1) % 4], lines[k]) for k in range(4)])
        if not np.all(np.isfinite(refined)) or np.abs(refined - corners).max() > MAX_CORNER_SHIFT_PX:
            return None
        start = refined
    return start


def _fit_side(image: np.ndarray, corners: np.ndarray, side: int, half_width: float):
    """The line (point, unit direction) of a tag side's edge, or None if too little edge was found."""
    a, b = corners[side], corners[(side + 1) % 4]
    direction = (b - a) / np.linalg.norm(b - a)
    normal = np.array([direction[1], -direction[0]])
    if normal @ ((a + b) / 2 - corners.mean(axis=0)) < 0:
        normal = -normal  # point outwards, from the dark border to the white gap
    along = np.linspace(*SIDE_SPAN, SIDE_SAMPLES)
    offsets = np.arange(-half_width, half_width + 1e-9, OFFSET_STEP_PX)
    base = a + along[:, None] * (b - a)  # (S, 2)
    points = base[:, None, :] + offsets[None, :, None] * normal  # (S, O, 2)
    profile = cv2.remap(image, points[..., 0].astype(np.float32), points[..., 1].astype(np.float32),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    gradient = np.diff(profile, axis=1)  # (S, O-1), at the midpoints of the offsets
    mid_offsets = (offsets[:-1] + offsets[1:]) / 2
    # Only the dark-to-bright step counts; small values are noise that would pull the
    # centroid towards the window's centre.
    strongest = gradient.max(axis=1, keepdims=True)
    weight = np.where(gradient > 0.2 * strongest, gradient, 0.0)
    total = weight.sum(axis=1)
    contrast = profile.max(axis=1) - profile.min(axis=1)
    valid = (total > 0) & (contrast > 0.25 * np.median(contrast)) & (contrast > 10)
    if valid.sum() < SIDE_SAMPLES // 3:
        return None
    edge_offset = (weight * mid_offsets).sum(axis=1)[valid] / total[valid]
    edge_points = base[valid] + edge_offset[:, None] * normal
    return _fit_line(edge_points)


def _fit_line(points: np.ndarray):
    """Total least squares line through points (N, 2), dropping gross outliers once."""
    for _ in range(2):
        centre = points.mean(axis=0)
        _, _, vt = np.linalg.svd(points - centre)
        direction = vt[0]
        distance = np.abs((points - centre) @ np.array([-direction[1], direction[0]]))
        keep = distance <= max(3 * 1.4826 * np.median(distance), 0.05)
        if keep.all() or keep.sum() < 4:
            break
        points = points[keep]
    return centre, direction


def _intersect(line1, line2) -> np.ndarray:
    (p1, d1), (p2, d2) = line1, line2
    matrix = np.array([d1, -d2]).T
    if abs(np.linalg.det(matrix)) < 1e-9:
        return np.full(2, np.nan)
    s, _ = np.linalg.solve(matrix, p2 - p1)
    return p1 + s * d1
