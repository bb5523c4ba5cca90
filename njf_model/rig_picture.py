"""A picture of a calibrated rig: every camera's frustum around the robot, drawn with OpenCV.

The rig is seen by a virtual camera from above and to the side (so heights and the ring of
cameras both show); each camera is a pyramid from its centre to its image corners at a fixed
depth, labelled with its id and coloured by its RMS reprojection error. The robot stands where
the cameras look: the point closest to all their optical axes, marked with the world axes
(x red, y green, z blue) at the board's origin.
"""

from __future__ import annotations

import cv2
import numpy as np

SIZE = (900, 620)  # width, height of the picture
GOOD_RMS_PX = 0.3  # the calibration target (issue 4): cameras under it are drawn green


def look_at_point(centres: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """(3,) the point nearest (least squares) to the lines centre_i + t axis_i."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c, a in zip(centres, axes):
        projector = np.eye(3) - np.outer(a, a)
        A += projector
        b += projector @ c
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _viewer(target: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, f): a virtual pinhole looking at ``target`` from 35 degrees up, far enough to see every camera."""
    radius = max(np.linalg.norm(centres - target, axis=1).max(), 0.05)
    elevation, azimuth = np.radians(35), np.radians(-60)
    direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    eye = target + 2.4 * radius * direction
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: the viewer's x, y, z axes in the world
    return R, -R @ eye, 0.75 * SIZE[0]


def _projector(R: np.ndarray, t: np.ndarray, f: float):
    def project(points: np.ndarray) -> np.ndarray:
        camera = points @ R.T + t
        pixels = f * camera[:, :2] / np.maximum(camera[:, 2:], 1e-6) + np.array(SIZE) / 2
        return np.round(pixels).astype(np.int32)
    return project


def _rms_colour(rms: float | None) -> tuple[int, int, int]:
    """BGR: green under the target, orange up to twice it, red beyond."""
    if rms is None:
        return (120, 120, 120)
    return (60, 160, 40) if rms < GOOD_RMS_PX else (0, 140, 255) if rms < 2 * GOOD_RMS_PX else (40, 40, 220)


def draw_rig(cameras: list[dict]) -> np.ndarray:
    """BGR uint8 picture of cameras.json's ``cameras`` (K, width, height, world_from_camera, errors)."""
    picture = np.full((SIZE[1], SIZE[0], 3), 255, np.uint8)
    poses = np.array([c["world_from_camera"] for c in cameras], float)
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    target = look_at_point(centres, axes) if len(cameras) > 1 else centres[0] + axes[0]
    project = _projector(*_viewer(target, centres))
    depth = 0.25 * float(np.median(np.linalg.norm(centres - target, axis=1)))

    ground = 1.3 * max(np.abs(centres[:, :2] - target[:2]).max(), 0.05)
    for value in np.linspace(-ground, ground, 9):  # a floor grid at z = 0 for depth cues
        for a, b in (((value, -ground), (value, ground)), ((-ground, value), (ground, value))):
            line = project(np.array([[target[0] + a[0], target[1] + a[1], 0], [target[0] + b[0], target[1] + b[1], 0]]))
            cv2.line(picture, tuple(line[0]), tuple(line[1]), (225, 225, 225), 1, cv2.LINE_AA)
    axis_length = 0.5 * depth
    origin = project(np.zeros((1, 3)))[0]
    for k, colour in enumerate(((40, 40, 220), (40, 170, 40), (220, 90, 30))):
        tip = project(np.eye(3)[k:k + 1] * axis_length)[0]
        cv2.arrowedLine(picture, tuple(origin), tuple(tip), colour, 2, cv2.LINE_AA, tipLength=0.2)
    spot = project(target[None])[0]
    foot = project(np.array([[target[0], target[1], 0.0]]))[0]
    cv2.line(picture, tuple(foot), tuple(spot), (0, 0, 0), 1, cv2.LINE_AA)
    cv2.drawMarker(picture, tuple(spot), (0, 0, 0), cv2.MARKER_TILTED_CROSS, 16, 2, cv2.LINE_AA)

    order = np.argsort(-np.linalg.norm(centres - (target + 10 * (centres.mean(0) - target)), axis=1))
    for i in order:  # far cameras first, so near ones are drawn over them
        camera = cameras[i]
        K, pose = np.array(camera["K"], float), poses[i]
        w, h = camera["width"], camera["height"]
        corners = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float)
        rays = corners @ np.linalg.inv(K).T * depth
        points = np.vstack([pose[:3, 3], rays @ pose[:3, :3].T + pose[:3, 3]])
        pixels = project(points)
        colour = _rms_colour((camera.get("reprojection_error_px") or {}).get("rms"))
        cv2.fillPoly(picture, [pixels[1:]], tuple(int(0.25 * c + 0.75 * 255) for c in colour), cv2.LINE_AA)
        for corner in pixels[1:]:
            cv2.line(picture, tuple(pixels[0]), tuple(corner), colour, 1, cv2.LINE_AA)
        cv2.polylines(picture, [pixels[1:]], True, colour, 2, cv2.LINE_AA)
        cv2.circle(picture, tuple(pixels[0]), 4, colour, -1, cv2.LINE_AA)
        cv2.putText(picture, camera["id"], (int(pixels[0][0]) + 6, int(pixels[0][1]) - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (30, 30, 30), 1, cv2.LINE_AA)

    label = (int(spot[0]) + 12, int(spot[1]) + 4)  # drawn last, over the frusta, on a white box
    (tw, th), _ = cv2.getTextSize("robot", cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    cv2.rectangle(picture, (label[0] - 3, label[1] - th - 3), (label[0] + tw + 3, label[1] + 4), (255, 255, 255), -1)
    cv2.putText(picture, "robot", label, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    legend = [("camera RMS < 0.3 px", _rms_colour(0.1)), ("0.3-0.6 px", _rms_colour(0.4)),
              (">= 0.6 px", _rms_colour(1.0))]
    cv2.putText(picture, "calibrated rig, world frame (x red, y green, z blue); frusta drawn "
                f"{depth * 100:.0f} cm deep; robot: where the optical axes meet", (12, 24), cv2.FONT_HERSHEY_SIMPLEX,
                0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for n, (text, colour) in enumerate(legend):
        y = SIZE[1] - 16 - 20 * (len(legend) - 1 - n)
        cv2.rectangle(picture, (12, y - 10), (26, y + 2), colour, -1)
        cv2.putText(picture, text, (34, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return picture
