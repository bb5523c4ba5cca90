"""The robot box from the training masks."""

from __future__ import annotations

import numpy as np
import torch

from njf_model.bounds import robot_box


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_from_camera of a camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], -1)
    pose[:3, 3] = eye
    return pose


K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 128, 96
CUBE_LOW, CUBE_HIGH = np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.05, 0.1])


def _cube_views(eyes: list[np.ndarray]) -> dict:
    """Depth and mask images of a 10 cm cube, ray-cast into cameras at ``eyes``."""
    depth, mask, poses = [], [], []
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    for eye in eyes:
        pose = _look_at(eye, np.array([0.0, 0.0, 0.05]))
        directions = np.stack([(xx - K[0, 2]) / K[0, 0], (yy - K[1, 2]) / K[1, 1], np.ones_like(xx)], -1)
        world = directions @ pose[:3, :3].T
        safe = np.where(np.abs(world) < 1e-9, 1e-9, world)
        t0, t1 = (CUBE_LOW - eye) / safe, (CUBE_HIGH - eye) / safe
        entry, exit_ = np.minimum(t0, t1).max(-1), np.maximum(t0, t1).min(-1)
        hit = exit_ > entry
        depth.append(np.where(hit, entry, 0.0).astype(np.float32))  # t is the z-depth: directions have z = 1
        mask.append(hit)
        poses.append(pose)
    return {"depth": torch.tensor(np.stack(depth)), "mask": torch.tensor(np.stack(mask)),
            "K": torch.tensor(np.stack([K] * len(eyes))), "world_from_camera": torch.tensor(np.stack(poses))}


EYES = [np.array([0.6, 0.0, 0.3]), np.array([0.0, 0.6, 0.3]), np.array([-0.45, -0.45, 0.35])]


def test_the_box_bounds_the_robot_and_ignores_mask_pixels_the_other_cameras_do_not_see_as_robot() -> None:
    views = _cube_views(EYES)
    low, high = robot_box([views], margin_m=0.0, quantile=0.0)
    assert np.allclose(low, CUBE_LOW, atol=0.01) and np.allclose(high, CUBE_HIGH, atol=0.01)
    # A silhouette pixel of camera 0 given the depth of the floor far behind the cube: lifted, it lies
    # where no other camera sees robot, so the box must not grow to hold it.
    wrong = dict(views)
    wrong["mask"], wrong["depth"] = views["mask"].clone(), views["depth"].clone()
    wrong["mask"][0, 5, 5], wrong["depth"][0, 5, 5] = True, 1.5
    low, high = robot_box([wrong], margin_m=0.0, quantile=0.0)
    assert np.allclose(low, CUBE_LOW, atol=0.01) and np.allclose(high, CUBE_HIGH, atol=0.01)
