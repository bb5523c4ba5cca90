"""Ground truth from the simulator: exact robot flow, marker points, the marker Jacobian.

These are the measuring instrument for every estimator (flow, tracks, Jacobian, control), so
they come from the bodies' true poses, never from an estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from njf_data.commands import normalize

from .model import geom_local_aabb_points, marker_sites
from .rig import Camera
from .robot import SimRobot
from .scene import SimScene

OCCLUSION_TOLERANCE_M = 0.003  # plus OCCLUSION_TOLERANCE_FRACTION of the depth
OCCLUSION_TOLERANCE_FRACTION = 0.01


@dataclass(frozen=True)
class Markers:
    """Named points fixed on the robot's surface.

    names (M,); body_indices (M,) robot body index (into scene.robot_body_names);
    points_body (M, 3) metres in that body's frame. One marker is named "tip".
    """

    names: list[str]
    body_indices: np.ndarray
    points_body: np.ndarray

    @classmethod
    def for_scene(cls, scene: SimScene) -> "Markers":
        """The model's njf_marker_* sites if it has any, else points chosen generically: the
        two ends of the longest axis of each robot body's largest geom, plus "tip", the geom
        surface point farthest from the robot's base at the home pose."""
        model = scene.model
        body_index = {body: index for index, body in enumerate(scene.robot_bodies)}
        sites = marker_sites(model)
        if sites:
            return cls(
                names=[name for name, _ in sites],
                body_indices=np.array([body_index[model.site_bodyid[s]] for _, s in sites]),
                points_body=np.array([model.site_pos[s] for _, s in sites], dtype=float),
            )
        return cls._generic(scene, body_index)

    @classmethod
    def _generic(cls, scene: SimScene, body_index: dict) -> "Markers":
        model = scene.model
        names, bodies, points = [], [], []
        for body in scene.robot_bodies:
            geoms = [g for g in scene.robot_geoms if model.geom_bodyid[g] == body]
            if not geoms:
                continue
            largest = max(geoms, key=lambda g: float(np.prod(model.geom_aabb[g, 3:])))
            for end, point in zip("ab", geom_local_aabb_points(model, largest)):
                names.append(f"{model.body(body).name or f'body{body}'}_{end}")
                bodies.append(body_index[body])
                points.append(point)
        # The tip: over every robot geom's end points, the farthest from the base at home.
        data = mujoco.MjData(model)
        data.qpos[[c.qpos_address for c in scene.channels]] = scene.home_command()
        mujoco.mj_kinematics(model, data)
        base = data.xpos[scene.robot_bodies[0]]
        best = None
        for g in scene.robot_geoms:
            body = model.geom_bodyid[g]
            for point in geom_local_aabb_points(model, g):
                world = data.xpos[body] + data.xmat[body].reshape(3, 3) @ point
                distance = float(np.linalg.norm(world - base))
                if best is None or distance > best[0]:
                    best = (distance, body, point)
        names.append("tip")
        bodies.append(body_index[best[1]])
        points.append(best[2])
        return cls(names, np.array(bodies), np.array(points, dtype=float))

    def positions(self, robot: SimRobot) -> np.ndarray:
        """(M, 3) metres: the markers in the world frame at the robot's current state."""
        _, world_from_body = robot.body_poses()
        poses = world_from_body[self.body_indices]
        return np.einsum("mij,mj->mi", poses[:, :3, :3], self.points_body) + poses[:, :3, 3]


@dataclass
class RobotFlow:
    """Exact forward flow t -> t+1 of one camera.

    flow (H, W, 2) float32 pixels (dx, dy), 0 off the robot; robot (H, W) bool: the pixel
    shows the robot at t (the flow is defined there); occluded (H, W) bool: the robot point
    of that pixel is hidden or out of view at t+1 (only ever True on robot pixels).
    """

    flow: np.ndarray
    robot: np.ndarray
    occluded: np.ndarray


def robot_flow(camera: Camera, depth_t: np.ndarray, segmentation_t: np.ndarray,
               world_from_body_t: np.ndarray, world_from_body_t1: np.ndarray,
               depth_t1: np.ndarray, *, tolerance_m: float = OCCLUSION_TOLERANCE_M,
               tolerance_fraction: float = OCCLUSION_TOLERANCE_FRACTION) -> RobotFlow:
    """Move every robot pixel of frame t with its body to t+1 and project it again.

    depth_t / depth_t1: clean z-depth (H, W) metres; segmentation_t (H, W) robot body index
    or -1; world_from_body_t / _t1 (B, 4, 4) from `SimRobot.body_poses()`. A point counts as
    occluded at t+1 if it leaves the image or lies behind the depth rendered at t+1 by more
    than tolerance_m + tolerance_fraction * depth.
    """
    height, width = depth_t.shape
    flow = np.zeros((height, width, 2), np.float32)
    occluded = np.zeros((height, width), bool)
    robot = (segmentation_t >= 0) & (depth_t > 0)
    rows, cols = np.nonzero(robot)
    if rows.size == 0:
        return RobotFlow(flow, robot, occluded)
    points_world = camera.lift(np.stack([cols, rows], axis=1), depth_t[rows, cols])
    # Each point moves rigidly with its body: world_from_body_t1 @ inv(world_from_body_t).
    motion = world_from_body_t1 @ np.linalg.inv(world_from_body_t)  # (B, 4, 4)
    per_point = motion[segmentation_t[rows, cols]]
    moved = np.einsum("pij,pj->pi", per_point[:, :3, :3], points_world) + per_point[:, :3, 3]
    pixels, z_next = camera.project(moved)
    flow[rows, cols, 0] = pixels[:, 0] - cols
    flow[rows, cols, 1] = pixels[:, 1] - rows
    u = np.round(pixels[:, 0]).astype(int)
    v = np.round(pixels[:, 1]).astype(int)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (z_next > 0)
    rendered = np.zeros_like(z_next)
    rendered[inside] = depth_t1[v[inside], u[inside]]
    hidden = (rendered <= 0) | (z_next > rendered + tolerance_m + tolerance_fraction * rendered)
    occluded[rows, cols] = ~inside | hidden
    return RobotFlow(flow, robot, occluded)


def marker_jacobian(robot: SimRobot, markers: Markers, *, epsilon: float = 0.02,
                    speed_tolerance: float = 1e-5, max_time: float = 3.0) -> np.ndarray:
    """True Jacobian d(marker positions)/d(normalised command), (M, 3, n) metres per unit.

    Central finite differences from the current state: for each channel the servo target is
    moved by -epsilon and +epsilon (normalised units), the robot settles, the markers are
    measured, and the state is restored exactly (physics and command path) before the next
    probe and at the end; the robot's rng is not consumed.

    Backlash and jerk are bypassed during the probes: the probes move the servo target
    directly. With backlash on, a probe smaller than the dead band would move nothing and a
    larger one would mix in the band's hysteresis, so the Jacobian reported is that of the
    backlash-free mechanism at the current target (gravity sag and servo compliance
    included) -- the mechanism's differential kinematics. Near a range limit the probe is
    clipped and the difference uses the command change actually applied.
    """
    saved = robot.save_state()
    low, high = robot.command_low, robot.command_high
    step_raw = epsilon * (high - low) / 2
    base = robot.target
    jacobian = np.zeros((len(markers.names), 3, len(base)))
    try:
        with robot.imperfections_bypassed():
            for channel in range(len(base)):
                measured = []
                for sign in (-1.0, 1.0):
                    robot.restore_state(saved)
                    command = base.copy()
                    command[channel] = np.clip(base[channel] + sign * step_raw[channel],
                                               low[channel], high[channel])
                    robot.set_command(command)
                    robot.settle(speed_tolerance=speed_tolerance, max_time=max_time)
                    measured.append((markers.positions(robot),
                                     normalize(robot.target, low, high)[channel]))
                (minus, u_minus), (plus, u_plus) = measured
                jacobian[:, :, channel] = (plus - minus) / (u_plus - u_minus)
    finally:
        robot.restore_state(saved)
    return jacobian
