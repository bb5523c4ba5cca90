"""Resampling captures to the training resolution, each kind of image the way it must be.

Scale factor s = new size / old size, the same on both axes (640x480 -> 128x96 is s = 0.2).
Pixel centres stay aligned (docs/conventions.md): the centre of new pixel u' sits at old
coordinate (u' + 0.5) / s - 0.5.

- RGB: area averaging, like a lower-resolution sensor.
- Depth: never averaged across an edge, which would invent surfaces between foreground and
  background. With an integer factor, each new pixel takes the median of the valid depths
  in its block (a real sample, robust to noise); otherwise the sample at its centre. Given the
  regions (the robot mask), the median is over the samples of the centre sample's region only,
  so that a pixel the mask calls robot has the robot's depth: over all of a silhouette pixel's
  block the median can be the background's.
- Flow and masks: the sample at the new pixel's centre, which is what a renderer predicts
  for that pixel's ray; flow vectors are multiplied by s.
"""

from __future__ import annotations

import cv2
import numpy as np


def scale_factor(old_size: tuple[int, int], new_size: tuple[int, int]) -> float:
    """The common factor of (width, height) -> (width, height); refuses a change of aspect ratio."""
    sx, sy = new_size[0] / old_size[0], new_size[1] / old_size[1]
    if abs(sx - sy) > 1e-9:
        raise ValueError(f"resizing {old_size[0]}x{old_size[1]} to {new_size[0]}x{new_size[1]} changes the aspect "
                         "ratio; choose a resolution with the same ratio")
    return sx


def scale_intrinsics(K: np.ndarray, s: float) -> np.ndarray:
    """K of the resized image, exactly: focal lengths times s, centres kept aligned."""
    scaled = np.asarray(K, dtype=np.float64).copy()
    scaled[0, 0] *= s
    scaled[1, 1] *= s
    scaled[0, 1] *= s
    scaled[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    scaled[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return scaled


def _centre_indices(old: int, new: int) -> np.ndarray:
    s = new / old
    return np.clip(np.round((np.arange(new) + 0.5) / s - 0.5).astype(int), 0, old - 1)


def _integer_factor(old_size: tuple[int, int], new_size: tuple[int, int]) -> int | None:
    f = old_size[0] // new_size[0]
    return f if f * new_size[0] == old_size[0] and f * new_size[1] == old_size[1] else None


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (h, w, 3) uint8 for size (w, h)."""
    if rgb.shape[1::-1] == tuple(size):
        return rgb.copy()
    return cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA)


def resize_depth(depth: np.ndarray, size: tuple[int, int], regions: np.ndarray | None = None) -> np.ndarray:
    """(H, W) metres (0 = invalid) -> (h, w) metres, without mixing surfaces. ``regions`` (H, W), e.g. the
    robot mask: each new pixel's median is taken over the samples of its centre sample's region (the
    sample :func:`resize_nearest` gives the mask), 0 where that region has no valid depth in the block."""
    height, width = depth.shape
    if (width, height) == tuple(size):
        return depth.copy()
    factor = _integer_factor((width, height), size)
    if factor is None or factor == 1:
        return depth[np.ix_(_centre_indices(height, size[1]), _centre_indices(width, size[0]))].copy()

    def to_blocks(image: np.ndarray) -> np.ndarray:
        return image.reshape(size[1], factor, size[0], factor).transpose(0, 2, 1, 3).reshape(size[1], size[0], -1)

    blocks = to_blocks(depth)
    valid = blocks > 0
    if regions is not None:
        if np.shape(regions) != depth.shape:
            raise ValueError(f"regions of shape {np.shape(regions)} for a depth image of shape {depth.shape}")
        centre = resize_nearest(regions, size)
        valid &= to_blocks(np.asarray(regions)) == centre[..., None]
    ordered = np.sort(np.where(valid, blocks, np.inf), axis=-1)  # invalid samples sort last
    count = valid.sum(axis=-1)
    median = np.take_along_axis(ordered, np.maximum(count - 1, 0)[..., None] // 2, axis=-1)[..., 0]
    return np.where(count > 0, median, 0).astype(depth.dtype)


def resize_nearest(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, ...) -> (h, w, ...) taking each new pixel's centre sample (masks, segmentation)."""
    height, width = image.shape[:2]
    return image[np.ix_(_centre_indices(height, size[1]), _centre_indices(width, size[0]))].copy()


def resize_flow(flow: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 2) pixels -> (h, w, 2) pixels of the new resolution (centre samples, vectors scaled)."""
    s = scale_factor(flow.shape[1::-1], size)
    return (resize_nearest(flow, size) * s).astype(flow.dtype)
