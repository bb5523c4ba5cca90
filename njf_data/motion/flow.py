"""Dense optical flow backends: ``estimate(rgb_t, rgb_t1) -> (H, W, 2)`` forward flow in pixels.

- ``dis`` (default): OpenCV's Dense Inverse Search. Presets ``ultrafast``, ``fast`` and
  ``medium`` are OpenCV's; ``fine`` (the default) is ``medium`` refined down to the full
  resolution (finest scale 0), measured the most accurate here (docs/motion.md).
- ``farneback``: OpenCV's polynomial-expansion flow, a slower classical alternative.
- ``raft``: torchvision's RAFT with a local weights file (see :mod:`njf_data.motion.raft`).
- ``groundtruth``: the sim's exact robot flow, an *oracle* for upper-bound experiments; it
  reads ``groundtruth/`` and is marked as such in the stage record.

By default (``background="masked"``) the image methods see frames whose static background is
painted black: every pixel farther than ``foreground_margin_px`` from what stands out of the
episode's static background by depth alone (:func:`njf_data.masks.segment.depth_foreground`).
Coarse-to-fine flow loses thin links that move more than their own width against a textured
background; with the background gone their edges are all there is to match (measured on poppy's
hand: 4.9 px end-point error down to 0.8, docs/motion.md). The flow is then set to zero wherever
frame t is static background (painted, or with a depth reading that is the background's): what
an estimate says there is the robot's motion spread into black, or texture hidden by paint in t+1.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import cv2
import numpy as np

from njf_data.errors import NjfError
from njf_data.masks.segment import depth_foreground

FLOW_METHODS = ("dis", "farneback", "raft", "groundtruth")
ORACLE_METHODS = ("groundtruth",)
DEFAULT_METHOD = "dis"
DEFAULT_DIS_PRESET = "fine"

# OpenCV's presets, plus "fine": medium with its finest pyramid level at full resolution.
DIS_PRESETS: dict[str, tuple[int, dict[str, int]]] = {
    "ultrafast": (cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, {}),
    "fast": (cv2.DISOPTICAL_FLOW_PRESET_FAST, {}),
    "medium": (cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, {}),
    "fine": (cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, {"FinestScale": 0}),
}

BACKGROUND_MODES = ("masked", "kept")
DEFAULT_BACKGROUND = "masked"
# Margin around the depth foreground that keeps the robot's silhouette, where depth readings are missing
# (measured on poppy: 2 px left 1.3 % of robot pixels painted, 5 px 0.06 %, and 10 px was no more accurate).
DEFAULT_FOREGROUND_MARGIN_PX = 5

FlowEstimator = Callable[[np.ndarray, np.ndarray], np.ndarray]


def gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def dis_estimator(preset: str = DEFAULT_DIS_PRESET) -> FlowEstimator:
    if preset not in DIS_PRESETS:
        raise NjfError(f"unknown DIS preset {preset!r}; choose one of {', '.join(DIS_PRESETS)}")
    base, settings = DIS_PRESETS[preset]
    dis = cv2.DISOpticalFlow_create(base)
    for name, value in settings.items():
        getattr(dis, f"set{name}")(value)

    def estimate(rgb_t: np.ndarray, rgb_t1: np.ndarray) -> np.ndarray:
        return dis.calc(gray(rgb_t), gray(rgb_t1), None).astype(np.float32)

    return estimate


def farneback_estimator() -> FlowEstimator:
    def estimate(rgb_t: np.ndarray, rgb_t1: np.ndarray) -> np.ndarray:
        # pyramid scale 0.5, 5 levels, window 15, 5 iterations, polynomial n 5 / sigma 1.1
        return cv2.calcOpticalFlowFarneback(gray(rgb_t), gray(rgb_t1), None, 0.5, 5, 15, 5, 5, 1.1,
                                            cv2.OPTFLOW_FARNEBACK_GAUSSIAN).astype(np.float32)

    return estimate


def background_masks(depth_m: np.ndarray, K: np.ndarray, margin_px: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(painted, static), each (T+1, H, W) bool, from depth (T+1, H, W) metres and K (3, 3): ``painted``, the
    pixels farther than ``margin_px`` from their frame's depth foreground; ``static``, those and the pixels
    whose depth reading is the static background's, whose flow is zero. None where no frame has any
    foreground (the robot out of view, or no usable depth): there is nothing to keep."""
    foreground, no_depth, _ = depth_foreground(depth_m, K)
    if not foreground.any():
        return None
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
    painted = np.stack([cv2.dilate(f.astype(np.uint8), disk) == 0 for f in foreground])
    return painted, painted | (~foreground & ~no_depth)


def masked_flow(estimate: FlowEstimator, rgb_t: np.ndarray, rgb_t1: np.ndarray, painted_t: np.ndarray,
                painted_t1: np.ndarray, static_t: np.ndarray) -> np.ndarray:
    """The flow t -> t+1 of two frames, each with its ``painted`` (H, W) pixels black, set to zero at the
    ``static`` pixels of frame t."""
    flow = estimate(np.where(painted_t[..., None], 0, rgb_t).astype(rgb_t.dtype),
                    np.where(painted_t1[..., None], 0, rgb_t1).astype(rgb_t1.dtype))
    flow[static_t] = 0.0
    return flow


def flow_params(method: str, preset: str | None = None, raft_weights: str | None = None,
                raft_model: str = "large", background: str = DEFAULT_BACKGROUND) -> dict[str, Any]:
    """The stage parameters of a method, checked; what they hold is what the stage key hashes."""
    if method not in FLOW_METHODS:
        raise NjfError(f"unknown flow method {method!r}; choose one of {', '.join(FLOW_METHODS)}")
    if background not in BACKGROUND_MODES:
        raise NjfError(f"unknown background mode {background!r}; choose one of {', '.join(BACKGROUND_MODES)}")
    params: dict[str, Any] = {"method": method, "oracle": method in ORACLE_METHODS}
    if method not in ORACLE_METHODS:
        params["background"] = background
        if background == "masked":
            params["foreground_margin_px"] = DEFAULT_FOREGROUND_MARGIN_PX
    if method == "dis":
        preset = preset or DEFAULT_DIS_PRESET
        if preset not in DIS_PRESETS:
            raise NjfError(f"unknown DIS preset {preset!r}; choose one of {', '.join(DIS_PRESETS)}")
        params["preset"] = preset
    elif preset is not None:
        raise NjfError(f"--preset is for --method dis only, not {method}")
    if method == "raft":
        from njf_data.motion.raft import raft_params

        params.update(raft_params(raft_weights, raft_model))
    elif raft_weights is not None:
        raise NjfError(f"--raft-weights is for --method raft only, not {method}")
    return params


def make_estimator(params: Mapping[str, Any]) -> FlowEstimator:
    """The estimator the parameters name (not for ``groundtruth``, which reads files)."""
    method = params["method"]
    if method == "dis":
        return dis_estimator(params["preset"])
    if method == "farneback":
        return farneback_estimator()
    if method == "raft":
        from njf_data.motion.raft import raft_estimator

        return raft_estimator(params)
    raise ValueError(f"flow method {method!r} has no image estimator")
