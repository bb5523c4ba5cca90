"""The camera rig: pinhole cameras on a hemisphere around the robot.

Conventions (docs/conventions): OpenCV optical frame (+x right, +y down, +z forward), the
centre of the top-left pixel is (0, 0), K in pixels; `world_from_camera` maps points in the
camera frame to the world (board) frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import SimScene

D415_COLOR_FOVY_DEG = 42.0  # RealSense D415 colour camera, vertical field of view
GOLDEN_ANGLE = np.pi * (3 - np.sqrt(5))


@dataclass(frozen=True)
class Camera:
    """A pinhole camera without distortion.

    `K` (3, 3) pixels; `world_from_camera` (4, 4), camera frame = OpenCV optical frame.
    """

    id: str
    width: int
    height: int
    K: np.ndarray
    world_from_camera: np.ndarray

    @property
    def camera_from_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_from_camera)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) -> (pixels (..., 2), z-depth along the optical axis (...,))."""
        camera_from_world = self.camera_from_world
        points = points_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
        z = points[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            normalised = points[..., :2] / z[..., None]
        pixels = normalised * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
        return pixels, z

    def lift(self, pixels: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) at z-depths (N,) along the optical axis -> world points (N, 3); project's inverse."""
        z = np.asarray(z, np.float64)
        points = np.stack([(pixels[:, 0] - self.K[0, 2]) / self.K[0, 0] * z,
                           (pixels[:, 1] - self.K[1, 2]) / self.K[1, 1] * z, z], axis=1)
        return points @ self.world_from_camera[:3, :3].T + self.world_from_camera[:3, 3]

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera at another resolution (K scaled exactly, pixel centres kept)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (self.K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * sy - 0.5
        return Camera(self.id, width, height, K, self.world_from_camera.copy())


def intrinsics_from_fovy(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """K (3, 3) of a centred pinhole with square pixels and vertical field of view fovy."""
    focal = (height / 2) / np.tan(np.radians(fovy_deg) / 2)
    return np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """world_from_camera (4, 4) of an OpenCV camera at `eye` looking at `target`, world z up."""
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight down or up: any right will do
        right = np.cross(forward, (0.0, 1.0, 0.0))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


def hemisphere_directions(count: int, min_elevation_deg: float = 15.0,
                          max_elevation_deg: float = 65.0) -> np.ndarray:
    """(count, 3) unit vectors on a golden spiral, evenly spread in azimuth and in
    sin(elevation) between the two elevations (so equal areas of the band get equal cameras)."""
    low, high = np.sin(np.radians([min_elevation_deg, max_elevation_deg]))
    heights = low + (high - low) * (np.arange(count) + 0.5) / count
    azimuths = GOLDEN_ANGLE * np.arange(count)
    ring = np.sqrt(1 - heights ** 2)
    return np.stack([ring * np.cos(azimuths), ring * np.sin(azimuths), heights], axis=1)


def make_rig(scene: SimScene, count: int = 12, width: int = 640, height: int = 480, *,
             fovy_deg: float = D415_COLOR_FOVY_DEG, fill: float = 0.9,
             min_elevation_deg: float = 15.0, max_elevation_deg: float = 65.0) -> list[Camera]:
    """`count` cameras on a hemisphere around the robot, all looking at its centre.

    Each camera's distance is the closest at which the robot's bounding box over its range
    of motion projects within the central `fill` of the image, so the robot stays in view in
    every pose and fills the frame. Ids are "cam00", "cam01", ...
    """
    centre = (scene.bounds_min + scene.bounds_max) / 2
    corners = np.array([[x, y, z] for x in (scene.bounds_min[0], scene.bounds_max[0])
                        for y in (scene.bounds_min[1], scene.bounds_max[1])
                        for z in (scene.bounds_min[2], scene.bounds_max[2])])
    radius = np.linalg.norm(scene.bounds_max - scene.bounds_min) / 2
    K = intrinsics_from_fovy(width, height, fovy_deg)
    cameras = []
    for index, direction in enumerate(hemisphere_directions(count, min_elevation_deg, max_elevation_deg)):
        def camera_at(distance):
            eye = centre + distance * direction
            return Camera(f"cam{index:02d}", width, height, K.copy(), look_at(eye, centre))

        def frames_box(camera):
            pixels, z = camera.project(corners)
            offset = np.abs(pixels - K[:2, 2]) / (np.array([width, height]) / 2)
            return bool(np.all(z > 0) and offset.max() <= fill)

        near, far = radius * 1.01, radius * 20  # bisection: box fits at `far`, not at `near`
        for _ in range(40):
            middle = (near + far) / 2
            near, far = (near, middle) if frames_box(camera_at(middle)) else (middle, far)
        cameras.append(camera_at(far))
    return cameras
