"""Calibration against the sim's ground truth: camera centre and rotation errors.

Both calibration/cameras.json and groundtruth/calibration/cameras.json are in the world frame
(the board's first pose), so they are compared directly, with no alignment: an error in how
the world frame was fixed counts too.
"""

from __future__ import annotations

import numpy as np

from njf_data.calibration.stage import CAMERAS_FILE, CAMERAS_SCHEMA
from njf_data.dataset import GROUNDTRUTH_DIR, Dataset
from njf_data.errors import NjfError
from njf_data.jsonio import read_json

GROUNDTRUTH_CAMERAS = f"{GROUNDTRUTH_DIR}/calibration/cameras.json"
GROUNDTRUTH_SCHEMA = "groundtruth-cameras.schema.json"


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle of the rotation between two 3x3 rotations, degrees."""
    cosine = (np.trace(a.T @ b) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def evaluate_calibration(dataset: Dataset) -> dict:
    """Per camera and median: centre error (mm), rotation error (deg), focal error (px), RMS (px)."""
    if not dataset.path(CAMERAS_FILE).is_file():
        raise NjfError(f"{dataset.root} has no {CAMERAS_FILE}; run `njf calibrate {dataset.root}` first")
    if not dataset.path(GROUNDTRUTH_CAMERAS).is_file():
        raise NjfError(f"{dataset.root} has no {GROUNDTRUTH_CAMERAS}; eval-calibration needs a sim capture "
                       "with a calibration session (njf capture sim)")
    estimated = read_json(dataset.path(CAMERAS_FILE), CAMERAS_SCHEMA)
    truth = {c["id"]: c for c in read_json(dataset.path(GROUNDTRUTH_CAMERAS), GROUNDTRUTH_SCHEMA)["cameras"]}
    cameras = []
    for camera in estimated["cameras"]:
        if camera["id"] not in truth:
            raise NjfError(f"camera {camera['id']} of {CAMERAS_FILE} is not in {GROUNDTRUTH_CAMERAS}; "
                           "calibrate this dataset again")
        true_pose = np.asarray(truth[camera["id"]]["world_from_camera"], float)
        pose = np.asarray(camera["world_from_camera"], float)
        true_K, K = np.asarray(truth[camera["id"]]["K"], float), np.asarray(camera["K"], float)
        cameras.append({
            "id": camera["id"],
            "center_error_mm": float(np.linalg.norm(pose[:3, 3] - true_pose[:3, 3]) * 1000),
            "rotation_error_deg": rotation_error_deg(pose[:3, :3], true_pose[:3, :3]),
            "focal_error_px": float(np.abs(np.diag(K)[:2] - np.diag(true_K)[:2]).max()),
            "principal_point_error_px": float(np.linalg.norm(K[:2, 2] - true_K[:2, 2])),
            "rms_reprojection_px": camera["reprojection_error_px"]["rms"],
        })
    centre = np.array([c["center_error_mm"] for c in cameras])
    rotation = np.array([c["rotation_error_deg"] for c in cameras])
    return {
        "cameras": cameras,
        "missing_cameras": [m["id"] for m in estimated["missing_cameras"]],
        "rms_reprojection_px": max(c["rms_reprojection_px"] for c in cameras),
        "median_center_error_mm": float(np.median(centre)),
        "max_center_error_mm": float(centre.max()),
        "median_rotation_error_deg": float(np.median(rotation)),
        "max_rotation_error_deg": float(rotation.max()),
    }
