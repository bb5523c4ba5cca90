"""`njf export nerfstudio`: a transforms.json folder for nerfstudio's tools.

nerfstudio's conventions differ from njf's in two places, converted here:

- Camera frame: OpenGL (+x right, +y up, the camera looks down -z) instead of OpenCV's
  optical frame (+y down, +z forward), so ``transform_matrix = world_from_camera @
  diag(1, -1, -1, 1)`` (camera-to-world, the same world frame, metres).
- Pixel coordinates: nerfstudio puts the top-left pixel's corner at (0, 0), so its centre
  is (0.5, 0.5); njf puts that centre at (0, 0). ``cx = K[0, 2] + 0.5``, ``cy = K[1, 2] + 0.5``.

Depth is written as njf stores it, 16-bit PNG millimetres (0 = invalid), which is
nerfstudio's default ``depth_unit_scale_factor`` of 0.001. Masks, when exported, are the
robot masks (255 = robot): nerfstudio ignores pixels where a mask is 0, so with masks it
reconstructs the robot alone.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from njf_data.dataset import Dataset
from njf_data.errors import NjfError
from njf_data.export.common import EXPORTS_DIR, PosedCamera, atomic_directory, posed_cameras, read_observations, \
    robot_episode

TRANSFORMS = "transforms.json"
OPENCV_FROM_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])  # flips y and z; its own inverse
DEPTH_UNIT_SCALE_FACTOR = 0.001  # metres per unit of the depth PNGs
MASK_SOURCES = ("auto", "segment", "groundtruth", "none")


def opengl_camera_to_world(world_from_camera: np.ndarray) -> np.ndarray:
    """nerfstudio's transform_matrix: world_from_camera with the camera axes in OpenGL's convention."""
    return np.asarray(world_from_camera, dtype=np.float64) @ OPENCV_FROM_OPENGL


def nerfstudio_intrinsics(camera: PosedCamera) -> dict:
    k1, k2, p1, p2, k3 = (float(v) for v in camera.distortion)
    return {"camera_model": "OPENCV", "fl_x": float(camera.K[0, 0]), "fl_y": float(camera.K[1, 1]),
            "cx": float(camera.K[0, 2]) + 0.5, "cy": float(camera.K[1, 2]) + 0.5, "w": camera.width,
            "h": camera.height, "k1": k1, "k2": k2, "k3": k3, "p1": p1, "p2": p2}


class _Masks:
    """Robot masks of an episode, per camera and step, from the chosen source (or none)."""

    def __init__(self, dataset: Dataset, episode: str, source: str):
        from njf_data.motion.storage import mask_file

        if source == "auto":
            cameras = dataset.manifest.camera_ids
            source = "segment" if all(dataset.path(mask_file(episode, c)).is_file() for c in cameras) else "none"
        self.dataset, self.episode, self.source = dataset, episode, source
        self._cache: dict[str, np.ndarray] = {}

    def get(self, camera_id: str, step: int) -> np.ndarray | None:
        """(H, W) bool, or None without masks."""
        if self.source == "none":
            return None
        if self.source == "segment":
            from njf_data.motion.storage import mask_file, read_masks, require_file

            if camera_id not in self._cache:
                path = require_file(self.dataset.path(mask_file(self.episode, camera_id)), "robot masks", "njf segment")
                self._cache[camera_id] = read_masks(path)
            return self._cache[camera_id][step]
        if self.source == "groundtruth":
            path = self.dataset.path(f"groundtruth/{self.episode}/obs-{step:06d}.npz")
            if not path.is_file():
                raise NjfError(f"{path} is missing: --mask-source groundtruth needs a sim capture with ground truth")
            with np.load(path) as data:
                index = list(data["camera_ids"]).index(camera_id)
                return data["segmentation"][index] >= 0
        raise NjfError(f"unknown mask source {self.source!r}; choose one of {', '.join(MASK_SOURCES)}")


def _write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise NjfError(f"could not write {path}; check the disk")


def export_nerfstudio(dataset: Dataset, out: Path | str | None = None, *, episode: str | None = None,
                      steps: Sequence[int] = (0,), camera_source: str = "calibration",
                      mask_source: str = "auto") -> dict:
    """Write ``out/transforms.json`` with images, depth and masks of ``steps`` of one episode.

    Each step is a different robot pose; nerfstudio assumes a static scene, so export one
    step to reconstruct, several to look at the rig. Returns a small summary.
    """
    episode = robot_episode(dataset, episode)
    out = Path(out) if out is not None else dataset.path(f"{EXPORTS_DIR}/nerfstudio")
    cameras = posed_cameras(dataset, camera_source, episode)
    missing = [c for c in dataset.manifest.camera_ids if c not in cameras]
    if missing:
        raise NjfError(f"camera {missing[0]} has no pose from {camera_source}; calibrate every camera first")
    steps = sorted(set(int(s) for s in steps))
    observations = read_observations(dataset, episode, steps)
    masks = _Masks(dataset, episode, mask_source)
    frames = []
    with atomic_directory(out, TRANSFORMS) as staging:
        for step in steps:
            for camera_id in dataset.manifest.camera_ids:
                camera, frame = cameras[camera_id], observations[step].frames[camera_id]
                name = f"{episode}_{step:04d}_{camera_id}.png"
                _write_png(staging / "images" / name, np.ascontiguousarray(frame.rgb[..., ::-1]))
                _write_png(staging / "depth" / name, frame.depth_mm)
                entry = {"file_path": f"images/{name}", "depth_file_path": f"depth/{name}",
                         "transform_matrix": opengl_camera_to_world(camera.world_from_camera).tolist(),
                         **nerfstudio_intrinsics(camera), "njf_camera": camera_id, "njf_step": step}
                mask = masks.get(camera_id, step)
                if mask is not None:
                    _write_png(staging / "masks" / name, np.where(mask, 255, 0).astype(np.uint8))
                    entry["mask_path"] = f"masks/{name}"
                frames.append(entry)
        document = {
            "camera_model": "OPENCV",
            "frames": frames,
            "njf": {"dataset": str(dataset.root.resolve()), "episode": episode, "steps": steps,
                    "camera_source": camera_source, "mask_source": masks.source,
                    "world_frame": dataset.manifest.world_frame, "depth_unit_scale_factor": DEPTH_UNIT_SCALE_FACTOR,
                    "convention": "transform_matrix = world_from_camera @ diag(1,-1,-1,1) (OpenGL camera axes); "
                                  "cx, cy with the top-left pixel's corner at (0, 0)"},
        }
        (staging / TRANSFORMS).write_text(json.dumps(document, indent=2) + "\n")
    return {"out": str(out), "episode": episode, "steps": steps, "frames": len(frames),
            "camera_source": camera_source, "mask_source": masks.source}
