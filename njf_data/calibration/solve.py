"""From board detections to calibrated cameras: PnP per view, a first rig, then bundle adjustment.

1. Every (camera, board pose) with enough features gets a PnP pose (RANSAC against stray
   corners, then Levenberg-Marquardt on the inliers).
2. A first rig: board pose 0 is the frame solved in; cameras that saw a placed board pose are
   placed from it, board poses seen by a placed camera are placed from it, until everything
   reachable is placed. Whatever is not reachable from pose 0 is an error.
3. One joint bundle adjustment over all cameras and board poses (bundle.py), then features
   with outlying residuals are dropped and it is solved again.
4. Checks that the board spec matches the data: the residuals (a wrong tag size for its
   spacing bends the board) and, where the capture has depth, the scale (a board uniformly
   larger than its spec fits perfectly, but too close).

Finally poses are mapped to the world frame with the spec's ``world_from_board_first_pose``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from njf_data.calibration.board import Board, world_from_board_first_pose
from njf_data.calibration.bundle import Group, RigState, bundle_adjust, residual_norms
from njf_data.errors import NjfError

MIN_FEATURES_PER_VIEW = 8  # below this a view's PnP pose is not trusted (two tags' corners)
MIN_FEATURES_PER_CAMERA = 16
MIN_VIEWS_TO_REFINE_INTRINSICS = 3
RANSAC_PX = 3.0
OUTLIER_FLOOR_PX = 0.5  # never call a residual below this an outlier
OUTLIER_SIGMAS = 5.0
MISMATCH_PX = 1.5  # median PnP error beyond this means the board spec does not fit the images
SCALE_TOLERANCE = 0.03  # depth says the board is this much larger or smaller than its spec: refuse


class CalibrationError(NjfError):
    """The board views cannot give a calibration (a camera without views, a bad board spec)."""


@dataclass
class CameraViews:
    """One camera's detections: per board pose, feature ids (N,), pixels (N, 2), depth (N,) metres (0 = none)."""

    camera_id: str
    width: int
    height: int
    K: np.ndarray
    distortion: np.ndarray
    views: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]


@dataclass
class CameraResult:
    camera_id: str
    width: int
    height: int
    K: np.ndarray
    distortion: np.ndarray
    world_from_camera: np.ndarray
    views_used: int
    corners_used: int
    outliers_rejected: int
    errors_px: np.ndarray  # reprojection error of every feature used


@dataclass
class CalibrationResult:
    cameras: list[CameraResult]
    world_from_board: dict[int, np.ndarray]  # per board pose used
    missing: dict[str, str]  # camera id -> why it was left out
    iterations: int
    board_scale_from_depth: float | None
    groups: list[tuple[str, int, np.ndarray, np.ndarray]] = field(default_factory=list)  # (camera, view, ids, pixels) used


def _pose_matrix(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    matrix[:3, 3] = np.ravel(tvec)
    return matrix


def _rvec_tvec(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(matrix[:3, :3])[0].ravel(), matrix[:3, 3].copy()


def _pnp(object_points, pixels, K, distortion):
    """camera_from_board (4, 4), inlier mask and inlier RMS px of one view, or None."""
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(object_points, pixels, K, distortion, iterationsCount=200,
                                                 reprojectionError=RANSAC_PX, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inliers is None or len(inliers) < MIN_FEATURES_PER_VIEW:
        return None
    mask = np.zeros(len(pixels), bool)
    mask[inliers.ravel()] = True
    # RANSAC's inliers are those of its best minimal-sample pose, which is rough; refit on them
    # and take the inliers of the refined pose instead (twice settles it).
    for _ in range(2):
        rvec, tvec = cv2.solvePnPRefineLM(object_points[mask], pixels[mask], K, distortion, rvec, tvec)
        projected = cv2.projectPoints(object_points, rvec, tvec, K, distortion)[0].reshape(-1, 2)
        errors = np.linalg.norm(projected - pixels, axis=1)
        mask = errors <= RANSAC_PX
        if mask.sum() < MIN_FEATURES_PER_VIEW:
            return None
    rms = float(np.sqrt((errors[mask] ** 2).mean()))
    return _pose_matrix(rvec, tvec), mask, rms


def _pnp_rms_all(object_points, pixels, K, distortion) -> float:
    """RMS px of a plain (non-robust) PnP fit of all points: how well the board's shape fits."""
    ok, rvec, tvec = cv2.solvePnP(object_points, pixels, K, distortion, flags=cv2.SOLVEPNP_SQPNP)
    rvec, tvec = cv2.solvePnPRefineLM(object_points, pixels, K, distortion, rvec, tvec)
    projected = cv2.projectPoints(object_points, rvec, tvec, K, distortion)[0].reshape(-1, 2)
    return float(np.sqrt(((projected - pixels) ** 2).sum(axis=1).mean()))


def _check_enough(camera: CameraViews, refine_intrinsics: bool) -> str | None:
    """Why a camera cannot be calibrated, or None."""
    usable = {v: d for v, d in camera.views.items() if len(d[0]) >= MIN_FEATURES_PER_VIEW}
    total = sum(len(d[0]) for d in camera.views.values())
    if not usable:
        return (f"camera {camera.camera_id} never sees the board ({total} corners in all, no view with "
                f"{MIN_FEATURES_PER_VIEW} or more)")
    corners = sum(len(d[0]) for d in usable.values())
    if corners < MIN_FEATURES_PER_CAMERA:
        return (f"camera {camera.camera_id} has too few board corners: {corners} in {len(usable)} usable "
                f"view(s), it needs at least {MIN_FEATURES_PER_CAMERA}")
    if refine_intrinsics and len(usable) < MIN_VIEWS_TO_REFINE_INTRINSICS:
        return (f"camera {camera.camera_id} has too few views to refine its intrinsics: {len(usable)} usable "
                f"view(s), it needs at least {MIN_VIEWS_TO_REFINE_INTRINSICS}")
    return None


def _refined_intrinsics(board: Board, camera: CameraViews) -> tuple[np.ndarray, np.ndarray]:
    """Zhang's method on the camera's own views, started from the capture's intrinsics."""
    views = [d for d in camera.views.values() if len(d[0]) >= MIN_FEATURES_PER_VIEW]
    object_points = [board.object_points[ids].astype(np.float32) for ids, _, _ in views]
    pixels = [p.astype(np.float32) for _, p, _ in views]
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    _, K, distortion, _, _ = cv2.calibrateCamera(object_points, pixels, (camera.width, camera.height),
                                                 camera.K.copy(), camera.distortion.copy(), flags=flags)
    return K, distortion.ravel()[:5]


def _initial_rig(pnp: dict[tuple[int, int], np.ndarray], cameras: int, views: int, names: list[str]):
    """camera_from_world per camera and world_from_board per view, chained out from view 0."""
    camera_from_world: dict[int, np.ndarray] = {}
    world_from_board: dict[int, np.ndarray] = {0: np.eye(4)}
    changed = True
    while changed:
        changed = False
        # The pair with the most features first, so the chain starts from the best-seen poses.
        for (c, v), camera_from_board in pnp.items():
            if c not in camera_from_world and v in world_from_board:
                camera_from_world[c] = camera_from_board @ np.linalg.inv(world_from_board[v])
                changed = True
            elif v not in world_from_board and c in camera_from_world:
                world_from_board[v] = np.linalg.inv(camera_from_world[c]) @ camera_from_board
                changed = True
    unplaced = [names[c] for c in range(cameras) if c not in camera_from_world]
    if unplaced:
        if not any(v == 0 for _, v in pnp):
            raise CalibrationError("no camera sees the board in its first pose, which defines the world frame; "
                                   "record the calibration session again with the first view seen by some camera")
        raise CalibrationError(f"camera {unplaced[0]} shares no board pose with the cameras that see the board's "
                               "first pose, so it cannot be placed in the world frame; record board poses that "
                               "it and its neighbours see together")
    return camera_from_world, world_from_board


def calibrate_rig(board: Board, cameras: list[CameraViews], *, refine_intrinsics: bool = False,
                  allow_missing: bool = False) -> CalibrationResult:
    """Calibrate every camera that sees the board; see the module docstring for the steps."""
    missing: dict[str, str] = {}
    usable_cameras = []
    for camera in cameras:
        problem = _check_enough(camera, refine_intrinsics)
        if problem is None:
            usable_cameras.append(camera)
        elif allow_missing:
            missing[camera.camera_id] = problem
        else:
            raise CalibrationError(f"{problem}; show it the board in more views, or pass --allow-missing "
                                   "to calibrate the other cameras without it")
    if not usable_cameras:
        raise CalibrationError("no camera sees the board well enough to calibrate; check the board spec "
                               "matches the printed board, and record the calibration session again")
    intrinsics = [(_refined_intrinsics(board, c) if refine_intrinsics else (c.K, c.distortion))
                  for c in usable_cameras]

    pnp, groups, ransac_outliers, fit_errors = {}, [], np.zeros(len(usable_cameras), int), []
    view_ids = sorted({v for c in usable_cameras for v in c.views})
    view_index = {v: i for i, v in enumerate(view_ids)}  # board pose 0 of the session stays index 0
    if view_ids[0] != 0:
        raise CalibrationError("no camera sees the board in its first pose, which defines the world frame; "
                               "record the calibration session again with the first view seen by some camera")
    for c, camera in enumerate(usable_cameras):
        K, distortion = intrinsics[c]
        best = None
        for v, (ids, pixels, _) in sorted(camera.views.items()):
            if len(ids) < MIN_FEATURES_PER_VIEW:
                continue
            object_points = board.object_points[ids]
            solved = _pnp(object_points, pixels, K, distortion)
            if solved is None:
                continue
            camera_from_board, inliers, _ = solved
            pnp[(c, view_index[v])] = camera_from_board
            ransac_outliers[c] += int((~inliers).sum())
            groups.append((c, view_index[v], ids[inliers], pixels[inliers]))
            if best is None or len(ids) > len(best[0]):
                best = (ids, pixels)
        if best is not None:
            fit_errors.append(_pnp_rms_all(board.object_points[best[0]], best[1], K, distortion))
    if fit_errors and np.median(fit_errors) > MISMATCH_PX:
        raise CalibrationError(_mismatch_message(board, usable_cameras, intrinsics, float(np.median(fit_errors))))

    order = sorted(pnp, key=lambda key: -sum(len(g[2]) for g in groups if (g[0], g[1]) == key))
    camera_from_world, world_from_board = _initial_rig({k: pnp[k] for k in order}, len(usable_cameras),
                                                       len(view_ids), [c.camera_id for c in usable_cameras])
    state = RigState(
        camera_rvec=np.array([_rvec_tvec(camera_from_world[c])[0] for c in range(len(usable_cameras))]),
        camera_tvec=np.array([_rvec_tvec(camera_from_world[c])[1] for c in range(len(usable_cameras))]),
        view_rvec=np.array([_rvec_tvec(world_from_board.get(v, np.eye(4)))[0] for v in range(len(view_ids))]),
        view_tvec=np.array([_rvec_tvec(world_from_board.get(v, np.eye(4)))[1] for v in range(len(view_ids))]),
        K=np.array([k for k, _ in intrinsics], float),
        distortion=np.array([np.resize(np.asarray(d, float), 5) if len(d) else np.zeros(5) for _, d in intrinsics]),
    )
    bundle_groups = [Group(c, v, board.object_points[ids], pixels) for c, v, ids, pixels in groups
                     if v in world_from_board]
    kept_ids = [ids for c, v, ids, _ in groups if v in world_from_board]
    result = bundle_adjust(state, bundle_groups, refine_intrinsics=refine_intrinsics)
    iterations = result.iterations
    ba_outliers = np.zeros(len(usable_cameras), int)
    for _ in range(2):  # drop outlying features and solve again; twice settles it
        thresholds = _outlier_thresholds(residual_norms(result.state, bundle_groups), bundle_groups,
                                         len(usable_cameras))
        dropped = 0
        for i, (group, n) in enumerate(zip(bundle_groups, residual_norms(result.state, bundle_groups))):
            keep = n <= thresholds[group.camera]
            dropped += int((~keep).sum())
            ba_outliers[group.camera] += int((~keep).sum())
            bundle_groups[i] = Group(group.camera, group.view, group.object_points[keep], group.pixels[keep])
            kept_ids[i] = kept_ids[i][keep]
        if not dropped:
            break
        result = bundle_adjust(result.state, bundle_groups, refine_intrinsics=refine_intrinsics)
        iterations += result.iterations

    final = result.state
    norms = residual_norms(final, bundle_groups)
    scale = _board_scale_from_depth(final, bundle_groups, kept_ids, usable_cameras, view_ids)
    if scale is not None and abs(scale - 1) > SCALE_TOLERANCE:
        raise CalibrationError(_scale_message(board, usable_cameras, intrinsics, scale))
    return _result(final, usable_cameras, bundle_groups, kept_ids, norms, view_ids, board, missing,
                   ransac_outliers + ba_outliers, iterations, scale)


def _outlier_thresholds(norms: list[np.ndarray], groups: list[Group], cameras: int) -> np.ndarray:
    """Per camera, the residual beyond which a feature is an outlier: OUTLIER_SIGMAS robust sigmas.

    Per camera, because a camera that sees the board at a grazing angle locates its corners
    less well than one facing it; one threshold for all would cut its honest errors away.
    """
    thresholds = np.full(cameras, np.inf)
    for c in range(cameras):
        mine = [n for n, g in zip(norms, groups) if g.camera == c and len(n)]
        if mine:
            sigma = np.median(np.concatenate(mine)) / 1.1774  # a 2D Gaussian error's median length is 1.1774 sigma
            thresholds[c] = max(OUTLIER_FLOOR_PX, OUTLIER_SIGMAS * sigma)
    return thresholds


def _result(state: RigState, cameras: list[CameraViews], groups: list[Group], kept_ids, norms, view_ids,
            board: Board, missing, outliers, iterations, scale) -> CalibrationResult:
    world_from_board0 = world_from_board_first_pose(board.spec)
    results = []
    for c, camera in enumerate(cameras):
        mine = [i for i, g in enumerate(groups) if g.camera == c and len(g.pixels)]
        errors = np.concatenate([norms[i] for i in mine]) if mine else np.zeros(0)
        camera_from_world = _pose_matrix(state.camera_rvec[c], state.camera_tvec[c])
        results.append(CameraResult(camera.camera_id, camera.width, camera.height, state.K[c].copy(),
                                    state.distortion[c].copy(), world_from_board0 @ np.linalg.inv(camera_from_world),
                                    len(mine), int(len(errors)), int(outliers[c]), errors))
    used_views = sorted({g.view for g in groups if len(g.pixels)})
    poses = {view_ids[v]: world_from_board0 @ _pose_matrix(state.view_rvec[v], state.view_tvec[v]) for v in used_views}
    used = [(cameras[g.camera].camera_id, view_ids[g.view], ids, g.pixels) for g, ids in zip(groups, kept_ids)]
    return CalibrationResult(results, poses, missing, iterations, scale, used)


def _board_scale_from_depth(state: RigState, groups: list[Group], kept_ids, cameras: list[CameraViews],
                            view_ids: list[int]) -> float | None:
    """Median of measured depth / solved depth at the features; None without depth."""
    ratios = []
    for group, ids in zip(groups, kept_ids):
        view_ids_seen, pixels_seen, depth_seen = cameras[group.camera].views[view_ids[group.view]]
        measured = dict(zip(view_ids_seen.tolist(), depth_seen.tolist()))
        depth = np.array([measured[i] for i in ids.tolist()])
        camera_from_board = (_pose_matrix(state.camera_rvec[group.camera], state.camera_tvec[group.camera])
                             @ _pose_matrix(state.view_rvec[group.view], state.view_tvec[group.view]))
        solved = group.object_points @ camera_from_board[2, :3] + camera_from_board[2, 3]
        valid = depth > 0
        ratios.append(depth[valid] / solved[valid])
    ratios = np.concatenate(ratios) if ratios else np.zeros(0)
    return float(np.median(ratios)) if len(ratios) >= 20 else None


def _best_tag_size(board: Board, cameras: list[CameraViews], intrinsics) -> tuple[float, float, float]:
    """(tag size that fits the best-seen view best with the spec's spacing, its error px, the spec's error px)."""
    camera = max(cameras, key=lambda c: max(len(d[0]) for d in c.views.values()))
    ids, pixels, _ = max(camera.views.values(), key=lambda d: len(d[0]))
    K, distortion = intrinsics[cameras.index(camera)]
    def error_with(size: float) -> float:
        return _pnp_rms_all(board.with_scale(size).object_points[ids], pixels, K, distortion)

    size = board.spec["tag_size_m"]
    sizes = size * np.geomspace(0.5, 2.0, 61)  # a coarse search over a factor of 2 either way, then a fine one
    best = sizes[int(np.argmin([error_with(s) for s in sizes]))]
    sizes = best * np.geomspace(0.97, 1.03, 31)
    errors = [error_with(s) for s in sizes]
    best = int(np.argmin(errors))
    return float(sizes[best]), float(errors[best]), error_with(size)


def _mismatch_message(board: Board, cameras: list[CameraViews], intrinsics, error_px: float) -> str:
    """Say the board spec does not fit the images, and the tag size that would fit if one does."""
    spec = board.spec
    size, best_error, _ = _best_tag_size(board, cameras, intrinsics)
    prefix = (f"the board spec does not match the images: its corners fit them with a median error of "
              f"{error_px:.2f} px")
    if best_error < MISMATCH_PX:
        return (f"{prefix}; with the same spacing the tags look {size * 1000:.1f} mm, not "
                f"{spec['tag_size_m'] * 1000:.1f} mm: fix tag_size_m in the board spec or pass --board FILE")
    return f"{prefix}; check its kind, rows, cols, tag size and spacing, or pass --board FILE"


def _scale_message(board: Board, cameras: list[CameraViews], intrinsics, scale: float) -> str:
    """The board fits the images but depth says its size is wrong: a wrong tag size, or all of it scaled."""
    spec = board.spec
    prefix = (f"the board spec does not match the board's size: the depth images put the board {scale:.3f} times "
              f"as far as the spec's board (tag_size_m {spec['tag_size_m']}) would be")
    size, best_error, spec_error = _best_tag_size(board, cameras, intrinsics)
    if best_error < 0.7 * spec_error:  # the tags' size relative to their spacing is off too
        return (f"{prefix}, and with the same spacing the tags look {size * 1000:.1f} mm, not "
                f"{spec['tag_size_m'] * 1000:.1f} mm: fix tag_size_m in the board spec or pass --board FILE")
    spacing = f" and spacing_m {spec['spacing_m'] * scale:.4f}" if "spacing_m" in spec else ""
    return (f"{prefix}; the whole board is likely {scale:.3f} times the spec's size, tag_size_m "
            f"{spec['tag_size_m'] * scale:.4f}{spacing}: fix the board spec or pass --board FILE")
