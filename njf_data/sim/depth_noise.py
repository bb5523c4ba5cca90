"""A RealSense-D415-like depth noise model, applied to the sim's clean depth.

Active stereo depth error grows with the square of the distance: sigma(z) = a z^2 + b.
Stereo also loses pixels where depth jumps (occlusion edges, one view sees what the other
cannot) and on surfaces seen at grazing angles, and drops a few pixels at random. Missing
pixels are 0, as in a D415 depth image. The clean depth stays the ground truth.
"""

from __future__ import annotations

import numpy as np

D415_SIGMA_PER_M2 = 0.0015  # a: 1.5 mm at 1 m, 6 mm at 2 m
D415_SIGMA_FLOOR_M = 0.0005  # b
EDGE_JUMP_FRACTION = 0.03  # a neighbour 3 % nearer/farther marks a depth edge
GRAZING_SLOPE = 3.0  # depth change per pixel beyond 3 pixel-widths means grazing (> ~72 deg)
DROPOUT_PROBABILITY = 0.005


def add_depth_noise(depth: np.ndarray, rng: np.random.Generator, *,
                    focal_px: float | None = None,
                    sigma_per_m2: float = D415_SIGMA_PER_M2,
                    sigma_floor_m: float = D415_SIGMA_FLOOR_M,
                    edge_jump_fraction: float = EDGE_JUMP_FRACTION,
                    dropout_probability: float = DROPOUT_PROBABILITY) -> np.ndarray:
    """Noisy depth (H, W) float32 metres from clean depth (H, W) metres (0 = invalid).

    Noise: normal with sigma = sigma_per_m2 * z^2 + sigma_floor_m. Missing (0): both pixels
    of any horizontal or vertical neighbour pair whose depths differ by more than
    `edge_jump_fraction` of the depth (an edge, or a neighbour with no depth), or, given
    `focal_px` (the camera's fx), by more than GRAZING_SLOPE pixel footprints (z / f) -- a
    surface seen at more than ~72 degrees; plus a random `dropout_probability` of pixels.
    Seeded through `rng`.
    """
    clean = np.asarray(depth, dtype=np.float32)
    height, width = clean.shape
    noisy = rng.standard_normal(clean.shape, dtype=np.float32)
    noisy *= sigma_per_m2 * clean * clean + sigma_floor_m
    noisy += clean

    # One relative threshold covers depth edges and grazing angles: both are proportional to z.
    relative = edge_jump_fraction if focal_px is None else min(edge_jump_fraction, GRAZING_SLOPE / focal_px)
    missing = clean <= 0
    for axis in (0, 1):
        first = clean[:-1, :] if axis == 0 else clean[:, :-1]
        second = clean[1:, :] if axis == 0 else clean[:, 1:]
        jump = np.abs(second - first) > relative * np.maximum(first, second)
        if axis == 0:
            missing[:-1, :] |= jump
            missing[1:, :] |= jump
        else:
            missing[:, :-1] |= jump
            missing[:, 1:] |= jump

    # Random dropout: draw how many, then where (much cheaper than a uniform per pixel).
    dropped = rng.integers(0, height * width, rng.binomial(height * width, dropout_probability))
    missing.ravel()[dropped] = True
    noisy[missing] = 0.0
    np.maximum(noisy, 0.0, out=noisy)
    return noisy
