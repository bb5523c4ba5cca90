"""Rendering RGB, clean depth and robot segmentation for a rig camera.

One OpenGL context and one MuJoCo render context per scene serve every camera and every
resolution (up to the scene's offscreen size): each render sets the viewport and writes the
camera's exact pinhole frustum into the MuJoCo scene, so what is rendered agrees with the
camera's K (any fx, fy, cx, cy) and `world_from_camera`. RGB and depth are read from the same
pass; segmentation needs a second pass with flat id colours.

Headless: set MUJOCO_GL=egl (the default here) or osmesa before mujoco is imported.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import dataclass  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from .rig import Camera  # noqa: E402
from .scene import SimScene  # noqa: E402

NEAR_M = 0.01  # clip planes of every render
FAR_M = 50.0
HIDDEN_GROUP = 5  # a geom group the default MjvOption does not draw


@dataclass
class Frame:
    """One camera's images. Missing kinds are None.

    rgb (H, W, 3) uint8; depth (H, W) float32 metres along the optical axis (z-depth), 0 where
    nothing was hit (background); segmentation (H, W) int32: robot body index (into
    scene.robot_body_names) or -1 for everything that is not the robot.
    """

    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    segmentation: np.ndarray | None = None


class SimRenderer:
    """Renders a scene's MjData from rig cameras. Close it (or use `with`) to free GL."""

    def __init__(self, scene: SimScene):
        self.scene = scene
        model = scene.model
        self._max_width = model.vis.global_.offwidth
        self._max_height = model.vis.global_.offheight
        self._gl = mujoco.GLContext(self._max_width, self._max_height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 4 * model.ngeom))
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0  # sites (markers) are annotations, not surfaces
        self._free_camera = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(model, self._free_camera)
        self._perturb = mujoco.MjvPerturb()
        self._geom_to_body = scene.geom_to_robot_body()

    def close(self) -> None:
        """Free the GL resources. The render context must be freed while its own GL context
        is current, or it would delete another renderer's textures and buffers."""
        if getattr(self, "_context", None) is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._context = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # at interpreter exit EGL may already be gone; nothing to free then
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def render(self, data: mujoco.MjData, camera: Camera, *, rgb: bool = True, depth: bool = True,
               segmentation: bool = False, show_robot: bool = True,
               show_board: bool = False) -> Frame:
        """Render `data` (after mj_forward/mj_step, so poses are current) from `camera`.

        The calibration board is hidden unless `show_board`; the robot can be hidden with
        `show_robot=False` (calibration sessions).
        """
        if camera.width > self._max_width or camera.height > self._max_height:
            raise ValueError(f"{camera.id}: {camera.width}x{camera.height} exceeds the render "
                             f"limit {self._max_width}x{self._max_height}")
        self._gl.make_current()
        hidden = []
        if not show_robot:
            hidden.append(self.scene.robot_geoms)
        if not show_board:
            hidden.append(self.scene.board_geoms)
        hidden = np.concatenate(hidden) if hidden else np.zeros(0, int)
        groups = self.scene.model.geom_group[hidden].copy()
        self.scene.model.geom_group[hidden] = HIDDEN_GROUP
        try:
            self._update_scene(data, camera)
            frame = Frame()
            viewport = mujoco.MjrRect(0, 0, camera.width, camera.height)
            if rgb or depth:
                frame.rgb, frame.depth = self._read_colour_and_depth(viewport, rgb, depth)
            if segmentation:
                frame.segmentation = self._read_segmentation(viewport)
            return frame
        finally:
            self.scene.model.geom_group[hidden] = groups

    def _update_scene(self, data: mujoco.MjData, camera: Camera) -> None:
        mujoco.mjv_updateScene(self.scene.model, data, self._option, self._perturb,
                               self._free_camera, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        # Replace MuJoCo's camera by ours. The GL camera looks along -z with +y up, i.e.
        # forward = OpenCV +z and up = OpenCV -y, all in MuJoCo's frame.
        mujoco_from_camera = self.scene.mujoco_from_world @ camera.world_from_camera
        rotation, position = mujoco_from_camera[:3, :3], mujoco_from_camera[:3, 3]
        fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
        # Frustum edges at the outer pixel edges: pixel centres run 0..W-1, edges -0.5..W-0.5.
        left = -(cx + 0.5) * NEAR_M / fx
        right = (camera.width - 0.5 - cx) * NEAR_M / fx
        top = (cy + 0.5) * NEAR_M / fy  # image row 0 is the top of the frustum
        bottom = -(camera.height - 0.5 - cy) * NEAR_M / fy
        for gl_camera in self._scene.camera:  # both stereo eyes; mono uses the first
            gl_camera.pos[:] = position
            gl_camera.forward[:] = rotation[:, 2]
            gl_camera.up[:] = -rotation[:, 1]
            gl_camera.frustum_near, gl_camera.frustum_far = NEAR_M, FAR_M
            gl_camera.frustum_center = (left + right) / 2
            gl_camera.frustum_width = (right - left) / 2
            gl_camera.frustum_top, gl_camera.frustum_bottom = top, bottom
            gl_camera.orthographic = 0

    def _read_colour_and_depth(self, viewport, want_rgb: bool, want_depth: bool):
        mujoco.mjr_render(viewport, self._scene, self._context)
        height, width = viewport.height, viewport.width
        rgb = np.empty((height, width, 3), np.uint8) if want_rgb else None
        raw_depth = np.empty((height, width), np.float32) if want_depth else None
        mujoco.mjr_readPixels(rgb, raw_depth, viewport, self._context)
        rgb = np.ascontiguousarray(rgb[::-1]) if want_rgb else None  # GL rows run bottom-up
        depth = depth_buffer_to_metres(raw_depth[::-1]) if want_depth else None
        return rgb, depth

    def _read_segmentation(self, viewport) -> np.ndarray:
        flags = self._scene.flags
        saved = flags.copy()
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(viewport, self._scene, self._context)
        finally:
            np.copyto(flags, saved)
        colours = np.empty((viewport.height, viewport.width, 3), np.uint8)
        mujoco.mjr_readPixels(colours, None, viewport, self._context)
        colours = colours[::-1].astype(np.int32)
        segment_ids = colours[..., 0] + (colours[..., 1] << 8) + (colours[..., 2] << 16)
        # Segment id 0 is the background; id k+1 is scene geom k.
        lookup = np.full(self._scene.ngeom + 1, -1, dtype=np.int32)
        for index in range(self._scene.ngeom):
            geom = self._scene.geoms[index]
            if geom.segid >= 0 and geom.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lookup[geom.segid + 1] = self._geom_to_body[geom.objid]
        return lookup[np.clip(segment_ids, 0, self._scene.ngeom)]


def depth_buffer_to_metres(buffer: np.ndarray) -> np.ndarray:
    """MuJoCo's reversed-z depth buffer (1 at near, 0 at far) -> z-depth in metres, float32.

    Pixels at the far plane (nothing hit) become 0, our "invalid" value.
    """
    near, far = np.float64(NEAR_M), np.float64(FAR_M)
    value = buffer.astype(np.float64)
    # Reversed z maps z-depth d to value = near * (far - d) / (d * (far - near)); invert it.
    depth = near * far / (value * (far - near) + near)
    depth[value <= 0.0] = 0.0
    return depth.astype(np.float32)
