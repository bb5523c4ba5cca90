"""The Neural Jacobian Field controller (the paper's "Closed-loop control"): from one camera frame
and the desired motion of tracked robot points to a command change δu.

Each step:

1. encode the current frame once;
2. render the surface point and its Jacobian (3 x n, world) along the ray of every tracked pixel;
3. for 2D targets, map the Jacobians through the projection's derivative to 2 x n per point; for
   3D targets (world points), use the 3D Jacobians directly;
4. solve  min_δu  mean_i ||J_i δu - e_i||^2 + λ ||δu||^2  with e_i = target_i - current_i and the
   bounds  -max_step <= δu <= max_step,  -1 <= u + δu <= 1  (normalised commands), by
   damped least squares on the box (default, :func:`solve_dls`) or by the paper's gradient-based
   optimiser (:func:`solve_gradient`).

λ is ``damping`` times the mean diagonal of the normal matrix, so it has no units and means the
same for pixels and metres. With ``adaptive_damping`` the controller also judges each step as a
trust region does (Levenberg-Marquardt): while the targets stay the same, the error reduction a
step achieved is compared with the reduction its Jacobians predicted, and λ grows (x4) after a
step that achieved less than a quarter of it, shrinks (/2, down to ``damping``) after one that
achieved more than three quarters, and starts again from ``damping`` at each new reference step.
A shortfall counts only if it exceeds ``judge_sigmas`` standard errors of the measured reduction
(estimated from how the points' own achieved-minus-predicted reductions scatter): near a target the
measurement is mostly the tracker's noise, and judged on the ratio alone that noise ratchets λ up.
Where the learnt Jacobian is wrong (a joint the camera barely sees), steps along it stop paying
off and get damped, instead of walking that joint away while the loop waits at a step.

With ``correction`` > 0 the model's Jacobians are also corrected online from the motion the
points actually made (2D targets only): each point keeps a residual R_i (2 x n), used as
J_i + R_i, and after every step  R_i <- R_i + α (Δs_i - (J_i + R_i) Δu) Δuᵀ / (Δuᵀ Δu),  Broyden's
rank-one update (as the baseline, :mod:`njf_model.broyden`) with the model's Jacobian as the
prior instead of an exploration. Where the field is wrong about a joint (it cannot see one well,
or the task leaves the training distribution) the loop learns the difference instead of
pushing the same wrong way step after step. Where the field is right, the update learns mostly the
tracker's noise, and acting on it made the finger's loops worse (docs/control.md); so with ``gate_correction`` (default) the
controller keeps, for the model's Jacobians and for the corrected ones, a decaying mean of how far
the motion each predicted (before the step) was from the motion tracked, and solves with the
corrected ones only while theirs is the smaller.

Rendering: the first step samples every ray coarse-to-fine over [near, far]; later steps sample
only ``guided_samples`` depths within ``guide_width_m`` of the depth the same point had at the
previous step (tracked points stay on the surface), which is what makes the loop fast. The
renderer takes any ``query(points) -> FieldOutputs`` function, so a hand-built field can stand
in for a trained one (tests).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import torch

from njf_model.bounds import ray_bounds
from njf_model.cameras import pixel_rays, to_camera
from njf_model.render import Query, render_coarse_to_fine, render_rays

METHODS = ("dls", "gradient")


@dataclass(frozen=True)
class ControlParams:
    method: str = "dls"            # "dls" (damped least squares on the bounds) or "gradient"
    damping: float = 0.02          # λ relative to the mean diagonal of JᵀJ
    max_step: float = 0.08         # largest |δu| per channel per step, normalised units
    gain: float = 1.0              # fraction of the desired motion asked for in one step
    gradient_iterations: int = 150  # the gradient optimiser: Adam iterations
    gradient_lr: float = 0.01
    guided_samples: int = 8        # samples per ray around the previous depth (0: always coarse-to-fine)
    guide_width_m: float = 0.03    # half-width of that depth window
    min_opacity: float = 0.5       # a ray rendering less than this hits nothing: its point is ignored
    # ... and in the depth window of a guided ray, which holds only part of a soft surface's opacity
    min_guided_opacity: float = 0.2
    min_guess_opacity: float = 0.05  # a first render with this much opacity places the next step's samples
    min_points: int = 0  # with fewer points in the solve the controller holds still (δu = 0); 0: never
    recheck_every: int = 4  # a ray that rendered nothing is rendered again only every this many steps (1: always)
    adaptive_damping: bool = True  # grow λ after steps that fell short of their predicted error reduction
    max_damping_scale: float = 64.0  # ... up to this times ``damping``
    # After this many steps in a row at that cap, λ starts again from ``damping`` (0: never). Held at the
    # cap the steps become too short for the online correction to learn from through the tracker's noise.
    damping_patience: int = 0
    # A step is judged short (λ grows) only if its achieved reduction fell below a quarter of the predicted one
    # by more than this many standard errors of the measured reduction (the spread over the points of their
    # achieved-minus-predicted reductions, / √N); 0: on the ratio alone. Near a target the measured reduction
    # is mostly the tracker's noise, and judged on the ratio alone that noise ratchets λ to its cap, where the
    # steps are too short to learn from.
    judge_sigmas: float = 2.0
    # Rate of the online Broyden correction of the model's 2D Jacobians (0: off, the paper's controller),
    # and its gate: the corrected Jacobians are used only while they have predicted the tracked motion
    # better than the model's alone. Always on, 0.2 helped poppy, whose distal Jacobians are poor, and
    # stalled the finger, whose Jacobians need no help; gated, it kept most of the one and all of the other
    # (docs/control-history.md, "The gated correction").
    correction: float = 0.2
    gate_correction: bool = True   # False: use the corrected Jacobians as soon as they are learnt
    correction_memory: float = 0.7  # decay per step of the two prediction errors the gate compares
    # Huber scale (model px) of the solve: a point whose desired motion is longer than this counts with
    # weight robust_px / |e|, so a few points the tracker has put far from where they are cannot pull the
    # step towards them at the others' cost (0: plain least squares). In pixels: with 3D targets the errors
    # are metres, and a scale of a few units leaves every weight at 1. The NJF controller's only: the
    # Broyden baseline solves without it (njf_model/broyden.py).
    robust_px: float = 0.0
    # λ of the image residual's solve (ImageTarget), relative to its normal matrix's mean diagonal as
    # ``damping`` is. Lower than the points': the residual has no tracker noise in it, and along the arm's
    # weakly seen directions 0.02 let a step make a tenth of the way, so loops hovered millimetres off
    # (docs/control-history.md, fifty-seventh session).
    image_damping: float = 0.0015

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown control method {self.method!r}; choose one of {', '.join(METHODS)}")

    def to_json(self) -> dict:
        return dict(self.__dict__)


# --- the solvers -------------------------------------------------------------------------------

def command_bounds(u: np.ndarray, max_step: float) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of δu: the step limit and the safe range [-1, 1] of u + δu."""
    u = np.asarray(u, dtype=np.float64)
    return np.maximum(-max_step, -1.0 - u), np.minimum(max_step, 1.0 - u)


def _normal_equations(J: np.ndarray, error: np.ndarray, weights: np.ndarray | None, damping: float):
    """H = mean_i w_i J_iᵀJ_i + λ I and g = mean_i w_i J_iᵀ e_i for J (N, d, n), error (N, d)."""
    N, d, n = J.shape
    w = np.ones(N) if weights is None else np.asarray(weights, dtype=np.float64)
    A = (J * np.sqrt(w)[:, None, None]).reshape(N * d, n)
    b = (error * np.sqrt(w)[:, None]).reshape(N * d)
    scale = max(float(w.sum()), 1e-12)
    H, g = A.T @ A / scale, A.T @ b / scale
    lam = damping * max(float(np.trace(H)) / n, 1e-12)
    return H + lam * np.eye(n), g


def box_qp(H: np.ndarray, g: np.ndarray, low: np.ndarray, high: np.ndarray, iterations: int = 50) -> np.ndarray:
    """argmin ½ xᵀHx - gᵀx over low <= x <= high, H symmetric positive definite (n small).

    Active set: solve on the free variables with the others at their bounds, clip; a step
    is kept only if the objective falls, else a projected gradient step is taken instead, so
    the objective never rises. Stops when the active set no longer changes x."""
    objective = lambda x: 0.5 * x @ H @ x - g @ x  # noqa: E731
    x = np.clip(np.linalg.solve(H, g), low, high)
    lipschitz = float(np.linalg.eigvalsh(H).max())
    for _ in range(iterations):
        gradient = H @ x - g
        at_bound = ((x <= low + 1e-12) & (gradient > 0)) | ((x >= high - 1e-12) & (gradient < 0))
        free = ~at_bound
        candidate = x.copy()
        if free.any():
            rhs = g[free] - H[np.ix_(free, ~free)] @ x[~free]
            candidate[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        candidate = np.clip(candidate, low, high)
        if objective(candidate) > objective(x) - 1e-15:
            candidate = np.clip(x - gradient / lipschitz, low, high)
        if np.allclose(candidate, x, atol=1e-10, rtol=0):
            return candidate
        x = candidate
    return x


def solve_dls(J: np.ndarray, error: np.ndarray, u: np.ndarray, params: ControlParams = ControlParams(),
              weights: np.ndarray | None = None) -> np.ndarray:
    """δu (n,) by damped least squares within the command bounds; J (N, d, n), error (N, d)."""
    H, g = _normal_equations(J, params.gain * np.asarray(error, np.float64), weights, params.damping)
    return box_qp(H, g, *command_bounds(u, params.max_step))


def solve_gradient(J: np.ndarray, error: np.ndarray, u: np.ndarray, params: ControlParams = ControlParams(),
                   weights: np.ndarray | None = None) -> np.ndarray:
    """δu (n,) by the paper's optimiser: Adam on the same objective from δu = 0, projected onto the
    bounds after every step."""
    H, g = (torch.as_tensor(a) for a in _normal_equations(J, params.gain * np.asarray(error, np.float64),
                                                           weights, params.damping))
    low, high = (torch.as_tensor(a) for a in command_bounds(u, params.max_step))
    du = torch.zeros(len(g), dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.Adam([du], lr=params.gradient_lr)
    for _ in range(params.gradient_iterations):
        optimiser.zero_grad()
        loss = 0.5 * du @ H @ du - g @ du
        loss.backward()
        optimiser.step()
        with torch.no_grad():
            du.copy_(torch.maximum(torch.minimum(du, high), low))
    return du.detach().numpy()


def solve(J, error, u, params: ControlParams = ControlParams(), weights=None) -> np.ndarray:
    if params.robust_px > 0:
        weights = huber_weights(error, params.robust_px) * (1.0 if weights is None else np.asarray(weights))
    return (solve_dls if params.method == "dls" else solve_gradient)(J, error, u, params, weights)


def huber_weights(error: np.ndarray, scale: float) -> np.ndarray:
    """Per-point weights (N,) of a Huber loss on the error's length: 1 within ``scale``, scale / |e| beyond."""
    length = np.linalg.norm(np.asarray(error, np.float64), axis=-1)
    return np.minimum(1.0, scale / np.maximum(length, 1e-12))


# --- the image itself as the target ----------------------------------------------------------------

IMAGE_WINDOW_PX = 5  # half-width of the window around each point's target the image residual is taken over, tracking px
IMAGE_BLUR_PX = 1.5  # Gaussian blur (sigma, tracking px) of both frames: a residual linear over a pixel or two
IMAGE_MIN_WEIGHT = 0.5  # a window pixel counts only where the target frame shows the robot at least this surely


def blur_gray(gray: np.ndarray) -> np.ndarray:
    """A grey frame as the image residual takes it: float32, blurred by IMAGE_BLUR_PX."""
    return cv2.GaussianBlur(np.asarray(gray, np.float32), (0, 0), IMAGE_BLUR_PX)


@dataclass
class ImageTarget:
    """A frame for the live image to match, on the pixels that show the robot: photometric servoing in
    command space. A point tracker's reading of a point near its target is biased (it reports part of
    the way, and it is steered by appearance changes), and along the arm's weakly seen directions a
    tenth of a pixel of that bias is millimetres. The image residual has no tracker reading in it (the
    tracker only says which points' windows count): it is zero exactly where the live frame shows the
    robot as the target frame does.

    Each point's window around its target pixel moves with the point: the live image there after a
    command change δu is, to first order, I(x) - ∇I(x) · s J_i δu (J_i: the point's 2D Jacobian in model
    px, s: tracking px per model px), so the step solves  min Σ w(x) (I(x) - T(x) - ∇I(x) s J_i δu)²
    over the windows' robot pixels, damped by ``image_damping`` on the points' bounds, always by damped
    least squares (whatever ``method`` says). Near the frame's edge a window repeats the edge pixels."""

    gray: np.ndarray     # (h, w) float32: the target frame at the tracking resolution, blurred (blur_gray)
    weights: np.ndarray  # (h, w) in [0, 1]: how surely each pixel of the target frame shows the robot
    scale: float         # tracking px per model px

    def rows(self, live_gray: np.ndarray, targets: np.ndarray, J: np.ndarray):
        """(A (M, n), b (M,), weights (M,)) of the residual over the windows around ``targets`` (N, 2,
        model px) for points with 2D Jacobians ``J`` (N, 2, n, model px); ``live_gray`` unblurred."""
        live = blur_gray(live_gray)
        grad_y, grad_x = np.gradient(live)
        height, width = live.shape
        offsets = np.arange(-IMAGE_WINDOW_PX, IMAGE_WINDOW_PX + 1)
        dy, dx = np.meshgrid(offsets, offsets, indexing="ij")
        centres = np.rint((np.asarray(targets, np.float64) + 0.5) * self.scale - 0.5).astype(int)
        xs = np.clip(centres[:, 0, None, None] + dx, 0, width - 1).reshape(len(centres), -1)
        ys = np.clip(centres[:, 1, None, None] + dy, 0, height - 1).reshape(len(centres), -1)
        weights = self.weights[ys, xs]
        counted = weights >= IMAGE_MIN_WEIGHT
        gradient = np.stack([grad_x[ys, xs], grad_y[ys, xs]], axis=-1)  # (N, window, 2)
        A = gradient @ (self.scale * np.asarray(J, np.float64))  # (N, window, n); einsum took ten times as long
        b = (live[ys, xs] - self.gray[ys, xs]).astype(np.float64)
        return A[counted], b[counted], weights[counted].astype(np.float64)


def solve_image(J: np.ndarray, targets: np.ndarray, live_gray: np.ndarray, target: ImageTarget, u: np.ndarray,
                params: ControlParams = ControlParams()) -> np.ndarray:
    """δu (n,) that brings the live image onto ``target`` around the points' targets (N, 2) through their
    2D Jacobians J (N, 2, n), by least squares damped by ``params.image_damping`` on the command bounds
    (:class:`ImageTarget`)."""
    if live_gray is None or np.shape(live_gray) != target.gray.shape:
        raise ValueError(f"the image step needs the live frame at the target's resolution {target.gray.shape}, "
                         f"not {None if live_gray is None else np.shape(live_gray)}")
    A, b, weights = target.rows(live_gray, targets, J)
    if len(b) == 0:
        return np.zeros(len(u))
    return solve_dls(A[:, None, :], b[:, None], u, replace(params, damping=params.image_damping), weights)


# --- Jacobians of tracked pixels ----------------------------------------------------------------

def projection_jacobians(points: torch.Tensor, jacobians: torch.Tensor, K: torch.Tensor,
                         world_from_camera: torch.Tensor) -> torch.Tensor:
    """(N, 2, n) d(pixel)/d(δu) of world points (N, 3) moving by jacobians (N, 3, n)."""
    x, y, z = to_camera(points[None], world_from_camera[None])[0].unbind(-1)
    z = z.clamp(min=1e-6)
    zeros = torch.zeros_like(z)
    d_pixel = torch.stack([torch.stack([K[0, 0] / z, zeros, -K[0, 0] * x / z ** 2], -1),
                           torch.stack([zeros, K[1, 1] / z, -K[1, 1] * y / z ** 2], -1)], -2)
    return d_pixel @ world_from_camera[:3, :3].T @ jacobians


@torch.no_grad()
def surface_jacobians(query: Query, K, world_from_camera, pixels, near: float, far: float, *,
                      depth_guess: np.ndarray | None = None, coarse: int = 64, fine: int = 16,
                      guided: int = 8, guide_width_m: float = 0.03, box=None, skip: np.ndarray | None = None,
                      n_commands: int | None = None):
    """Render the rays through ``pixels`` (N, 2): (surface (N, 3), Jacobian (N, 3, n) world,
    z-depth (N,), opacity (N,)) as torch tensors. With ``depth_guess`` (N,) (NaN where unknown),
    guessed rays take ``guided`` evenly spaced depths within ``guide_width_m`` of the guess.
    Rays marked in ``skip`` (N,) bool are not rendered: they come back as rays that hit nothing
    (opacity 0, the surface at the far end of their stretch, no motion); ``n_commands`` sizes
    the Jacobian when no ray is rendered at all.
    ``box`` (low, high world corners: the run's robot box, ``TrainedModel.box``) narrows each ray's
    stretch (:func:`njf_model.bounds.ray_bounds`); without it every ray spans [near, far]."""
    K, pose = torch.as_tensor(K, dtype=torch.float32), torch.as_tensor(world_from_camera, dtype=torch.float32)
    pixels = torch.as_tensor(np.asarray(pixels), dtype=torch.float32)
    origins, directions = pixel_rays(K[None], pose[None], pixels[None])
    entry, exit_, _ = ray_bounds(origins, directions, box, near, far)
    N = pixels.shape[0]
    surface = origins[0] + exit_[0, :, None] * directions[0]
    jacobian = None if n_commands is None else torch.zeros(N, 3, n_commands)
    depth, opacity = exit_[0].clone(), torch.zeros(N)
    known = np.zeros(N, bool) if depth_guess is None or guided <= 0 else np.isfinite(depth_guess)
    rendered = np.ones(N, bool) if skip is None else ~np.asarray(skip, bool)
    groups = [(np.flatnonzero(known & rendered), "guided"), (np.flatnonzero(~known & rendered), "full")]
    for rows, kind in groups:
        if rows.size == 0:
            continue
        o, d, low, high = origins[:, rows], directions[:, rows], entry[:, rows], exit_[:, rows]
        if kind == "guided":
            centre = torch.as_tensor(depth_guess[rows], dtype=torch.float32)
            offsets = torch.linspace(-guide_width_m, guide_width_m, guided)
            depths = torch.minimum(torch.maximum(centre[None, :, None] + offsets, low[..., None]), high[..., None])
            out = render_rays(query, o, d, depths, backdrop=high)
        else:
            out = render_coarse_to_fine(query, o, d, low, high, coarse=coarse, fine=fine)
        if jacobian is None:
            jacobian = torch.zeros(N, 3, out.jacobian.shape[-1])
        index = torch.as_tensor(rows)
        surface[index], jacobian[index] = out.surface[0], out.jacobian[0]
        # The surface point's own depth along its ray, not the rendered depth (which puts what a
        # ray misses at its far end).
        along = ((out.surface[0] - o[0]) * d[0]).sum(-1) / (d[0] * d[0]).sum(-1)
        depth[index], opacity[index] = along, out.opacity[0]
    if jacobian is None:
        raise ValueError("no ray was rendered: pass n_commands to size the Jacobian")
    return surface, jacobian, depth, opacity


# --- the controller over a trained model ---------------------------------------------------------

def _per_point(state: np.ndarray | None, n: int, fill) -> np.ndarray:
    """A per-point state kept from the last step, or ``fill`` for every point when there is none or
    the points are not the same ones (their number changed)."""
    return state if state is not None and len(state) == n else np.full(n, fill)


@dataclass
class EncodedFrame:
    """A frame the controller has encoded (:meth:`JacobianController.encode`), with how long it took:
    the loop encodes on a second thread while it tracks the points in the same frame."""

    encoding: object  # njf_model.field.Encoding
    seconds: float


@dataclass
class StepResult:
    du: np.ndarray                 # (n,) normalised command change
    used: np.ndarray               # (N,) bool: points that took part in the solve
    error: np.ndarray              # (N, d) desired motion (px or m)
    surface: np.ndarray            # (N, 3) rendered surface points, world
    timings_s: dict = field(default_factory=dict)  # encode, render, solve
    corrected: bool = False        # the solve used the online-corrected Jacobians


class JacobianController:
    """One camera's controller over a :class:`~njf_model.inference.TrainedModel`.

    ``step`` takes the frame at the model's resolution with the camera (K scaled to it), or the
    frame already encoded (:meth:`encode`, ``encoded=``), the tracked points (N, 2) in its pixels,
    their targets ((N, 2) pixels or (N, 3) world metres), a visibility mask and the current
    normalised command u (n,); it returns the δu to send."""

    def __init__(self, model, K, world_from_camera, params: ControlParams = ControlParams()):
        self.model, self.params = model, params
        self.K, self.pose = np.asarray(K, np.float64), np.asarray(world_from_camera, np.float64)
        self._K_t = torch.as_tensor(self.K, dtype=torch.float32)
        self._pose_t = torch.as_tensor(self.pose, dtype=torch.float32)
        self.depth_guess: np.ndarray | None = None
        self.confirmed: np.ndarray | None = None  # per point: its ray has rendered a full hit
        self.empty: np.ndarray | None = None  # per point: its ray's last full render showed nothing
        self._steps = 0
        self.damping_scale = 1.0  # λ = damping_scale x params.damping (adaptive_damping)
        self.steps_at_cap = 0  # consecutive judged steps with damping_scale at max_damping_scale
        self._last_step: tuple | None = None  # (targets, used, error, predicted error after the step)
        self.residual: np.ndarray | None = None  # (N, 2, n) online correction of the 2D Jacobians
        self._last_motion: tuple | None = None  # (points, used, model's J, du) of the last step
        # The gate: decaying mean squared miss (px²) of the motion predicted by the model's Jacobians
        # alone and by the corrected ones, each predicted before the step was seen.
        self.miss_model: float | None = None
        self.miss_corrected: float | None = None

    def reset(self) -> None:
        self.depth_guess, self.confirmed, self.empty, self._steps = None, None, None, 0
        self.damping_scale, self._last_step, self.steps_at_cap = 1.0, None, 0
        self.residual, self._last_motion = None, None
        self.miss_model, self.miss_corrected = None, None

    def _correct(self, points: np.ndarray, visible: np.ndarray) -> None:
        """Broyden's update of the residuals from the motion the last step's δu made, and the gate's
        record of how well each Jacobian predicted that motion."""
        last, self._last_motion = self._last_motion, None
        if last is None or self.residual is None:
            return
        before, used, J_model, du = last
        norm2 = float(du @ du)
        rows = used & np.asarray(visible, bool)
        if norm2 < 1e-8 or not rows.any() or len(before) != len(points):
            return
        moved = points[rows] - before[rows]
        # the residuals are as the last step had them: only this update changes them
        miss = moved - (J_model[rows] + self.residual[rows]) @ du
        miss_model = moved - J_model[rows] @ du
        decay = self.params.correction_memory
        for name, value in (("miss_model", miss_model), ("miss_corrected", miss)):
            now, kept = float(np.mean(np.sum(value ** 2, -1))), getattr(self, name)
            setattr(self, name, now if kept is None else decay * kept + (1 - decay) * now)
        self.residual[rows] += self.params.correction * miss[:, :, None] * du[None, None, :] / norm2

    def correction_trusted(self) -> bool:
        """Whether the solve uses the corrected Jacobians: always once learnt without the gate; with it,
        only while they have predicted the observed motion better than the model's alone."""
        if not self.params.gate_correction:
            return True
        return self.miss_corrected is not None and self.miss_corrected < self.miss_model

    def _judge_last_step(self, targets: np.ndarray, used: np.ndarray, error: np.ndarray) -> None:
        """Trust-region bookkeeping: how much of its predicted error reduction the last step achieved."""
        last, self._last_step = self._last_step, None
        if last is None or not self.params.adaptive_damping:
            return
        last_targets, last_used, last_error, predicted = last
        if last_targets.shape != targets.shape or not np.array_equal(last_targets, targets):
            self.damping_scale, self.steps_at_cap = 1.0, 0  # a new reference step: a new local problem
            return
        both = last_used & used
        if not both.any():
            return
        before_i = np.sum(last_error[both] ** 2, -1)
        before = float(np.mean(before_i))
        expected_i = before_i - np.sum(predicted[both] ** 2, -1)
        expected = float(np.mean(expected_i))
        achieved_i = before_i - np.sum(error[both] ** 2, -1)
        achieved = float(np.mean(achieved_i))
        if expected <= 1e-12 * max(before, 1e-12):
            return
        ratio = achieved / expected
        # the measured reduction's standard error, from its spread over the points
        uncertainty = self.params.judge_sigmas * float(np.std(achieved_i - expected_i)) / np.sqrt(len(achieved_i))
        if achieved + uncertainty < 0.25 * expected:
            self.damping_scale = min(self.damping_scale * 4.0, self.params.max_damping_scale)
        elif ratio > 0.75:
            self.damping_scale = max(self.damping_scale / 2.0, 1.0)
        capped = self.damping_scale >= self.params.max_damping_scale
        self.steps_at_cap = self.steps_at_cap + 1 if capped else 0
        if self.params.damping_patience and self.steps_at_cap >= self.params.damping_patience:
            self.damping_scale, self.steps_at_cap = 1.0, 0

    def encode(self, image: np.ndarray, u: np.ndarray) -> EncodedFrame:
        """Encode the frame; ``u``: the command it shows (the one just sent), which a run whose
        Jacobian sees the command needs. Safe to call on another thread than :meth:`step`."""
        start = time.perf_counter()
        encoding = self.model.encode(image, self.K, self.pose, u)
        return EncodedFrame(encoding, time.perf_counter() - start)

    def step(self, image: np.ndarray | None, points: np.ndarray, targets: np.ndarray, visible: np.ndarray,
             u: np.ndarray, encoded: EncodedFrame | None = None, image_target: ImageTarget | None = None,
             live_gray: np.ndarray | None = None) -> StepResult:
        """One command change; ``encoded``: the frame already encoded (:meth:`encode`; ``image`` may
        then be None), or None to encode ``image`` here. With ``image_target`` (2D targets) the step
        solves on the image residual of ``live_gray`` (the frame at the tracking resolution) around the
        points' targets instead of on the points' own error (:class:`ImageTarget`), undamped by the trust
        region: what it judges is the points' error, which this step does not aim at."""
        if image_target is not None and np.shape(targets)[-1] != 2:  # before any rendering is spent
            raise ValueError("the image step servos image points: pass 2D targets with image_target")
        p, timings, corrected, J_model = self.params, {}, False, None
        if encoded is None:
            encoded = self.encode(image, u)
        encoding, timings["encode"] = encoded.encoding, encoded.seconds
        start = time.perf_counter()
        n = len(points)
        previous = _per_point(self.depth_guess, n, np.nan)  # NaN: no guess, render coarse-to-fine
        confirmed = _per_point(self.confirmed, n, False)
        # A ray that showed nothing (a point that left the robot, or never was on it) costs a full
        # coarse-to-fine render for nothing: it is looked at again only every few steps, staggered
        # over the points so each step renders a share of them.
        empty = _per_point(self.empty, n, False)
        skip = empty & ((np.arange(n) + self._steps) % max(p.recheck_every, 1) != 0)
        self._steps += 1
        surface, J3, depth, opacity = surface_jacobians(
            self.model.field.bind(encoding), self._K_t, self._pose_t, points, self.model.near,
            self.model.far, depth_guess=previous, coarse=self.model.coarse, fine=self.model.fine,
            guided=p.guided_samples, guide_width_m=p.guide_width_m, box=self.model.box, skip=skip,
            n_commands=len(u))
        # A guided ray holds only part of a soft surface's opacity, so it counts with less; but only for a
        # point whose ray once rendered a full hit.
        hit = opacity.numpy() >= np.where(confirmed & np.isfinite(previous), p.min_guided_opacity, p.min_opacity)
        self.confirmed = confirmed | hit
        # A ray that rendered some surface, too little to count (a silhouette pixel), still gets a depth
        # guess: next step it is rendered around it, cheaply, instead of coarse-to-fine again.
        seen = (opacity.numpy() >= p.min_guess_opacity) & ~np.isfinite(previous)
        self.depth_guess = np.where(hit | seen, depth.numpy(), previous)  # a miss keeps its last guess
        self.empty = np.where(skip, empty, ~np.isfinite(self.depth_guess))
        if targets.shape[-1] == 2:
            J = projection_jacobians(surface, J3, self._K_t, self._pose_t).numpy().astype(np.float64)
            error = np.asarray(targets, np.float64) - points
            if p.correction > 0:
                if self.residual is None or len(self.residual) != n:  # new points: nothing learnt about them
                    self.residual, self._last_motion = np.zeros((n, 2, len(u))), None
                    self.miss_model, self.miss_corrected = None, None
                self._correct(np.asarray(points, np.float64), visible)
                J_model = J
                corrected = self.correction_trusted()
                if corrected:
                    J = J + self.residual
        else:
            J, error = J3.numpy().astype(np.float64), np.asarray(targets, np.float64) - surface.numpy()
        timings["render"] = time.perf_counter() - start
        start = time.perf_counter()
        used = np.asarray(visible, bool) & hit & np.isfinite(error).all(-1)
        self._judge_last_step(np.asarray(targets, np.float64), used, error)
        damped = replace(p, damping=p.damping * self.damping_scale)
        # Too few points leave δu barely determined (fewer equations than commands, or nearly): hold
        # still rather than act on them; a loop whose tracker lost the robot must not drive the joints
        # to their limits.
        if used.sum() < p.min_points:
            used = np.zeros_like(used)
        if not used.any():
            du = np.zeros(len(u))
        elif image_target is not None:
            du = solve_image(J[used], np.asarray(targets, np.float64)[used], live_gray, image_target, u, p)
        else:
            du = solve(J[used], error[used], u, damped)
        if used.any():
            predicted = np.where(used[:, None], error - np.einsum("ndk,k->nd", np.nan_to_num(J), du), 0.0)
            self._last_step = (np.array(targets, np.float64), used, np.where(used[:, None], error, 0.0), predicted)
            if p.correction > 0 and targets.shape[-1] == 2:
                self._last_motion = (np.array(points, np.float64), used, J_model, du.copy())
        timings["solve"] = time.perf_counter() - start
        return StepResult(du, used, error, surface.numpy(), timings, corrected)
