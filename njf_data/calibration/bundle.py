"""Joint bundle adjustment of every camera and every board pose, the board rigid.

The unknowns are each camera's ``camera_from_world`` and each board pose's
``world_from_board`` (pose 0 is held at the identity: it defines the frame being solved in),
each as an OpenCV rotation vector and translation, and optionally each camera's intrinsics
(fx, fy, cx, cy, k1, k2, p1, p2; k3 is held, it is rarely observable from a few board views).
The cost is the sum of a Huber loss of every feature's reprojection error in pixels.

Levenberg-Marquardt on the dense normal equations: the problem is small (6 parameters per
camera and per board pose, about 130 for 12 cameras and 10 poses), so forming J^T J block
by block and solving it directly takes milliseconds per iteration. The projection and its
derivatives come from OpenCV's ``projectPoints`` and the chain through the pose composition
from ``composeRT``, so the model is exactly OpenCV's pinhole with plumb_bob distortion.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

POSE_PARAMS = 6
INTRINSIC_PARAMS = 8  # fx, fy, cx, cy, k1, k2, p1, p2
HUBER_PX = 1.0  # residuals beyond this count linearly, so a stray corner cannot drag the solution
MAX_ITERATIONS = 100


@dataclass
class Group:
    """The features one camera saw in one board pose: object points (N, 3) and pixels (N, 2)."""

    camera: int
    view: int
    object_points: np.ndarray
    pixels: np.ndarray


@dataclass
class RigState:
    """What the adjustment solves for (the frame solved in is the board at pose 0)."""

    camera_rvec: np.ndarray  # (C, 3) camera_from_world rotation vectors
    camera_tvec: np.ndarray  # (C, 3)
    view_rvec: np.ndarray  # (V, 3) world_from_board; view 0 stays zero
    view_tvec: np.ndarray  # (V, 3)
    K: np.ndarray  # (C, 3, 3)
    distortion: np.ndarray  # (C, 5) k1, k2, p1, p2, k3

    def copy(self) -> RigState:
        return RigState(*(np.array(a, copy=True) for a in (self.camera_rvec, self.camera_tvec, self.view_rvec,
                                                           self.view_tvec, self.K, self.distortion)))


def project_group(state: RigState, group: Group, with_jacobian: bool = False):
    """Pixels (N, 2) of a group's points under ``state`` and, if asked, the Jacobian blocks
    (camera pose (2N, 6), board pose (2N, 6), intrinsics (2N, 8))."""
    c, v = group.camera, group.view
    composed = cv2.composeRT(state.view_rvec[v], state.view_tvec[v], state.camera_rvec[c], state.camera_tvec[c])
    rvec, tvec = composed[0], composed[1]
    pixels, jacobian = cv2.projectPoints(group.object_points, rvec, tvec, state.K[c], state.distortion[c])
    pixels = pixels.reshape(-1, 2)
    if not with_jacobian:
        return pixels
    dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = composed[2:]
    d_rvec, d_tvec = jacobian[:, 0:3], jacobian[:, 3:6]
    d_view = np.hstack([d_rvec @ dr3dr1 + d_tvec @ dt3dr1, d_rvec @ dr3dt1 + d_tvec @ dt3dt1])
    d_camera = np.hstack([d_rvec @ dr3dr2 + d_tvec @ dt3dr2, d_rvec @ dr3dt2 + d_tvec @ dt3dt2])
    d_intrinsics = jacobian[:, 6:6 + INTRINSIC_PARAMS]  # fx, fy, cx, cy, k1, k2, p1, p2
    return pixels, d_camera, d_view, d_intrinsics


def residual_norms(state: RigState, groups: list[Group]) -> list[np.ndarray]:
    """Per group, the reprojection error of each point in pixels."""
    return [np.linalg.norm(project_group(state, g) - g.pixels, axis=1) for g in groups]


def _huber_cost(norms: np.ndarray) -> float:
    return float(np.where(norms <= HUBER_PX, norms ** 2, 2 * HUBER_PX * norms - HUBER_PX ** 2).sum())


class _Layout:
    """Where each block of parameters sits in the stacked vector."""

    def __init__(self, cameras: int, views: int, refine_intrinsics: bool):
        self.cameras, self.views, self.refine_intrinsics = cameras, views, refine_intrinsics
        self.view_start = POSE_PARAMS * cameras
        self.intrinsics_start = self.view_start + POSE_PARAMS * (views - 1)
        self.size = self.intrinsics_start + (INTRINSIC_PARAMS * cameras if refine_intrinsics else 0)

    def columns(self, group: Group) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        camera = np.arange(POSE_PARAMS) + POSE_PARAMS * group.camera
        view = None if group.view == 0 else np.arange(POSE_PARAMS) + self.view_start + POSE_PARAMS * (group.view - 1)
        intrinsics = (np.arange(INTRINSIC_PARAMS) + self.intrinsics_start + INTRINSIC_PARAMS * group.camera
                      if self.refine_intrinsics else None)
        return camera, view, intrinsics

    def apply(self, state: RigState, step: np.ndarray) -> RigState:
        new = state.copy()
        cameras = step[:self.view_start].reshape(-1, POSE_PARAMS)
        new.camera_rvec += cameras[:, :3]
        new.camera_tvec += cameras[:, 3:]
        views = step[self.view_start:self.intrinsics_start].reshape(-1, POSE_PARAMS)
        new.view_rvec[1:] += views[:, :3]
        new.view_tvec[1:] += views[:, 3:]
        if self.refine_intrinsics:
            intrinsics = step[self.intrinsics_start:].reshape(-1, INTRINSIC_PARAMS)
            new.K[:, 0, 0] += intrinsics[:, 0]
            new.K[:, 1, 1] += intrinsics[:, 1]
            new.K[:, 0, 2] += intrinsics[:, 2]
            new.K[:, 1, 2] += intrinsics[:, 3]
            new.distortion[:, :4] += intrinsics[:, 4:]
        return new


def _normal_equations(state: RigState, groups: list[Group], layout: _Layout) -> tuple[np.ndarray, np.ndarray]:
    """J^T W J and J^T W r, with W the Huber weights at the current residuals (IRLS)."""
    H = np.zeros((layout.size, layout.size))
    g = np.zeros(layout.size)
    for group in groups:
        pixels, d_camera, d_view, d_intrinsics = project_group(state, group, with_jacobian=True)
        residual = pixels - group.pixels
        norms = np.linalg.norm(residual, axis=1)
        weight = np.repeat(np.where(norms <= HUBER_PX, 1.0, HUBER_PX / np.maximum(norms, 1e-12)), 2)
        camera_cols, view_cols, intrinsic_cols = layout.columns(group)
        blocks = [(camera_cols, d_camera)]
        if view_cols is not None:
            blocks.append((view_cols, d_view))
        if intrinsic_cols is not None:
            blocks.append((intrinsic_cols, d_intrinsics))
        columns = np.concatenate([cols for cols, _ in blocks])
        J = np.hstack([block for _, block in blocks])
        JW = J * weight[:, None]
        H[np.ix_(columns, columns)] += JW.T @ J
        g[columns] += JW.T @ residual.ravel()
    return H, g


@dataclass(frozen=True)
class AdjustResult:
    state: RigState
    iterations: int
    initial_cost: float
    final_cost: float
    converged: bool


def bundle_adjust(state: RigState, groups: list[Group], *, refine_intrinsics: bool = False,
                  max_iterations: int = MAX_ITERATIONS) -> AdjustResult:
    """Minimise the Huber cost of all reprojection errors over poses (and intrinsics)."""
    layout = _Layout(len(state.camera_rvec), len(state.view_rvec), refine_intrinsics)
    cost = _huber_cost(np.concatenate(residual_norms(state, groups)))
    initial_cost, damping, converged, iteration = cost, 1e-4, False, 0
    for iteration in range(1, max_iterations + 1):
        H, g = _normal_equations(state, groups, layout)
        diagonal = np.diag(H).copy()
        diagonal[diagonal <= 0] = 1.0  # a parameter nothing constrains: keep the system solvable
        while True:
            try:
                step = np.linalg.solve(H + damping * np.diag(diagonal), -g)
            except np.linalg.LinAlgError:
                step = None
            if step is not None:
                candidate = layout.apply(state, step)
                candidate_cost = _huber_cost(np.concatenate(residual_norms(candidate, groups)))
                if candidate_cost < cost:
                    break
            damping *= 4
            if damping > 1e12:
                return AdjustResult(state, iteration, initial_cost, cost, True)  # no step improves: a minimum
        improvement = (cost - candidate_cost) / max(cost, 1e-300)
        state, cost = candidate, candidate_cost
        damping = max(damping / 3, 1e-9)
        if improvement < 1e-10 or np.abs(step).max() < 1e-12:
            converged = True
            break
    return AdjustResult(state, iteration, initial_cost, cost, converged)
