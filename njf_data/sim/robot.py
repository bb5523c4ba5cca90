"""The simulated robot: commands in, settled poses out, with cheap-servo imperfections.

Command path, per channel, in raw joint units (radians or metres):

    command u --clip to safe range--> u --backlash (play operator)--> target
    servo set point(t) = target + jerk(t)

Backlash: the effective target only moves when the command leaves a band of +-half the dead
band around it, and then it drags along at the band's edge (a mechanical "play" operator).
So a command change smaller than the band moves nothing, and the settled pose depends on the
direction the command came from. Jerk: each move starts with a random overshoot of the set
point (normal, std `jerk`), decaying as a damped oscillation, so motion is not a clean step.
Both are generic: their sizes come from the MJCF's njf_backlash_deg / njf_jerk_deg custom
numerics (poppy-arm turns them on) or from the constructor.

Position actuators receive the set point directly (ctrl = gear * set point). Motor (torque)
actuators get a software PD loop with gravity/bias compensation, its gains chosen from the
joint's inertia so that it settles in a few tenths of a second.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import mujoco
import numpy as np

from .options import apply_joint_couplings
from .scene import SimScene

JERK_DECAY_S = 0.06  # time constant of the overshoot's decay
JERK_FREQUENCY_HZ = 8.0  # its oscillation
PD_BANDWIDTH_RAD_S = 30.0  # software PD loop for motor actuators: natural frequency
PD_DAMPING_RATIO = 1.0


@dataclass
class RobotState:
    """Everything needed to put the robot back exactly where it was (see save/restore)."""

    physics: np.ndarray
    command: np.ndarray
    target: np.ndarray
    jerk_amplitude: np.ndarray
    time_since_command: float
    rng_state: dict


class SimRobot:
    """One simulated robot in its scene.

    Attributes: `command_names` (n,), `command_low`/`command_high` (n,) raw safe range,
    `data` (the MjData), `rng` (seeded; only the jerk draws from it).
    """

    def __init__(self, scene: SimScene, *, seed: int = 0, backlash: float | None = None,
                 jerk: float | None = None):
        """`backlash` (dead band width) and `jerk` (overshoot std), in degrees, override the
        model's njf_backlash_deg / njf_jerk_deg for hinge channels; None keeps the model's.
        Slide channels always use the model's njf_backlash_m / njf_jerk_m."""
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        self.rng = np.random.default_rng(seed)
        channels = scene.channels
        self.command_names = [c.name for c in channels]
        self.command_low = np.array([c.low for c in channels])
        self.command_high = np.array([c.high for c in channels])
        self._qpos_addresses = np.array([c.qpos_address for c in channels])
        self._dof_addresses = np.array([c.dof_address for c in channels])
        self._actuators = np.array([c.actuator_id for c in channels])
        self._gears = np.array([c.gear for c in channels])
        self._is_motor = np.array([c.drive == "motor" for c in channels])
        hinge = np.array([c.joint_type == "hinge" for c in channels])
        options = scene.options
        backlash_deg = options.backlash_deg if backlash is None else backlash
        jerk_deg = options.jerk_deg if jerk is None else jerk
        self.backlash_half_width = np.where(hinge, np.radians(backlash_deg), options.backlash_m) / 2
        self.jerk_std = np.where(hinge, np.radians(jerk_deg), options.jerk_m)
        self._imperfections_on = True

        home = scene.home_command()
        self.data.qpos[self._qpos_addresses] = home
        apply_joint_couplings(self.model, self.data.qpos)  # coupled joints start where they belong
        self._command = home.copy()
        self._target = home.copy()
        self._jerk_amplitude = np.zeros(len(channels))
        self._time_since_command = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._pd_kp, self._pd_kd = self._motor_gains()
        self._apply_control()

    # -- commands ---------------------------------------------------------------------------
    @property
    def command(self) -> np.ndarray:
        """(n,) raw: the last command (after clipping to the safe range)."""
        return self._command.copy()

    @property
    def target(self) -> np.ndarray:
        """(n,) raw: the servo target after backlash (what the joint settles towards)."""
        return self._target.copy()

    def set_command(self, u_raw: np.ndarray) -> None:
        """Command all channels; (n,) raw units. Values outside the safe range are clipped."""
        u = np.clip(np.asarray(u_raw, dtype=float), self.command_low, self.command_high)
        if u.shape != self._command.shape:
            raise ValueError(f"command must have shape {self._command.shape}, got {u.shape}")
        previous = self._target.copy()
        if self._imperfections_on:
            # Play operator: drag the target so the command stays within +-half width of it.
            self._target = np.clip(self._target, u - self.backlash_half_width,
                                   u + self.backlash_half_width)
            moved = self._target != previous
            self._jerk_amplitude = np.where(moved, self.rng.normal(0.0, 1.0, len(u)) * self.jerk_std, 0.0)
        else:
            self._target = u.copy()
            self._jerk_amplitude = np.zeros(len(u))
        self._command = u
        self._time_since_command = 0.0

    @contextlib.contextmanager
    def imperfections_bypassed(self):
        """Within this block, commands go straight to the servo targets (no backlash, no
        jerk, no random draws). Used by the finite-difference Jacobian."""
        previous = self._imperfections_on
        self._imperfections_on = False
        try:
            yield
        finally:
            self._imperfections_on = previous

    def set_point(self) -> np.ndarray:
        """(n,) raw: the servo set point now, target plus the decaying jerk."""
        t = self._time_since_command
        wobble = np.exp(-t / JERK_DECAY_S) * np.cos(2 * np.pi * JERK_FREQUENCY_HZ * t)
        return self._target + self._jerk_amplitude * wobble

    # -- physics ----------------------------------------------------------------------------
    def _motor_gains(self):
        """PD gains per channel from the joint's diagonal inertia at the home pose."""
        full_inertia = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, self.data, full_inertia)
        inertia = full_inertia[self._dof_addresses, self._dof_addresses] + self.model.dof_armature[self._dof_addresses]
        kp = inertia * PD_BANDWIDTH_RAD_S ** 2
        kd = inertia * 2 * PD_DAMPING_RATIO * PD_BANDWIDTH_RAD_S
        return kp, kd

    def _apply_control(self) -> None:
        set_point = self.set_point()
        ctrl = self._gears * set_point
        if self._is_motor.any():
            q = self.data.qpos[self._qpos_addresses]
            qdot = self.data.qvel[self._dof_addresses]
            # Torque on the joint; qfrc_bias cancels gravity and Coriolis forces.
            torque = (self._pd_kp * (set_point - q) - self._pd_kd * qdot
                      + self.data.qfrc_bias[self._dof_addresses])
            ctrl = np.where(self._is_motor, torque / self._gears, ctrl)
        limited = self.model.actuator_ctrllimited[self._actuators].astype(bool)
        ranges = self.model.actuator_ctrlrange[self._actuators]
        ctrl = np.where(limited, np.clip(ctrl, ranges[:, 0], ranges[:, 1]), ctrl)
        self.data.ctrl[self._actuators] = ctrl

    def step(self, n_steps: int = 1) -> None:
        """Advance physics by n timesteps, updating the servo set points every step."""
        for _ in range(n_steps):
            self._apply_control()
            mujoco.mj_step(self.model, self.data)
            self._time_since_command += self.model.opt.timestep

    def settle(self, *, speed_tolerance: float = 2e-3, max_time: float = 3.0,
               quiet_time: float = 0.02, min_time: float = 0.05) -> tuple[bool, float]:
        """Step physics until every joint speed stays under `speed_tolerance` (rad/s or m/s)
        for `quiet_time` seconds, or until `max_time` seconds of sim time have passed.

        Returns (settled, sim seconds taken). The jerk keeps the joints moving until it has
        decayed, so settling also waits for that.
        """
        timestep = self.model.opt.timestep
        quiet_steps_needed = max(1, int(round(quiet_time / timestep)))
        quiet_steps, elapsed = 0, 0.0
        while elapsed < max_time:
            self.step()
            elapsed += timestep
            still = np.max(np.abs(self.data.qvel), initial=0.0) < speed_tolerance
            quiet_steps = quiet_steps + 1 if still else 0
            if quiet_steps >= quiet_steps_needed and elapsed >= min_time:
                return True, elapsed
        return False, elapsed

    # -- state ------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        """(n,) raw: the commanded joints' positions (radians or metres), channel order."""
        return self.data.qpos[self._qpos_addresses].copy()

    def body_poses(self) -> tuple[list[str], np.ndarray]:
        """(names (B,), world_from_body (B, 4, 4)) for every robot body, in world frame."""
        bodies = self.scene.robot_bodies
        poses = np.zeros((len(bodies), 4, 4))
        poses[:, :3, :3] = self.data.xmat[bodies].reshape(-1, 3, 3)
        poses[:, :3, 3] = self.data.xpos[bodies]
        poses[:, 3, 3] = 1.0
        return list(self.scene.robot_body_names), self.scene.world_from_mujoco @ poses

    def save_state(self) -> RobotState:
        """A snapshot of physics (qpos, qvel, act, warm start, ctrl, time) and command path."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, physics, spec)
        return RobotState(physics, self._command.copy(), self._target.copy(),
                          self._jerk_amplitude.copy(), self._time_since_command,
                          self.rng.bit_generator.state)

    def restore_state(self, state: RobotState) -> None:
        """Put the robot back exactly into a saved state (bit-identical physics)."""
        mujoco.mj_setState(self.model, self.data, state.physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        self._command = state.command.copy()
        self._target = state.target.copy()
        self._jerk_amplitude = state.jerk_amplitude.copy()
        self._time_since_command = state.time_since_command
        self.rng.bit_generator.state = state.rng_state
        mujoco.mj_forward(self.model, self.data)
