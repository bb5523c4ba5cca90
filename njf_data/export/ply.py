"""`njf export ply`: one observation of every camera, fused into a coloured point cloud.

Each camera's depth is back-projected through its intrinsics and moved into the world
frame by its pose, with open3d (whose pinhole model also puts pixel centres at integers,
as njf does); the clouds are concatenated and optionally thinned on a voxel grid.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.export.common import EXPORTS_DIR, posed_cameras, read_observations, robot_episode


def fused_point_cloud(dataset: Dataset, *, episode: str, step: int, camera_source: str, max_depth_m: float,
                      voxel_m: float, robot_mask: str = "none"):
    """An ``open3d.geometry.PointCloud`` of observation ``step`` from every camera, world frame."""
    import open3d as o3d  # heavy; only the export needs it

    from njf_data.export.nerfstudio import _Masks

    cameras = posed_cameras(dataset, camera_source, episode)
    observation = read_observations(dataset, episode, [step])[step]
    masks = _Masks(dataset, episode, robot_mask)
    cloud = o3d.geometry.PointCloud()
    for camera_id, frame in observation.frames.items():
        if camera_id not in cameras:
            raise NjfError(f"camera {camera_id} has no pose from {camera_source}; calibrate every camera first")
        camera = cameras[camera_id]
        if np.any(np.abs(camera.distortion) > 1e-9):
            raise NjfError(f"camera {camera_id} has lens distortion {camera.distortion.tolist()}; the ply export "
                           "does not undistort: calibrate without --refine-intrinsics")
        depth_mm = frame.depth_mm.copy()
        mask = masks.get(camera_id, step)
        if mask is not None:
            depth_mm[~mask] = 0  # 0 is invalid depth: open3d makes no point there
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(frame.rgb)), o3d.geometry.Image(depth_mm),
            depth_scale=1000.0, depth_trunc=max_depth_m, convert_rgb_to_intensity=False)
        K = camera.K
        intrinsic = o3d.camera.PinholeCameraIntrinsic(camera.width, camera.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        camera_from_world = np.linalg.inv(camera.world_from_camera)
        cloud += o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic, camera_from_world)
    if voxel_m > 0:
        cloud = cloud.voxel_down_sample(voxel_m)
    return cloud


def export_ply(dataset: Dataset, out: Path | str | None = None, *, episode: str | None = None, step: int = 0,
               camera_source: str = "calibration", max_depth_m: float = 10.0, voxel_m: float = 0.0,
               robot_mask: str = "none") -> dict:
    """Write the fused cloud of one observation as a binary PLY (metres, world frame)."""
    import open3d as o3d

    episode = robot_episode(dataset, episode)
    out = Path(out) if out is not None else dataset.path(f"{EXPORTS_DIR}/{episode}-step-{step:04d}.ply")
    cloud = fused_point_cloud(dataset, episode=episode, step=step, camera_source=camera_source,
                              max_depth_m=max_depth_m, voxel_m=voxel_m, robot_mask=robot_mask)
    if not cloud.has_points():
        raise NjfError(f"{episode} step {step} has no valid depth within {max_depth_m} m in any camera; "
                       "nothing to export")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".ply", dir=out.parent)
    os.close(fd)
    try:
        if not o3d.io.write_point_cloud(tmp, cloud, write_ascii=False):
            raise NjfError(f"open3d could not write {out}; check the disk")
        os.replace(tmp, out)
    finally:
        Path(tmp).unlink(missing_ok=True)
    points = np.asarray(cloud.points)
    return {"out": str(out), "episode": episode, "step": step, "points": int(len(points)),
            "bounds_min_m": points.min(axis=0).tolist(), "bounds_max_m": points.max(axis=0).tolist(),
            "camera_source": camera_source}
