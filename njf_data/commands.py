"""Command normalisation (docs/conventions.md, "Commands").

Captures store raw commands (radians, metres, millibar...). From shards on, every channel
is mapped linearly to [-1, 1] over the manifest's safe range, and δu is the difference of
normalised commands, so δu spans [-2, 2]::

    u_norm  = 2 (u - safe_min) / (safe_max - safe_min) - 1
    δu_norm = 2 δu / (safe_max - safe_min)
"""

from __future__ import annotations

import numpy as np

from njf_data.dataset import RobotSpec


def safe_range(robot: RobotSpec) -> tuple[np.ndarray, np.ndarray]:
    """(n,) arrays of each channel's safe_min and safe_max, raw units."""
    return (np.array([c.safe_min for c in robot.commands], dtype=np.float64),
            np.array([c.safe_max for c in robot.commands], dtype=np.float64))


def normalize(u: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Raw command(s) (..., n) -> normalised (..., n); the safe range maps to [-1, 1]."""
    return 2.0 * (np.asarray(u, dtype=np.float64) - low) / (high - low) - 1.0


def denormalize(u_norm: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normalize`."""
    return low + (np.asarray(u_norm, dtype=np.float64) + 1.0) * 0.5 * (high - low)


def normalize_delta(du: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Raw command change(s) (..., n) -> normalised change(s): a difference of normalised commands."""
    return 2.0 * np.asarray(du, dtype=np.float64) / (high - low)


def denormalize_delta(du_norm: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normalize_delta`."""
    return np.asarray(du_norm, dtype=np.float64) * 0.5 * (high - low)
