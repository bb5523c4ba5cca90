"""What a calibration says about itself: cameras.json, the per-camera table and the pictures.

Per camera, as multical and Kalibr report it: the views and corners used, the outliers
rejected, and the reprojection error's RMS with quantiles, so a user can trust or reject a
camera at a glance. The pictures: every used corner of one frame per camera, detected
(green) and reprojected (red), with the error drawn 20 times larger (yellow); and the rig
from above and from the side with the board's first pose.
"""

from __future__ import annotations

import cv2
import numpy as np

from njf_data.calibration.board import Board, world_from_board_first_pose
from njf_data.calibration.solve import CalibrationResult, CameraResult

ERROR_MAGNIFICATION = 20
RIG_IMAGE_SIZE = (900, 700)  # width, height of the rig pictures
QUANTILES = {"median": 50, "p90": 90, "p99": 99, "max": 100}


def error_stats(errors_px: np.ndarray) -> dict:
    """RMS, mean and quantiles of reprojection errors (pixels)."""
    if len(errors_px) == 0:
        return {"rms": 0.0, "mean": 0.0, **{name: 0.0 for name in QUANTILES}}
    stats = {"rms": float(np.sqrt(np.mean(errors_px ** 2))), "mean": float(np.mean(errors_px))}
    stats.update({name: float(np.percentile(errors_px, q)) for name, q in QUANTILES.items()})
    return {key: round(value, 5) for key, value in stats.items()}


def cameras_document(result: CalibrationResult, board_spec: dict, refine_intrinsics: bool) -> dict:
    """The content of calibration/cameras.json (schemas/cameras.schema.json)."""
    cameras = []
    for camera in result.cameras:
        cameras.append({
            "id": camera.camera_id, "width": camera.width, "height": camera.height,
            "K": camera.K.tolist(), "distortion": camera.distortion.tolist(), "distortion_model": "plumb_bob",
            "intrinsics_source": "refined" if refine_intrinsics else "capture",
            "world_from_camera": camera.world_from_camera.tolist(),
            "views_used": camera.views_used, "corners_used": camera.corners_used,
            "outliers_rejected": camera.outliers_rejected,
            "reprojection_error_px": error_stats(camera.errors_px),
        })
    everything = np.concatenate([c.errors_px for c in result.cameras])
    worst = max(cameras, key=lambda c: c["reprojection_error_px"]["rms"])
    return {
        "world_frame": "board",
        "board": board_spec,
        "cameras": cameras,
        "missing_cameras": [{"id": i, "reason": why} for i, why in result.missing.items()],
        "board_poses": [{"view": v, "world_from_board": pose.tolist()} for v, pose in sorted(result.world_from_board.items())],
        "summary": {
            "cameras": len(cameras), "board_poses": len(result.world_from_board),
            "corners_used": int(len(everything)),
            "outliers_rejected": int(sum(c.outliers_rejected for c in result.cameras)),
            "rms_reprojection_px": worst["reprojection_error_px"]["rms"], "worst_camera": worst["id"],
            "rms_all_px": round(float(np.sqrt(np.mean(everything ** 2))), 5),
            "board_scale_from_depth": (None if result.board_scale_from_depth is None
                                       else round(result.board_scale_from_depth, 5)),
            "iterations": result.iterations,
        },
    }


def table_rows(document: dict) -> list[list[str]]:
    """One row per camera for the terminal table (errors in px)."""
    rows = []
    for c in document["cameras"]:
        e = c["reprojection_error_px"]
        rows.append([c["id"], str(c["views_used"]), str(c["corners_used"]), str(c["outliers_rejected"]),
                     f"{e['rms']:.3f}", f"{e['median']:.3f}", f"{e['p90']:.3f}", f"{e['max']:.3f}"])
    return rows


TABLE_HEADER = ["camera", "views", "corners", "outliers", "rms px", "median px", "p90 px", "max px"]


def draw_reprojection(grey: np.ndarray, camera: CameraResult, board: Board, result: CalibrationResult,
                      view: int | None) -> np.ndarray:
    """The camera's frame with its used corners of ``view``: detected, reprojected, error x20."""
    picture = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    scale = 2  # drawn at twice the size so sub-pixel offsets and labels are legible
    picture = cv2.resize(picture, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    used = [(ids, pixels) for cam, v, ids, pixels in result.groups if cam == camera.camera_id and v == view]
    label = f"{camera.camera_id}  rms {np.sqrt(np.mean(camera.errors_px ** 2)):.3f} px  (error x{ERROR_MAGNIFICATION})"
    if used and view in result.world_from_board:
        ids, detected = used[0]
        camera_from_board = np.linalg.inv(camera.world_from_camera) @ result.world_from_board[view]
        rvec = cv2.Rodrigues(camera_from_board[:3, :3])[0]
        projected = cv2.projectPoints(board.object_points[ids], rvec, camera_from_board[:3, 3], camera.K,
                                      camera.distortion)[0].reshape(-1, 2)
        for d, p in zip(detected, projected):
            d_px, p_px = _pt((d + 0.5) * scale - 0.5), _pt((p + 0.5) * scale - 0.5)
            tip = _pt(((d + (p - d) * ERROR_MAGNIFICATION) + 0.5) * scale - 0.5)
            cv2.line(picture, d_px, tip, (0, 220, 255), 1, cv2.LINE_AA)
            cv2.circle(picture, d_px, 3, (0, 200, 0), 1, cv2.LINE_AA)
            cv2.drawMarker(picture, p_px, (0, 0, 255), cv2.MARKER_CROSS, 6, 1, cv2.LINE_AA)
    else:
        label += "  (no corners of this view were used)"
    cv2.putText(picture, label, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(picture, label, (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 1, cv2.LINE_AA)
    return picture


def _pt(xy: np.ndarray) -> tuple[int, int]:
    return int(round(float(xy[0]))), int(round(float(xy[1])))


def draw_rig(result: CalibrationResult, board: Board, view: str) -> np.ndarray:
    """The rig seen from above (``top``: world x right, y up) or the side (``side``: x right, z up)."""
    axes = (0, 1) if view == "top" else (0, 2)
    width, height = RIG_IMAGE_SIZE
    picture = np.full((height, width, 3), 255, np.uint8)
    outline = _board_outline(board) @ world_from_board_first_pose(board.spec)[:3, :3].T
    outline += world_from_board_first_pose(board.spec)[:3, 3]
    centres = np.array([c.world_from_camera[:3, 3] for c in result.cameras])
    length = 0.25 * np.ptp(centres[:, axes], axis=0).max() if len(centres) > 1 else 0.1
    tips = np.array([c.world_from_camera[:3, 3] + length * c.world_from_camera[:3, 2] for c in result.cameras])
    extent = np.vstack([centres, tips, outline])[:, axes]
    low, high = extent.min(axis=0), extent.max(axis=0)
    pixels_per_m = 0.85 * min(width / max(high[0] - low[0], 1e-6), height / max(high[1] - low[1], 1e-6))
    middle = (low + high) / 2

    def to_px(points: np.ndarray) -> np.ndarray:
        xy = (np.atleast_2d(points)[:, axes] - middle) * pixels_per_m
        return np.stack([width / 2 + xy[:, 0], height / 2 - xy[:, 1]], axis=1).round().astype(np.int32)

    cv2.polylines(picture, [to_px(outline)], True, (120, 120, 120), 2, cv2.LINE_AA)
    origin = to_px(np.zeros(3))[0]
    for axis, colour in ((0, (0, 0, 255)), (1, (0, 160, 0)), (2, (255, 0, 0))):
        if axis in axes:
            end = to_px(np.eye(3)[axis] * length * 0.5)[0]
            cv2.arrowedLine(picture, tuple(origin), tuple(end), colour, 2, cv2.LINE_AA, tipLength=0.15)
    for camera, centre, tip in zip(result.cameras, to_px(centres), to_px(tips)):
        cv2.line(picture, tuple(centre), tuple(tip), (200, 120, 0), 1, cv2.LINE_AA)
        cv2.circle(picture, tuple(centre), 5, (200, 120, 0), -1, cv2.LINE_AA)
        cv2.putText(picture, camera.camera_id, (int(centre[0]) + 7, int(centre[1]) - 7), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5, (40, 40, 40), 1, cv2.LINE_AA)
    names = "x right, y up (seen from above)" if view == "top" else "x right, z up (seen from the side)"
    cv2.putText(picture, f"rig, world frame: {names}; grey: board at its first pose", (10, 24),
                cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return picture


def _board_outline(board: Board) -> np.ndarray:
    """The four outer corners of the board's features, board object frame."""
    points = board.object_points
    low, high = points.min(axis=0), points.max(axis=0)
    return np.array([[low[0], low[1], 0], [high[0], low[1], 0], [high[0], high[1], 0], [low[0], high[1], 0]])
