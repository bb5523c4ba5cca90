"""The closed loop in the sim: the one place that joins the controller with the simulator.

    filmed = SimWorld.for_task(task, robot, camera, count, w, h, reference=True)  # nominal robot, clean
    reference = make_reference(filmed, task, views)               # the "teleoperated" video, tracked
    world = SimWorld.for_task(task, robot, camera, count, w, h, scenario)  # task's options, scenario
    result = run_loop(world, reference, task, views, "njf", ...)  # or "broyden"

The reference: the task's scripted command sequence (standing in for teleoperation) executed in
the sim and seen by the control camera. Its points are the tracker's: a grid of queries on its
first frame chained through its frames with DIS flow (:func:`njf_data.motion.tracking.track_points`),
kept where the robot moves. At run time the current position of every reference point is found
by tracking it from the current reference frame into the live frame (pyramidal Lucas-Kanade on the
points, checked by tracking back: a point that does not return within ``fb_px`` is not visible; then,
where the run's field has rendered the robot's mask in the reference frame, refined on the window's
robot pixels only, :mod:`njf_data.motion.masked_lk`; with the task's ``live_check_px``, a match the
live video contradicts is not seen on that frame, or with ``live_check_action`` "follow" is taken
where the live video took the point, :func:`wrong_matches`), so the desired motion never
accumulates chaining drift. The loop first brings the robot to the reference's first
frame, then advances one reference step whenever the RMS desired motion is under the task's
``advance_px`` (``final_px`` for the last step, where it stops), or stops at ``max_steps``; with
``final_patience`` it also stops once the last step's RMS has stopped falling.

Images: the sim renders the rig camera at the capture resolution, or at the tracking resolution
where that is finer (:func:`film_size`); the model sees it resized to the run's resolution (K scaled
exactly); tracking runs at ``track_scale`` times that resolution and
every position, threshold and Jacobian is in pixels of the run's resolution. Markers and joint
positions are read from the sim for evaluation only; the controllers never see them.
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from njf_data.commands import denormalize  # noqa: E402
from njf_data.errors import NjfError  # noqa: E402
from njf_data.motion.flow import dis_estimator, gray  # noqa: E402
from njf_data.motion.masked_lk import refine, refine_pyramid, residuals, template_pyramid  # noqa: E402
from njf_data.motion.tracking import TrackParams, track_points  # noqa: E402
from njf_data.shards.resample import resize_rgb, scale_intrinsics  # noqa: E402
from njf_data.sim import Markers, SimRenderer, SimRobot, load_scene, make_rig  # noqa: E402
from njf_data.sim.scene import MAX_RENDER_SIZE  # noqa: E402
from njf_model.broyden import BroydenController, BroydenParams  # noqa: E402
from njf_model.control import (ControlParams, ImageTarget, JacobianController, blur_gray,  # noqa: E402
                               surface_jacobians)

TASKS_DIR = Path(__file__).parent / "tasks"
SCENARIOS = ("clean", "occluded", "background", "texture")
SETTLE_S = 0.6  # sim seconds the robot gets to move after each command
FINGERTIP_PREFIX = "fingertip"  # markers (sites njf_marker_fingertip_*) that the fingertip error uses
# A reference step counts as reached only while this fraction of its points is tracked. Not a half:
# the occluded scenes' posts hide 55-60% of poppy's points for good, and at 0.5 neither controller
# could ever advance; a quarter (50 of 200 points) still judges the pose on many points.
MIN_VISIBLE = 0.25
FINAL_GAIN = 0.05  # final_patience: a new low at the last reference step is 5 % under the previous one
RETRY_BELOW = 0.1  # under this share of the points found from reference frame k, look again from k - 1 (locate)


# --- tasks -----------------------------------------------------------------------------------

LIVE_CHECK_ACTIONS = ("drop", "follow")  # Task.live_check_action
TARGET_KINDS = ("2d", "3d")  # image points, or the reference points lifted to the world
FINAL_ALIGNMENTS = ("points", "image")  # Task.final_alignment


@dataclass
class Task:
    name: str
    robot: str
    camera: str
    commands: np.ndarray           # (K, n) normalised, one per reference frame
    targets: str = "2d"            # "2d": image points; "3d": the reference points lifted to the world
    advance_px: float = 1.0
    final_px: float = 0.3
    max_steps: int = 150
    # The most reference steps the loop advances on one frame (0: as many as are under advance_px). A
    # tracker that reports part of the way still to go reads a dense reference's next steps as reached
    # too, and the loop runs many steps ahead of the robot without sending a command.
    max_advance: int = 0
    # After this many commands towards one reference step without getting under advance_px, the loop
    # moves on to the next anyway (0: never). A tracker that has lost part of the robot can read
    # above the threshold for good, and the loop then spends its step budget holding one target.
    advance_after: int = 0
    # At the last reference step, stop once the RMS has not set a new low (by FINAL_GAIN) for this many
    # commands (0: only final_px stops the loop). Lucas-Kanade reads a point that is still some way
    # off as nearly there, so poppy's tasks servo on to a final_px at the tracker's floor; this stops
    # such a loop once its reading has levelled out. Off in poppy's tasks: a loop that holds for tens
    # of steps and then moves on is stopped in its hold (docs/control-history.md, thirty-ninth session).
    final_patience: int = 0
    # Check each reference match against where the live video takes the point (0: off): a match more
    # than this many model px from where the point, followed from the previous frame, is now, and poor
    # on its robot pixels, is contradicted (:func:`wrong_matches`; what becomes of it: live_check_action).
    # The tracker can match a hand turned another way onto its template; the live video shows where
    # the hand went.
    live_check_px: float = 0.0
    # What a match the live check contradicts becomes: "drop", not seen on this frame; "follow", the
    # point where the live video took it from the previous frame. Dropping removes the only pull on a
    # hand whose every match is wrong; following keeps it (docs/control-history.md, fifty-sixth session).
    live_check_action: str = "drop"
    # What the last reference step servos on: "points", the tracked points' distance to their targets;
    # "image", the live frame's difference from the last reference frame on the robot's pixels around
    # the points' targets (control.ImageTarget; 2D targets). The tracker reads a point near its target
    # as part of the way there, and along what one camera barely sees that bias is millimetres; the
    # image's difference is zero only where the robot is as filmed (docs/control-history.md,
    # fifty-seventh session). The stop stays the points' final_px.
    final_alignment: str = "points"
    # With final_alignment "image": the image step takes over from the points' solve only once the points'
    # RMS at the last reference step is under this (model px), and hands back to it while that RMS is
    # over twice this (0: the image from the moment the last step is reached). The image residual is
    # linear over a pixel or two; entered further off, its step follows whatever the frames' difference
    # and the field's Jacobians say there, and where a distal column is wrong it turned a forearm a
    # quarter turn the points would have brought back (docs/control-history.md, fifty-eighth session).
    image_from_px: float = 0.0
    points: int = 200
    track_scale: float | None = None  # tracking resolution / the run's (None: the caller's default)
    refine_levels: int | None = None  # scales of the tracker's weighted refinement (None: MASK_PYRAMID_LEVELS)
    description: str = ""
    robot_options: tuple = ()      # robot options during the loop (a payload), see njf_data/sim/options.py
    reference_robot_options: tuple = ()  # ... while the reference is filmed (the nominal robot by default)
    objects: tuple = ()            # static scene objects (dicts), in the reference and the loop

    def __post_init__(self) -> None:
        # here, not only in from_json: a task whose targets are replaced (control(..., targets=...)) is
        # checked too, and anything but "2d" would otherwise silently run as 3D
        if self.targets not in TARGET_KINDS:
            raise NjfError(f"task {self.name}: targets={self.targets!r} must be one of "
                           f"{', '.join(TARGET_KINDS)} (image points or world points)")
        # likewise a whole-number setting or live_check_px given to control(...) or replace(...)
        for key, zero in (("advance_after", "never move on unreached"), ("final_patience", "stop on final_px only")):
            value = getattr(self, key)
            # bool is an int in Python, but `true` here is a mistake, not one command
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise NjfError(f"task {self.name}: {key}={value!r} must be a whole "
                               f"number of commands, 0 ({zero}) or more")
        levels = self.refine_levels
        if levels is not None and (not isinstance(levels, int) or isinstance(levels, bool) or levels < 1):
            raise NjfError(f"task {self.name}: refine_levels={levels!r} must be a whole number of scales, "
                           "1 (the tracking resolution only) or more")
        for key, zero in (("live_check_px", "no check"), ("image_from_px", "the image throughout the last step")):
            value = getattr(self, key)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                raise NjfError(f"task {self.name}: {key}={value!r} must be a distance in model "
                               f"pixels, 0 ({zero}) or more")
        if self.final_alignment not in FINAL_ALIGNMENTS:
            raise NjfError(f"task {self.name}: final_alignment={self.final_alignment!r} must be one of "
                           f"{', '.join(FINAL_ALIGNMENTS)}")
        if self.live_check_action not in LIVE_CHECK_ACTIONS:
            raise NjfError(f"task {self.name}: live_check_action={self.live_check_action!r} must be one of "
                           f"{', '.join(LIVE_CHECK_ACTIONS)}")

    @classmethod
    def from_json(cls, data: dict) -> Task:
        commands = np.asarray(data["commands"], dtype=np.float64)
        for _ in range(max(0, int(data.get("interpolate", 0)))):  # halve every interval, this many times
            middles = (commands[:-1] + commands[1:]) / 2
            commands = np.insert(commands, np.arange(1, len(commands)), middles, axis=0)
        keys = {"name", "robot", "camera", "targets", "advance_px", "final_px", "max_steps", "max_advance",
                "advance_after", "final_patience", "live_check_px", "live_check_action", "final_alignment",
                "image_from_px", "points", "track_scale", "refine_levels", "description"}
        as_tuples = {k: tuple(data[k]) for k in ("robot_options", "reference_robot_options", "objects") if k in data}
        return cls(commands=commands, **{k: v for k, v in data.items() if k in keys}, **as_tuples)


def list_tasks() -> list[dict]:
    return [json.loads(p.read_text()) | {"file": p.stem} for p in sorted(TASKS_DIR.glob("*.json"))]


def load_task(name: str, robot: str | None = None) -> Task:
    """A task by file path, by bundled file stem ("poppy-square") or by name for ``robot`` ("square")."""
    path = Path(name)
    if path.suffix == ".json" and path.is_file():
        return Task.from_json(json.loads(path.read_text()))
    matches = [t for t in list_tasks() if t["file"] == name or (t["name"] == name and t["robot"] in (robot, None))]
    if not matches:
        known = ", ".join(f"{t['name']} ({t['robot']})" for t in list_tasks())
        raise NjfError(f"no task {name!r} for robot {robot}; bundled tasks: {known}; or give a task JSON file")
    return Task.from_json(matches[0])


# --- the sim side ----------------------------------------------------------------------------

def _occluders(scene, camera) -> list[dict]:
    """Two thin dark posts between the control camera and the robot (no collisions), as scene objects."""
    centre = (scene.bounds_min + scene.bounds_max) / 2
    eye = camera.world_from_camera[:3, 3]
    right = camera.world_from_camera[:3, 0]
    size = np.linalg.norm(scene.bounds_max - scene.bounds_min)
    posts = []
    for index, offset in enumerate((-0.06, 0.1)):
        world = centre + 0.35 * (eye - centre) + offset * size * right
        bottom, top = world - [0, 0, 0.5 * size], world + [0, 0, 0.1 * size]
        posts.append({"name": f"occluder{index}", "shape": "capsule", "fromto": [*bottom, *top],
                      "size": [0.012 * size], "rgba": [0.2, 0.25, 0.3, 1], "textured": False})
    return posts


def _retexture_table(model) -> None:
    """Another table texture, not only another colour: the table's grey noise becomes a patchwork of
    randomly coloured 1 cm squares under a white material (what the training's background replacement
    is meant to make the model indifferent to). Before the renderer is made, which uploads textures."""
    texture = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "njf_table_noise")
    material = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "njf_table")
    if texture < 0 or material < 0:
        return  # a robot with its own floor has no njf table
    width, height = int(model.tex_width[texture]), int(model.tex_height[texture])
    channels, start = int(model.tex_nchannel[texture]), int(model.tex_adr[texture])
    block = max(1, width // 4)  # 4 squares across one 4 cm repeat of the texture
    colours = np.random.default_rng(0).uniform(0.1, 0.95, size=(-(-height // block), -(-width // block), channels))
    image = np.repeat(np.repeat(colours, block, axis=0), block, axis=1)[:height, :width]
    model.tex_data[start:start + width * height * channels] = (image * 255).astype(np.uint8).ravel()
    model.mat_rgba[material] = [1.0, 1.0, 1.0, 1.0]


class SimWorld:
    """The sim robot and one rig camera, as the dataset's rig placed it."""

    def __init__(self, robot: str, camera: str, count: int, width: int, height: int,
                 scenario: str = "clean", seed: int = 0, *, robot_options=(), objects=(),
                 film_size: tuple[int, int] | None = None):
        """`robot_options` and `objects` (see njf_data/sim/options.py) change the robot and the scene
        but not the rig: its cameras come from the bare robot, as in the capture. `film_size` (W, H):
        the control camera films its frames at this resolution instead of the capture's (the same
        camera with more pixels, as a control camera may have), up to what the sim renders."""
        if scenario not in SCENARIOS:
            raise NjfError(f"unknown scenario {scenario!r}; choose from {', '.join(SCENARIOS)}")
        scene = load_scene(robot, options=robot_options, objects=objects)
        ids = [c.id for c in make_rig(scene, count, width, height)]
        if camera not in ids:
            raise NjfError(f"camera {camera!r} is not in the rig ({', '.join(ids)})")
        if scenario == "occluded":
            posts = _occluders(scene, make_rig(scene, count, width, height)[ids.index(camera)])
            scene = load_scene(robot, options=robot_options, objects=(*objects, *posts))
        if scenario == "background":  # another table colour under the same texture
            table = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_MATERIAL, "njf_table")
            if table >= 0:
                scene.model.mat_rgba[table] = [0.3, 0.45, 0.75, 1.0]
        if scenario == "texture":
            _retexture_table(scene.model)
        self.scene, self.scenario = scene, scenario
        self.camera = make_rig(scene, count, width, height)[ids.index(camera)]
        if film_size is not None and (film_size[0] > MAX_RENDER_SIZE[0] or film_size[1] > MAX_RENDER_SIZE[1]):
            raise NjfError(f"the sim films at most {MAX_RENDER_SIZE[0]}x{MAX_RENDER_SIZE[1]}, not "
                           f"{film_size[0]}x{film_size[1]}: ask for a smaller film size")
        self.film_camera = self.camera if film_size is None else self.camera.scaled(*film_size)
        self.markers = Markers.for_scene(scene)
        self.robot = SimRobot(scene, seed=seed)
        self.renderer = SimRenderer(scene)
        self.low, self.high = self.robot.command_low, self.robot.command_high
        self.hinge = np.array([c.joint_type == "hinge" for c in scene.channels])
        fingertips = [i for i, name in enumerate(self.markers.names) if name.startswith(FINGERTIP_PREFIX)]
        self.fingertips = np.array(fingertips, dtype=int)  # marker indices of the fingertips, maybe none

    @classmethod
    def for_task(cls, task: Task, robot: str, camera: str, count: int, width: int, height: int,
                 scenario: str = "clean", seed: int = 0, *, reference: bool = False,
                 film_size: tuple[int, int] | None = None) -> SimWorld:
        """The world of a task's loop, or (`reference=True`) of its reference video: the same
        objects, the task's robot options for each (a payload only in the loop, by default)."""
        options = task.reference_robot_options if reference else task.robot_options
        return cls(robot, camera, count, width, height, scenario, seed, robot_options=options,
                   objects=task.objects, film_size=film_size)

    def send(self, u: np.ndarray) -> None:
        """Command the normalised u (n,) and let the robot move for SETTLE_S (or until it settles)."""
        self.robot.set_command(denormalize(u, self.low, self.high))
        self.robot.settle(max_time=SETTLE_S)

    def frame(self) -> np.ndarray:
        return self.renderer.render(self.robot.data, self.film_camera, depth=False).rgb

    def close(self) -> None:
        self.renderer.close()


def film_size(track_size: tuple[int, int], capture_size: tuple[int, int]) -> tuple[int, int] | None:
    """What the sim's control camera films at for a loop tracking at ``track_size`` (W, H) in a rig
    captured at ``capture_size``: None (the capture's resolution) unless tracking is finer in both
    directions, then the tracking resolution, or the largest size of its shape that the sim renders
    (frames are scaled up from there). Tracking finer than the frames would only upsample them."""
    if track_size[0] <= capture_size[0] or track_size[1] <= capture_size[1]:
        return None
    fit = min(1.0, MAX_RENDER_SIZE[0] / track_size[0], MAX_RENDER_SIZE[1] / track_size[1])
    return int(track_size[0] * fit), int(track_size[1] * fit)


# --- the reference ---------------------------------------------------------------------------

@dataclass
class Views:
    """One camera frame at the resolutions the loop uses, and the run's camera."""

    model_size: tuple[int, int]
    track_size: tuple[int, int]
    input_size: tuple[int, int] | None = None  # what the run's encoder takes (TrainedModel.input_resolution)

    @classmethod
    def at_scale(cls, model_size: tuple[int, int], track_scale: float,
                 input_size: tuple[int, int] | None = None) -> Views:
        """The views of a (W, H) model resolution tracked at ``track_scale`` times it."""
        return cls(tuple(model_size), (round(model_size[0] * track_scale), round(model_size[1] * track_scale)),
                   input_size)

    def input_image(self, rgb):
        """The frame as the run's encoder takes it."""
        return resize_rgb(rgb, self.input_size or self.model_size)

    def track_gray(self, rgb):
        return gray(resize_rgb(rgb, self.track_size))

    @property
    def scale(self) -> float:
        return self.track_size[0] / self.model_size[0]

    def to_model(self, xy):
        return (np.asarray(xy) + 0.5) / self.scale - 0.5

    def to_track(self, xy):
        return (np.asarray(xy) + 0.5) * self.scale - 0.5


@dataclass
class Reference:
    gray: np.ndarray               # (K, h, w) frames at the tracking resolution
    images: np.ndarray             # (K, H, W, 3) frames as the run's encoder takes them (Views.input_image)
    tracks: np.ndarray             # (N, K, 2) model-resolution pixels
    markers: np.ndarray            # (K, M, 3) world metres (evaluation only)
    joints: np.ndarray             # (K, n) raw (evaluation only)
    commands: np.ndarray           # (K, n) normalised
    world_points: np.ndarray | None = None  # (N, K, 3) for 3D targets
    truth: PointTruth | None = None  # the sim's truth about the points (evaluation, the oracle tracker)
    on_robot: np.ndarray | None = None  # (N, K) bool: the run's field renders the robot at the point in frame k
    # (K, H, W) model resolution: the run's field's opacity near the points in each frame (0 elsewhere),
    # which weights the tracker's template windows (:func:`locate`)
    masks: np.ndarray | None = None
    # per reference frame, its points' weighted template windows, made when the loop first tracks from it
    templates: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def subset(self, rows: np.ndarray) -> Reference:
        """The reference with only the points ``rows``."""
        truth = self.truth
        if truth is not None:
            truth = PointTruth(truth.bodies[:, rows], truth.body_points[:, rows], truth.poses, truth.scale)
        return replace(self, tracks=self.tracks[rows], truth=truth,
                       world_points=None if self.world_points is None else self.world_points[rows],
                       on_robot=None if self.on_robot is None else self.on_robot[rows])


TRUTH_SCALE = 4  # the truth about tracked points is read at up to this many times the model's resolution


def truth_camera(world: SimWorld, model_size: tuple[int, int]):
    """(camera, scale): the control camera at the largest whole multiple of the model's resolution,
    up to TRUTH_SCALE, that the sim can render."""
    scale = max(1, min(TRUTH_SCALE, MAX_RENDER_SIZE[0] // model_size[0], MAX_RENDER_SIZE[1] // model_size[1]))
    return world.camera.scaled(model_size[0] * scale, model_size[1] * scale), scale


@dataclass
class PointTruth:
    """What the sim knows about the reference points: in every reference frame, the robot body
    each point's pixel shows and where on that body it lies. The controllers never see it; it
    measures the tracker against the truth and stands in for it as the oracle tracker."""

    bodies: np.ndarray             # (K, N) robot body index per reference frame, -1: not on the robot
    body_points: np.ndarray        # (K, N, 3) the point in its body's frame (m)
    poses: np.ndarray              # (K, B, 4, 4) world_from_body of every robot body in each reference frame
    scale: int                     # the truth's resolution over the model's (truth_camera)

    @classmethod
    def lift(cls, tracks: np.ndarray, world: SimWorld, states: list, model_size: tuple[int, int]) -> PointTruth:
        """From the tracks (N, K, 2, model pixels) and the robot's joint positions in each reference
        frame (``states``, qpos): each frame is posed again and its clean depth and body
        segmentation rendered (truth_camera) one at a time, so no frame is held in memory."""
        camera, scale = truth_camera(world, model_size)
        data = world.robot.data
        bodies, body_points, poses = [], [], []
        for k, qpos in enumerate(states):
            data.qpos[:] = qpos
            mujoco.mj_forward(world.scene.model, data)
            clean = world.renderer.render(data, camera, rgb=False, depth=True, segmentation=True)
            pose = world.robot.body_poses()[1]
            pixels = (tracks[:, k] + 0.5) * scale - 0.5
            col = np.clip(np.round(pixels[:, 0]).astype(int), 0, camera.width - 1)
            row = np.clip(np.round(pixels[:, 1]).astype(int), 0, camera.height - 1)
            z = clean.depth[row, col]
            body = np.where(z > 0, clean.segmentation[row, col], -1)
            points = camera.lift(pixels, z)
            body_from_world = np.linalg.inv(pose[np.maximum(body, 0)])
            bodies.append(body)
            body_points.append(np.einsum("nij,nj->ni", body_from_world[:, :3, :3], points) + body_from_world[:, :3, 3])
            poses.append(pose)
        return cls(np.stack(bodies), np.stack(body_points), np.stack(poses), scale)

    def world_points(self, k: int, poses: np.ndarray) -> np.ndarray:
        """(N, 3) world positions of reference frame k's body points with the bodies at ``poses`` (B, 4, 4)."""
        pose = poses[np.maximum(self.bodies[k], 0)]
        return np.einsum("nij,nj->ni", pose[:, :3, :3], self.body_points[k]) + pose[:, :3, 3]

    def project(self, k: int, poses: np.ndarray, camera) -> np.ndarray:
        """(N, 2) pixels of ``camera`` of reference frame k's body points with the bodies at ``poses``."""
        return camera.project(self.world_points(k, poses))[0]

    def locate(self, k: int, world: SimWorld, model_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(positions (N, 2) model px, seen (N,)) of reference frame k's body points in the live
        frame: seen while on the robot, in view and not hidden behind anything (clean depth)."""
        camera = world.camera.scaled(*model_size)
        fine, scale = truth_camera(world, model_size)
        points = self.world_points(k, world.robot.body_poses()[1])
        positions, z = camera.project(points)
        depth = world.renderer.render(world.robot.data, fine, rgb=False, depth=True).depth
        pixels = np.round((positions + 0.5) * scale - 0.5).astype(int)
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < fine.width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < fine.height)
        rendered = np.where(inside, depth[np.clip(pixels[:, 1], 0, fine.height - 1), np.clip(pixels[:, 0], 0, fine.width - 1)], 0)
        seen = (self.bodies[k] >= 0) & inside & (rendered > 0) & (np.abs(rendered - z) < OCCLUSION_M)
        return positions, seen


OCCLUSION_M = 0.01  # a body point this much behind the rendered surface is hidden


def make_reference(world: SimWorld, task: Task, views: Views, *, spacing_px: int = 3,
                   min_motion_px: float = 1.0, seed: int = 0, truth: bool = False,
                   points: int | None = None) -> Reference:
    """Execute the task's commands in the sim, film them, and track points through the video.
    ``truth``: also record the sim's truth about the points (:class:`PointTruth`); ``points``: keep
    up to this many (default the task's), in a seeded random order."""
    world.robot = SimRobot(world.scene, seed=seed + 1000)  # the "teleoperation" session
    frames, images, markers, joints = [], [], [], []
    states = []  # the robot's joint positions per frame, for the truth
    for u in task.commands:
        world.send(u)
        world.robot.settle(max_time=3.0)
        rgb = world.frame()
        frames.append(views.track_gray(rgb))
        images.append(views.input_image(rgb))
        markers.append(world.markers.positions(world.robot))
        joints.append(world.robot.joint_positions())
        states.append(world.robot.data.qpos.copy())
    frames = np.stack(frames)
    h, w = frames.shape[1:]
    ys, xs = np.mgrid[spacing_px // 2:h:spacing_px, spacing_px // 2:w:spacing_px]
    queries = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
    flow = dis_estimator()
    flows = np.stack([flow(np.repeat(a[..., None], 3, -1), np.repeat(b[..., None], 3, -1))
                      for a, b in zip(frames[:-1], frames[1:])]) if len(frames) > 1 else np.zeros((0, h, w, 2))
    tracks = track_points(frames, flows, np.zeros(len(queries), np.int32), queries, TrackParams())
    motion = np.linalg.norm(tracks.positions - tracks.positions[:, :1], axis=-1).max(axis=1)
    keep = np.flatnonzero((motion > min_motion_px * views.scale) & tracks.visible.all(axis=1))
    if keep.size == 0:
        raise NjfError(f"task {task.name}: nothing moves in the reference video of camera {world.camera.id}")
    keep = np.random.default_rng(seed).permutation(keep)[:points or task.points]
    positions = views.to_model(tracks.positions[keep])
    point_truth = PointTruth.lift(positions, world, states, views.model_size) if truth else None
    return Reference(frames, np.stack(images), positions, np.stack(markers), np.stack(joints), task.commands.copy(),
                     truth=point_truth)


def _render_reference_points(reference: Reference, model, K, world_from_camera) -> tuple[np.ndarray, np.ndarray]:
    """Each reference frame encoded once and every point's ray rendered: (surface points (N, K, 3)
    world, opacities (N, K))."""
    surfaces = np.zeros(reference.tracks.shape[:2] + (3,))
    opacities = np.zeros(reference.tracks.shape[:2])
    for k, image in enumerate(reference.images):
        encoding = model.encode(image, K, world_from_camera, reference.commands[k])
        surface, *_, opacity = surface_jacobians(model.field.bind(encoding), K, world_from_camera,
                                                 reference.tracks[:, k], model.near, model.far,
                                                 coarse=model.coarse, fine=model.fine, box=model.box)
        surfaces[:, k], opacities[:, k] = surface.numpy(), opacity.numpy()
    return surfaces, opacities


# The robot mask is rendered this many model pixels around each point of a reference frame: the
# tracker's template window there (half-width MASK_WINDOW_PX tracking pixels, 1.2 model pixels at
# poppy's 5x) and the model pixels its bilinear upsampling reads.
MASK_MARGIN_PX = 2


def render_masks(reference: Reference, model, K, world_from_camera, size: tuple[int, int]) -> np.ndarray:
    """(K, H, W) for a (W, H) model resolution: the field's opacity at every pixel within
    MASK_MARGIN_PX of a reference point in each reference frame, 0 elsewhere."""
    masks = np.zeros((len(reference.images), size[1], size[0]), np.float32)
    for k, image in enumerate(reference.images):
        rows, cols = _pixels_near(reference.tracks[:, k], size, MASK_MARGIN_PX)
        pixels = np.stack([cols, rows], axis=1).astype(np.float64)
        encoding = model.encode(image, K, world_from_camera, reference.commands[k])
        *_, opacity = surface_jacobians(model.field.bind(encoding), K,
                                        world_from_camera, pixels, model.near, model.far, coarse=model.coarse,
                                        fine=model.fine, box=model.box)
        masks[k, rows, cols] = opacity.numpy()
    return masks


def _pixels_near(points: np.ndarray, size: tuple[int, int], margin: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the pixels of a (W, H) image within ``margin`` pixels (a square) of any point (N, 2)."""
    width, height = size
    near = np.zeros((height, width), np.uint8)
    cols = np.clip(np.round(points[:, 0]).astype(int), 0, width - 1)
    rows = np.clip(np.round(points[:, 1]).astype(int), 0, height - 1)
    near[rows, cols] = 1
    near = cv2.dilate(near, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8))
    return np.nonzero(near)


def keep_robot_points(reference: Reference, model, K, world_from_camera, count: int,
                      min_opacity: float = 0.5, mask_size: tuple[int, int] | None = None) -> Reference:
    """The ``count`` reference points that lie on the robot in the most reference frames, by the
    run's own field, with ``on_robot`` (N, K) recording in which frames they do and
    ``world_points`` (N, K, 3) the field's surface point along each point's ray (3D targets).

    The reference's points are those its dense tracks move, and the flow drags some background
    pixels beside the arm along with it: on poppy's square about half of them lie on the table in
    any one frame. Matched from the reference frame such a point stays where it is in the live
    frame, so it reads as arrived whatever the robot does, and the loop advances too early. The
    field, encoding each reference frame once, says where the robot is along each point's ray.
    With ``mask_size`` (the run's (W, H)) it also renders the robot's mask around the points of
    each frame (``masks``), which the tracker weights its windows by (:func:`locate`)."""
    surfaces, opacities = _render_reference_points(reference, model, K, world_from_camera)
    on_robot = opacities >= min_opacity
    frames_on = on_robot.sum(axis=1)
    if not frames_on.any():
        raise NjfError("the run's field renders the robot at none of the reference points: "
                       "is the run trained on this robot and camera?")
    rows = np.argsort(-frames_on, kind="stable")[:count]
    rows = np.sort(rows[frames_on[rows] > 0])
    kept = replace(reference.subset(rows), on_robot=on_robot[rows], world_points=surfaces[rows])
    if mask_size is not None:  # around the kept points only: a second encoding of each frame costs less
        kept.masks = render_masks(kept, model, K, world_from_camera, mask_size)
    return kept


def tracked_reference(filmed: SimWorld, task: Task, views: Views, model, K, world_from_camera, *,
                      seed: int = 0, masks: bool = True) -> Reference:
    """The reference as the loop's tracker takes it: twice the task's points filmed and tracked
    (:func:`make_reference`, with the truth), the half that the run's field shows on the robot in
    the most frames kept (:func:`keep_robot_points`), with the field's masks around them unless
    ``masks`` is False (plain Lucas-Kanade needs none)."""
    reference = make_reference(filmed, task, views, seed=seed, truth=True, points=2 * task.points)
    return keep_robot_points(reference, model, K, world_from_camera, task.points,
                             mask_size=views.model_size if masks else None)


def oracle_reference(reference: Reference, world: SimWorld, views: Views) -> Reference:
    """The reference for the oracle tracker: its points that lie on the robot in the first frame,
    their tracks the true paths of those body points through the reference video."""
    truth = reference.truth
    on = truth.bodies[0] >= 0
    if not on.any():
        raise NjfError("no reference point lies on the robot in the first frame: nothing for the oracle to track")
    frames = len(reference.commands)
    first = PointTruth(np.repeat(truth.bodies[:1, on], frames, axis=0),
                       np.repeat(truth.body_points[:1, on], frames, axis=0), truth.poses, truth.scale)
    camera = world.camera.scaled(*views.model_size)
    tracks = np.stack([first.project(k, truth.poses[k], camera) for k in range(frames)], axis=1)
    return replace(reference.subset(on), tracks=tracks, truth=first, on_robot=None)


# Pyramidal Lucas-Kanade on the reference points only: a window per point instead of two dense
# flow fields per loop step (DIS forward and back at the tracking resolution took ~150 ms of a
# ~170 ms step; LK on 200 points takes a few ms), and a patch tracker follows a thin link better
# than a dense field smoothed over its background.
LK_PARAMS = {"winSize": (21, 21), "maxLevel": 3,
             "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)}


def _track_from(reference: Reference, k: int, live_gray: np.ndarray, views: Views, rows: np.ndarray, fb_px: float):
    """Lucas-Kanade from reference frame k into the live frame and back for the points ``rows``:
    (positions (R, 2) tracking px, passed (R,))."""
    live, passed = _there_and_back(np.ascontiguousarray(reference.gray[k]), live_gray,
                                   views.to_track(reference.tracks[rows, k]), fb_px * views.scale)
    height, width = live_gray.shape
    inside = (live[:, 0] >= 0) & (live[:, 0] <= width - 1) & (live[:, 1] >= 0) & (live[:, 1] <= height - 1)
    return live, passed & inside


def _there_and_back(source_gray: np.ndarray, live_gray: np.ndarray, queries: np.ndarray, limit_px: float):
    """Pyramidal Lucas-Kanade from ``source_gray`` into ``live_gray`` for ``queries`` (R, 2) and back:
    (positions (R, 2), passed (R,): found both ways and back within ``limit_px``); tracking px."""
    start = np.asarray(queries, np.float32).reshape(-1, 1, 2)
    live, found, _ = cv2.calcOpticalFlowPyrLK(source_gray, live_gray, start, None, **LK_PARAMS)
    back, found_back, _ = cv2.calcOpticalFlowPyrLK(live_gray, source_gray, live, None, **LK_PARAMS)
    round_trip = np.linalg.norm(back.reshape(-1, 2) - start.reshape(-1, 2), axis=1)
    return live.reshape(-1, 2), (found.ravel() == 1) & (found_back.ravel() == 1) & (round_trip < limit_px)


MASK_WINDOW_PX = 6  # half-width of the weighted windows, tracking pixels
MASK_PYRAMID_LEVELS = 1  # scales the weighted refinement runs over, coarse to fine (1: the tracking resolution only)


def _robot_weights(reference: Reference, k: int, views: Views) -> np.ndarray:
    """(h, w) at the tracking resolution: reference frame k's field opacity upsampled, weighted
    2 opacity - 1 clipped to [0, 1], so that a pixel counts only where the field is more sure of the
    robot than not (the edge of a link, half table, counts little)."""
    opacity = cv2.resize(reference.masks[k], views.track_size, interpolation=cv2.INTER_LINEAR)
    return np.clip(2.0 * opacity - 1.0, 0.0, 1.0)


def _templates(reference: Reference, k: int, views: Views, levels: int = 1):
    """Reference frame k's weighted template windows (cached), finest level first, weighted by
    :func:`_robot_weights`; ``levels`` scales of them."""
    if (k, levels) not in reference.templates:
        reference.templates[k, levels] = template_pyramid(reference.gray[k], _robot_weights(reference, k, views),
                                                          views.to_track(reference.tracks[:, k]), levels,
                                                          radius=MASK_WINDOW_PX)
    return reference.templates[k, levels]


def image_target(reference: Reference, k: int, views: Views) -> ImageTarget:
    """Reference frame k as the live image's target (control.ImageTarget), weighted on its robot pixels
    as the tracker's templates are (:func:`_robot_weights`); without the reference's masks, every pixel."""
    weights = np.ones(reference.gray[k].shape, np.float32) if reference.masks is None \
        else _robot_weights(reference, k, views)
    return ImageTarget(blur_gray(reference.gray[k]), weights, views.scale)


# Off: the loop measured worse with it on the fresh seed-4 run (MIT seeds 0-2 3.9, 12.8, 9.6 mm against
# 0.8, 4.3, 0.9; docs/control-history.md, forty-first session); locate(prior=...) keeps it for trials.
CARRY_PRIOR = False
PRIOR_ACCEPT = 1.5  # a point lost by Lucas-Kanade is taken from its prior when it matches this well (locate)


def _start_from_prior(templates, live_gray: np.ndarray, positions: np.ndarray, ok: np.ndarray,
                      prior: np.ndarray, prior_ok: np.ndarray) -> None:
    """Refine each point from where the loop found it on the previous frame (``prior``, tracking px,
    ``prior_ok``) as well, and keep whichever start ends on the better match of its robot pixels
    (masked_lk.residuals); in place. A point Lucas-Kanade lost is taken from its prior when its
    match is no worse than PRIOR_ACCEPT times the median of the found points'."""
    rows = np.flatnonzero(prior_ok & templates.usable)
    found = np.flatnonzero(ok & templates.usable)
    if rows.size == 0 or found.size == 0:  # nothing to refine, or no found match to judge against
        return
    refined, converged = refine(templates, live_gray, prior[rows], rows)
    rows, refined = rows[converged], refined[converged]
    from_prior = residuals(templates, live_gray, refined, rows)
    from_tracker = residuals(templates, live_gray, positions[found], found)
    current = np.full(len(positions), np.inf)
    current[found] = from_tracker
    accept = PRIOR_ACCEPT * np.median(from_tracker)
    better = np.where(ok[rows], from_prior < current[rows], from_prior <= accept)
    positions[rows[better]], ok[rows[better]] = refined[better], True


def locate(reference: Reference, k: int, live_gray: np.ndarray, views: Views, fb_px: float = 1.0,
           prior: tuple[np.ndarray, np.ndarray] | None = None, levels: int | None = None):
    """(positions (N, 2) model px, visible (N,)) of the reference points in the live frame, tracked
    from reference frame k and checked by tracking back.

    With the reference's ``masks`` (:func:`keep_robot_points`), each found point is then refined by
    Lucas-Kanade on its window's robot pixels only (:func:`_templates`): the plain window also holds the
    table behind a thin link, which stays put and makes it report part of the link's motion.
    With ``prior`` (positions (N, 2) model px, found (N,)), where the loop found the points on the
    previous frame, each is refined from there as well and the start whose robot pixels match
    better is kept (:func:`_start_from_prior`): pyramidal Lucas-Kanade's coarse levels see mostly
    table around a thin link and can settle on it, pixels from the link.

    When fewer than ``RETRY_BELOW`` of them pass, the lost ones are looked for again from frame
    k - 1: just after the loop advances, the robot still stands near the previous frame's pose, and
    where that is far from frame k's (the finger's poses are), nearly every point can fail the check
    from frame k at once. The loop would then see nothing and send nothing, for good. Both frames'
    positions of a point are those of one chained track. Not for every lost point, nor below a
    quarter: on poppy's square the first made both controllers stall earlier, the second made the
    loop behind the posts and before another table colour worse (docs/control-history.md,
    thirtieth session)."""
    live_gray = np.ascontiguousarray(live_gray)
    everyone = np.arange(len(reference.tracks))
    positions, ok = _track_from(reference, k, live_gray, views, everyone, fb_px)
    if reference.masks is not None:  # the found points refined on their robot pixels only
        found = np.flatnonzero(ok)
        pyramid = _templates(reference, k, views, MASK_PYRAMID_LEVELS if levels is None else levels)
        positions[found], _ = refine_pyramid(pyramid, live_gray, positions[found], found)
        if prior is not None:
            _start_from_prior(pyramid[0], live_gray, positions, ok, views.to_track(prior[0]), prior[1])
    lost = np.flatnonzero(~ok)
    if k > 0 and ok.mean() < RETRY_BELOW:
        again, found = _track_from(reference, k - 1, live_gray, views, lost, fb_px)
        positions[lost[found]], ok[lost[found]] = again[found], True
    return views.to_model(positions), ok


# A far match counts wrong only above this weighted template residual (RMS grey levels over the
# window's robot pixels): at the end of poppy's square loops, matches more than a pixel from the truth
# read 30-57, those within 0.3 px mostly 3-11 (docs/control-history.md, forty-second session).
LIVE_CHECK_RESIDUAL = 25.0


def wrong_matches(reference: Reference, k: int, live_gray: np.ndarray, views: Views, points: np.ndarray,
                  visible: np.ndarray, previous: tuple, max_px: float,
                  levels: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(wrong (N,) bool, followed (N, 2) model px): the reference matches (``points`` model px,
    ``visible``) that the live video contradicts, and where it took those points. Each point the loop
    held on the previous frame (``previous``: its tracking-resolution gray frame, positions model px,
    held) is followed into this one by pyramidal Lucas-Kanade, checked by tracking back within a model
    pixel; a match more than ``max_px`` model px from where it was followed to, whose weighted template
    residual is over LIVE_CHECK_RESIDUAL, is wrong. ``followed`` holds the points' own positions
    except where a match is wrong. Points not held on the previous frame cannot be followed and are not
    judged. Needs the reference's masks (the residual counts robot pixels); without them nothing is
    judged wrong."""
    previous_gray, previous_points, held = previous
    wrong, followed = np.zeros(len(points), bool), np.array(points, dtype=np.float64)
    rows = np.flatnonzero(visible & held)
    if rows.size == 0 or reference.masks is None:
        return wrong, followed
    ahead, found = _there_and_back(previous_gray, live_gray, views.to_track(previous_points[rows]), views.scale)
    predicted = views.to_model(ahead)
    far = found & (np.linalg.norm(points[rows] - predicted, axis=1) > max_px)
    if far.any():
        judged = rows[far]
        templates = _templates(reference, k, views, MASK_PYRAMID_LEVELS if levels is None else levels)[0]
        poor = residuals(templates, live_gray, views.to_track(points[judged]), judged) > LIVE_CHECK_RESIDUAL
        wrong[judged[poor]] = True
        followed[judged[poor]] = predicted[far][poor]
    return wrong, followed


# --- the loop --------------------------------------------------------------------------------

@dataclass
class LoopResult:
    controller: str
    steps: int = 0
    reached: bool = False
    stop_reason: str = "step_limit"
    reference_steps_done: int = 0
    trace: list = field(default_factory=list)      # per control step
    per_step_marker_error_mm: list = field(default_factory=list)
    timings_ms: dict = field(default_factory=dict)
    final_markers: np.ndarray | None = None
    final_joints: np.ndarray | None = None
    final_command: np.ndarray | None = None  # (n,) normalised
    snapshots: list = field(default_factory=list)  # (step, gray, live points, targets)
    corrected_steps: int = 0  # NJF steps whose solve used the online-corrected Jacobians
    skipped_reference_steps: int = 0  # moved on from after the task's advance_after commands, not reached
    # point matches the task's live check found wrong, summed over the tracking passes (a frame tracked
    # again after an advance, with no command sent, counts again)
    contradicted_matches: int = 0
    image_steps: int = 0  # commands the image step solved for (task.final_alignment "image")


# The NJF loop encodes each frame on a second thread while it tracks the points in it: the two need
# only the frame, and on two cores the step's latency becomes the longer of them, not their sum.
OVERLAP_ENCODE = True


def step_latency_s(t_track: float, t_ready: float | None, timings_s: dict) -> float:
    """One NJF step's latency from its parts: tracked, then encoded, rendered and solved; or, with the
    encode overlapped (``t_ready``: until the frame was both tracked and encoded), the longer of the
    two, counting an encode made on an earlier pass over the same frame in full."""
    ready = t_track + timings_s["encode"] if t_ready is None else max(t_ready, timings_s["encode"])
    return ready + timings_s["render"] + timings_s["solve"]


# "lk": pyramidal Lucas-Kanade refined on the robot's pixels (the reference's masks, where it has them);
# "lk-plain": pyramidal Lucas-Kanade alone; "oracle": the sim's true positions
TRACKERS = ("lk", "lk-plain", "oracle")


@dataclass(frozen=True)
class OracleError:
    """Errors of a made-up tracker, put on the oracle's true positions to measure what the loop
    tolerates (benchmarks/bench_tracker_tolerance.py): each point is reported at
    ``target + shrink * (true - target) + N(0, noise_px²)`` (model px). ``shrink`` < 1 is the bias
    Lucas-Kanade shows on a thin link over a textured table: it reports part of the way still to go."""

    shrink: float = 1.0
    noise_px: float = 0.0
    seed: int = 0

    def to_json(self) -> dict:
        return dict(self.__dict__)


def image_step_on(on: bool, rms_px: float, gate_px: float) -> bool:
    """Whether the image step has the last reference step after a frame whose points read ``rms_px``
    (Task.image_from_px): it takes over under ``gate_px`` and keeps it up to twice that, so a reading
    that hovers at the gate does not switch the solve back and forth; always, with no gate (0)."""
    if not gate_px:
        return True
    return rms_px <= 2.0 * gate_px if on else rms_px < gate_px


def run_loop(world: SimWorld, reference: Reference, task: Task, views: Views, controller: str, *, model=None,
             K=None, world_from_camera=None, params: ControlParams = ControlParams(),
             broyden: BroydenParams = BroydenParams(), seed: int = 0, snapshots: int = 8,
             tracking: str = "lk", oracle_error: OracleError | None = None,
             refine_levels: int | None = None, overlap_encode: bool = OVERLAP_ENCODE) -> LoopResult:
    """Run one controller ("njf" or "broyden") on the task; the robot starts at rest (u = 0).

    ``tracking``: "lk" finds the points in each frame (:func:`locate`); "oracle" takes their true
    positions from the sim (a reference from :func:`oracle_reference`), which measures the
    controller apart from the tracker. With the truth recorded (``make_reference(truth=True)``)
    each step also logs how far the tracker is from it (``tracking_error_px``: median over the
    points it sees that lie on the robot) and the true RMS distance still to go (``true_rms_px``).
    ``oracle_error`` (with the oracle only) corrupts its positions as :class:`OracleError` says.
    ``refine_levels``: the scales of the tracker's weighted refinement (default MASK_PYRAMID_LEVELS).
    ``overlap_encode``: the NJF controller encodes each frame on a second thread while the points are
    tracked in it (the same commands result; the latency is the longer of the two, not their sum)."""
    if tracking not in TRACKERS:
        raise NjfError(f"unknown tracking {tracking!r}; choose one of {', '.join(TRACKERS)}")
    if tracking == "oracle" and reference.truth is None:
        raise NjfError("the oracle tracker needs the reference's truth: make_reference(..., truth=True)")
    if oracle_error is not None and tracking != "oracle":
        raise NjfError("oracle_error corrupts the oracle's positions: use it with tracking='oracle'")
    corruption = np.random.default_rng(oracle_error.seed) if oracle_error is not None else None
    world.robot = SimRobot(world.scene, seed=seed)
    world.robot.settle(max_time=3.0)
    u = np.zeros(len(world.low))
    K_ref = len(reference.commands)
    njf = JacobianController(model, K, world_from_camera, params) if controller == "njf" else None
    baseline = BroydenController(len(reference.tracks), len(u), broyden, params) if controller == "broyden" else None
    result, k, times = LoopResult(controller), 0, {"track": [], "encode": [], "render": [], "solve": [], "total": []}
    snap_at = set(np.linspace(0, task.max_steps, snapshots).astype(int).tolist())
    advanced = 0  # reference steps advanced on the current frame
    held = 0  # commands sent towards the current reference step
    lowest, since_lowest = np.inf, 0  # at the last reference step: its lowest RMS, and commands since
    prior = None  # where the tracker found the points on the previous frame (with CARRY_PRIOR)
    last_frame = None  # the previous frame (tracking gray, positions, held) for the task's live check
    final_image = None  # the last reference frame as the image target (task.final_alignment "image"), once there
    image_on = False  # the image step has the last reference step (task.image_from_px)
    # A worker for the encoder, with the torch threads the loop has (set per thread).
    encoder = ThreadPoolExecutor(1, initializer=torch.set_num_threads, initargs=(torch.get_num_threads(),)) \
        if njf is not None and overlap_encode else None
    encoding = None  # this frame's encoding, on its way: kept until a command is sent, since until then
    # the loop takes the same frame again (the next reference step from it)
    try:
        while True:
            step, rgb = result.steps, world.frame()
            # Where the points truly are (evaluation, and the oracle tracker's answer), outside the timing.
            truth = reference.truth.locate(k, world, views.model_size) if reference.truth is not None else None
            # a new frame to encode beside the tracker (its resize untimed, as in the serial order)
            image = views.input_image(rgb) if encoder is not None and encoding is None else None
            start = time.perf_counter()
            if image is not None:
                encoding = encoder.submit(njf.encode, image, u)
            live_gray = views.track_gray(rgb)
            points, visible = (truth if tracking == "oracle"
                               else locate(reference, k, live_gray, views, prior=prior, levels=refine_levels))
            if task.live_check_px and tracking != "oracle":
                if last_frame is not None:
                    wrong, followed = wrong_matches(reference, k, live_gray, views, points, visible, last_frame,
                                                    task.live_check_px, refine_levels)
                    result.contradicted_matches += int(wrong.sum())
                    if task.live_check_action == "follow":
                        points = followed  # the points' own positions but where a match was wrong
                    else:
                        visible = visible & ~wrong
                last_frame = (live_gray, points, visible)
            prior = (points, visible) if CARRY_PRIOR else None  # after the check: what the loop holds
            # the points that could be seen: those the field shows on the robot in this reference frame
            on_robot = reference.on_robot[:, k] if tracking != "oracle" and reference.on_robot is not None else None
            if on_robot is not None:
                visible = visible & on_robot
            t_track = time.perf_counter() - start
            if encoding is not None:
                encoding.result()  # the frame tracked and encoded: what the step waits for
            t_ready = time.perf_counter() - start
            targets = reference.tracks[:, k]
            if corruption is not None:
                points = (targets + oracle_error.shrink * (points - targets)
                          + corruption.normal(0.0, oracle_error.noise_px, points.shape))
            rms = float(np.sqrt(np.mean(np.sum((targets - points)[visible] ** 2, axis=1)))) if visible.any() else np.inf
            markers = world.markers.positions(world.robot)
            result.trace.append({"step": step, "reference_step": k, "rms_px": rms, "visible": int(visible.sum()),
                                 "marker_error_mm": _marker_error_mm(markers, reference.markers[k]),
                                 "goal_error_mm": _marker_error_mm(markers, reference.markers[-1]),
                                 "max_joint_error_deg": _max_joint_error_deg(world, reference.joints[k])}
                                | _against_truth(reference, k, truth, points, visible))
            if step in snap_at and (not result.snapshots or result.snapshots[-1][0] != step):
                result.snapshots.append((step, live_gray, views.to_track(points), views.to_track(targets)))
            expected = on_robot.sum() if on_robot is not None else len(visible)
            enough_seen = visible.sum() >= MIN_VISIBLE * expected
            converged = False  # settled at the last reference step (final_patience)
            done = rms < (task.final_px if k == K_ref - 1 else task.advance_px) and enough_seen
            if done and k < K_ref - 1 and task.max_advance and advanced >= task.max_advance:
                done = False  # this frame has advanced its share: a command towards the new target first
            if not done and k < K_ref - 1 and task.advance_after and held >= task.advance_after:
                result.skipped_reference_steps += 1  # held long enough: on to the next target, not reached
                k, advanced, held = k + 1, advanced + 1, 0
                continue
            if k == K_ref - 1 and task.final_patience and not done:
                if rms < (1.0 - FINAL_GAIN) * lowest:
                    lowest, since_lowest = rms, 0
                else:
                    since_lowest += 1
                # settled only while enough points are seen: a reading from a few is a stall, not an arrival
                converged = since_lowest >= task.final_patience and enough_seen
            last = (done and k == K_ref - 1) or converged or step == task.max_steps
            if last and result.snapshots[-1][0] != step:
                result.snapshots.append((step, live_gray, views.to_track(points), views.to_track(targets)))
            if done or converged:
                result.per_step_marker_error_mm.append(_marker_error_mm(markers, reference.markers[k]))
                if k == K_ref - 1:
                    result.reached, result.stop_reason = True, "converged" if converged else "reached"
                    break
                k, advanced, held = k + 1, advanced + 1, 0
                continue  # the next target from the same frame: no command was sent, no step spent
            if step == task.max_steps:
                break
            if task.final_alignment == "image" and task.targets == "2d" and k == K_ref - 1:
                image_on = image_step_on(image_on, rms, task.image_from_px)
            aligning = image_on
            result.image_steps += int(aligning)
            if aligning and final_image is None:
                final_image = image_target(reference, K_ref - 1, views)
            alignment = dict(image_target=final_image, live_gray=live_gray) if aligning else {}
            if baseline is not None:
                baseline.observe(points, visible)
                start = time.perf_counter()
                du = baseline.step(points, targets, visible, u, **alignment)
                times["solve"].append(time.perf_counter() - start)
                times["total"].append(t_track + times["solve"][-1])
            else:
                goal = targets if task.targets == "2d" else reference.world_points[:, k]
                if encoding is not None:
                    out = njf.step(None, points, goal, visible, u, encoded=encoding.result(), **alignment)
                else:
                    out = njf.step(views.input_image(rgb), points, goal, visible, u, **alignment)
                for name, seconds in out.timings_s.items():
                    times[name].append(seconds)
                times["total"].append(step_latency_s(t_track, t_ready if encoding is not None else None,
                                                     out.timings_s))
                du = out.du
                result.corrected_steps += int(out.corrected)
            times["track"].append(t_track)
            u = np.clip(u + du, -1.0, 1.0)
            world.send(u)
            encoding = None  # a new frame comes
            result.steps, advanced, held = result.steps + 1, 0, held + 1
    finally:
        if encoder is not None:
            encoder.shutdown()
    result.reference_steps_done = len(result.per_step_marker_error_mm)
    result.final_markers = world.markers.positions(world.robot)
    result.final_joints = world.robot.joint_positions()
    result.final_command = u.copy()
    result.timings_ms = {name: float(np.median(v) * 1e3) if v else None for name, v in times.items()}
    return result


def _against_truth(reference: Reference, k: int, located: tuple | None, points: np.ndarray,
                   visible: np.ndarray) -> dict:
    """The tracker's error and the true distance to go at this step, from the sim's truth
    (``located``: PointTruth.locate's answer; none: {})."""
    if located is None:
        return {}
    truth, seen = located
    judged = visible & (reference.truth.bodies[k] >= 0)
    error = np.linalg.norm(points - truth, axis=1)
    to_go = np.sum((reference.tracks[:, k] - truth)[seen] ** 2, axis=1)
    return {"tracking_error_px": float(np.median(error[judged])) if judged.any() else None,
            "true_rms_px": float(np.sqrt(to_go.mean())) if seen.any() else None}


def _marker_error_mm(markers: np.ndarray, reference: np.ndarray) -> float:
    return float(np.linalg.norm(markers - reference, axis=1).mean() * 1e3)


def _max_joint_error_deg(world: SimWorld, reference_joints: np.ndarray) -> float | None:
    """The largest |q - q_ref| over the hinge channels (degrees; None without hinges): a loop can end
    near its target's markers with one joint far off, a hand turned the other way."""
    error = np.abs(world.robot.joint_positions() - reference_joints)[world.hinge]
    return float(np.degrees(error.max())) if error.size else None


def lift_reference(reference: Reference, model, K, world_from_camera) -> None:
    """3D targets: the reference points lifted to the world with the model's depth of each reference frame
    (:func:`keep_robot_points` lifts the points it keeps as it chooses them)."""
    reference.world_points, _ = _render_reference_points(reference, model, K, world_from_camera)


def model_camera(world: SimWorld, model, dataset_root: Path | None):
    """(K, world_from_camera) the controller uses: the dataset's calibration of the control camera if
    it has one, else the rig's (the sim's truth), with K scaled to the run's resolution."""
    K, pose = world.camera.K, world.camera.world_from_camera
    calibration = Path(dataset_root) / "calibration" / "cameras.json" if dataset_root else None
    if calibration is not None and calibration.is_file():
        for camera in json.loads(calibration.read_text())["cameras"]:
            if camera["id"] == world.camera.id:
                K, pose = np.asarray(camera["K"]), np.asarray(camera["world_from_camera"])
    return scale_intrinsics(K, model.resolution[0] / world.camera.width), np.asarray(pose, np.float64)
