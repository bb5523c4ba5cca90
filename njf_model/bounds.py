"""Where the robot can be: an axis-aligned box in the world, and each ray's stretch inside it.

The field is only worth sampling where the robot may stand. Training finds the box from the
training shards themselves (no ground truth): the robot masks' pixels with valid depth are
lifted into the world through each camera, and robust quantiles per axis, padded by a margin,
bound them. Every ray is then sampled between its entry into and exit from the box, a few
tens of centimetres instead of the whole near-far range, so the same samples are several
times denser where the surface is; a ray that misses the box sees nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from njf_data.errors import NjfError
from njf_data.shards import ShardIndex
from njf_data.shards.loader import to_tensors
from njf_model.cameras import project
from njf_model.shapes import Float, Tensor, shaped


def _seen_as_robot(points: np.ndarray, masks: np.ndarray, K: np.ndarray, pose: np.ndarray, source: int) -> np.ndarray:
    """Per world point (N, 3) lifted from camera ``source``: the share of the other cameras it projects
    into whose robot mask (dilated by a pixel, for resampling and calibration error) covers it; 0 where
    no other camera sees it."""
    height, width = masks.shape[1:]
    votes, seen = np.zeros(len(points)), np.zeros(len(points))
    for c in range(masks.shape[0]):
        if c == source:
            continue
        dilated = cv2.dilate(masks[c].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        pixels, z = (v.numpy() for v in project(torch.from_numpy(points), torch.from_numpy(K[c]),
                                                torch.from_numpy(pose[c])))
        col, row = np.round(pixels[:, 0]), np.round(pixels[:, 1])
        inside = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        seen += inside
        votes[inside] += dilated[row[inside].astype(int), col[inside].astype(int)]
    return votes / np.maximum(seen, 1)


def robot_box(samples, *, quantile: float = 0.005, margin_m: float = 0.03, points_per_image: int = 2000,
              agreement: float = 0.8, seed: int = 0) -> tuple[list[float], list[float]]:
    """(low, high) world corners of the box holding the robot pixels of ``samples`` (loader dicts).

    Masks carry wrong pixels, and a robot pixel at a silhouette often has the depth of what lies
    behind it: lifted, such a pixel lands metres away, where the other cameras see no robot. So a
    lifted point counts only if at least ``agreement`` of the other cameras that see it see robot
    there (the visual hull; with one camera every point counts), and the ``quantile`` of the kept
    points on either side of each axis ignores the few wrong ones left.
    """
    points = _lifted_robot_points(samples, points_per_image=points_per_image, agreement=agreement, seed=seed)
    return _box_of(points, quantile, margin_m)


def _lifted_robot_points(samples, *, points_per_image: int = 2000, agreement: float = 0.8, seed: int = 0
                         ) -> np.ndarray:
    """(N, 3) world points of the samples' robot pixels that the visual hull keeps (see robot_box)."""
    rng = np.random.default_rng(seed)
    lifted = []
    for sample in samples:
        depth, mask = sample["depth"].numpy(), sample["mask"].numpy()
        K, pose = sample["K"].numpy().astype(np.float64), sample["world_from_camera"].numpy().astype(np.float64)
        for c in range(depth.shape[0]):
            ys, xs = np.nonzero(mask[c] & (depth[c] > 0))
            if len(xs) > points_per_image:
                keep = rng.choice(len(xs), points_per_image, replace=False)
                ys, xs = ys[keep], xs[keep]
            z = depth[c][ys, xs].astype(np.float64)
            camera = np.stack([(xs - K[c, 0, 2]) / K[c, 0, 0] * z, (ys - K[c, 1, 2]) / K[c, 1, 1] * z, z], -1)
            points = camera @ pose[c, :3, :3].T + pose[c, :3, 3]
            if depth.shape[0] > 1:
                points = points[_seen_as_robot(points, mask, K, pose, c) >= agreement]
            lifted.append(points)
    points = np.concatenate(lifted) if lifted else np.zeros((0, 3))
    if len(points) < 10:
        raise NjfError("the shards' robot masks hold too few pixels with valid depth to bound the robot; "
                       "check the segment stage (`njf eval-motion`) or give --set robot_box=false")
    return points


def _box_of(points: np.ndarray, quantile: float, margin_m: float) -> tuple[list[float], list[float]]:
    low = np.quantile(points, quantile, axis=0) - margin_m
    high = np.quantile(points, 1 - quantile, axis=0) + margin_m
    return low.tolist(), high.tolist()


def robot_boxes_from_shards(indexes: ShardIndex | Sequence[ShardIndex], quantiles: Sequence[float], *,
                            count: int = 48, margin_m: float = 0.03) -> list[tuple[list[float], list[float]]]:
    """One robot box per quantile, from ``count`` training samples spread evenly over one or several
    shard sets (the same on every rank); the samples are read and lifted once for all of them."""
    indexes = [indexes] if isinstance(indexes, ShardIndex) else list(indexes)
    train = [(index, e) for index in indexes for e in index.index["samples"]
             if index.index["shards"][e["shard"]]["split"] == "train"]
    chosen = train[::max(1, len(train) // count)][:count]
    points = _lifted_robot_points([to_tensors(index.read(e["episode"], e["step"])) for index, e in chosen])
    return [_box_of(points, quantile, margin_m) for quantile in quantiles]


@shaped
def ray_bounds(origins: Float[Tensor, "*batch R 3"], directions: Float[Tensor, "*batch R 3"],
               box: tuple[Tensor, Tensor] | None, near: float, far: float
               ) -> tuple[Float[Tensor, "*batch R"], Float[Tensor, "*batch R"], Tensor]:
    """(entry, exit, hit) ray parameters of each ray's stretch inside ``box`` (low, high world
    corners) and [near, far]; without a box, every ray spans [near, far] and hits.

    The slab method: the intersection of the three intervals where the ray lies between each
    pair of planes. A ray that misses gets a tiny interval at ``near`` and ``hit`` False.
    """
    shape = origins.shape[:-1]
    if box is None:
        return torch.full(shape, float(near)), torch.full(shape, float(far)), torch.ones(shape, dtype=torch.bool)
    low, high = box
    safe = torch.where(directions.abs() < 1e-9, torch.full_like(directions, 1e-9), directions)
    t_low, t_high = (low - origins) / safe, (high - origins) / safe
    entry = torch.minimum(t_low, t_high).amax(-1).clamp(min=near)
    exit_ = torch.maximum(t_low, t_high).amin(-1).clamp(max=far)
    hit = exit_ > entry + 1e-3
    entry = torch.where(hit, entry, torch.full_like(entry, near))
    exit_ = torch.where(hit, exit_, entry + 1e-3)
    return entry, exit_, hit
