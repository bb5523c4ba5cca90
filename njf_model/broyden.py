"""The model-free baseline: uncalibrated visual servoing with an online Broyden-updated image
Jacobian (the family of the paper's DIJE reference, Jagersand et al.).

No model and no camera calibration: the image Jacobian of the stacked tracked points,
s = (x_1, y_1, ..., x_N, y_N) (2N,) per normalised command (2N x n), is estimated online.

- Initialisation by exploration: each channel in turn is moved by ``probe``; the points'
  measured motion divided by the probe is that channel's column. These n moves count against
  the same step budget as the controller's.
- Every later step solves the same damped, bounded least squares as the NJF controller
  (:func:`njf_model.control.solve`) and then corrects the estimate with Broyden's rank-one
  update from the motion actually observed:  J <- J + α (Δs - J Δu) Δuᵀ / (Δuᵀ Δu).
  The NJF controller's Huber scale (``robust_px``) is not applied: it made this baseline worse
  on every task it was measured on (docs/control-history.md), and a setting tried on NJF should
  not weaken the baseline it is compared with. At the last reference step of a task whose
  ``final_alignment`` is "image", the solve is on the image residual through this estimate instead,
  as the NJF controller's is through the field's Jacobians (:func:`njf_model.control.solve_image`).

Points not seen in both frames are left out of the update (their rows keep their estimate).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from njf_model.control import ControlParams, ImageTarget, solve, solve_image


@dataclass(frozen=True)
class BroydenParams:
    probe: float = 0.05        # exploratory move per channel, normalised units
    alpha: float = 0.5         # Broyden update rate
    min_step: float = 1e-4     # |Δu| below this: no update (nothing to learn from)


class BroydenController:
    """Online image-Jacobian servoing of N tracked points with n commands."""

    def __init__(self, n_points: int, n_commands: int, params: BroydenParams = BroydenParams(),
                 control: ControlParams = ControlParams()):
        self.params, self.control = params, replace(control, robust_px=0.0)  # plain least squares, as above
        self.J = np.zeros((n_points, 2, n_commands))
        self.n = n_commands
        self._probing = 0  # next channel to probe; n when done
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (points, visible, du)
        self._probe_channel: int | None = None  # the channel the last move probed

    @property
    def exploring(self) -> bool:
        return self._probing < self.n

    def observe(self, points: np.ndarray, visible: np.ndarray) -> None:
        """Measure the motion since the last command and update the Jacobian estimate."""
        if self._last is None:
            return
        before, seen, du = self._last
        both = seen & visible
        motion = points - before
        norm2 = float(du @ du)
        if norm2 < self.params.min_step ** 2 or not both.any():
            self._probe_channel = None
            return
        if self._probe_channel is not None:  # exploration: this move sets one column
            c = self._probe_channel
            self.J[both, :, c] = motion[both] / du[c]
            self._probe_channel = None
            return
        predicted = self.J[both] @ du
        self.J[both] += self.params.alpha * (motion[both] - predicted)[:, :, None] * du[None, None, :] / norm2

    def step(self, points: np.ndarray, targets: np.ndarray, visible: np.ndarray, u: np.ndarray,
             image_target: ImageTarget | None = None, live_gray: np.ndarray | None = None) -> np.ndarray:
        """δu for the current points (N, 2), targets (N, 2) and command u (n,); call :meth:`observe`
        with the points measured after it was sent. With ``image_target`` the solve is on the image
        residual of ``live_gray`` through the estimated Jacobian, as the NJF controller's can be
        (:class:`~njf_model.control.ImageTarget`)."""
        if self.exploring:
            c = self._probing
            self._probing += 1
            du = np.zeros(self.n)
            du[c] = self.params.probe if u[c] + self.params.probe <= 1.0 else -self.params.probe
            self._probe_channel = c
        else:
            error = np.asarray(targets, np.float64) - points
            used = np.asarray(visible, bool) & (np.abs(self.J).sum(axis=(1, 2)) > 0)
            if not used.any():
                du = np.zeros(self.n)
            elif image_target is not None:
                du = solve_image(self.J[used], np.asarray(targets, np.float64)[used], live_gray, image_target, u,
                                 self.control)
            else:
                du = solve(self.J[used], error[used], u, self.control)
        self._last = (points.copy(), np.asarray(visible, bool).copy(), du.copy())
        return du
