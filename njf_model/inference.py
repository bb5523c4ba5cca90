"""Using a trained run: encode an image once, then query the field, render depth, flow and
per-pixel Jacobians. Evaluation and control use only this.

    model = TrainedModel.load("runs/poppy")
    encoding = model.encode(image, K, world_from_camera)     # (H, W, 3) uint8, one view
    # (a run trained with model.command_input also takes the command: encode(..., command=u))
    out = model.render(encoding, K, world_from_camera, pixels, delta=du)
    J2 = model.pixel_jacobians(encoding, K, world_from_camera, pixels)   # (N, 2, n)

K is always the camera at the run's training resolution (see ``njf_data.shards.resample``).
Rendered images are at that resolution; the encoded image may be larger when the run crops its
input view (``model.input_crop``): pass the largest copy of the view the run was trained with
(``model.input_resolution``, the shards' ``input_rgb``), as that is what its encoder learnt from.
Commands are normalised (docs/conventions.md).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from njf_data.errors import NjfError
from njf_model.bounds import ray_bounds
from njf_model.cameras import pixel_rays, scaled_intrinsics, to_camera
from njf_model.field import BEFORE_SETTINGS_EXISTED, Encoding, FieldConfig, FieldOutputs, NeuralJacobianField
from njf_model.render import render_coarse_to_fine
from njf_model.train import latest_checkpoint

# Rays rendered at a time: each layer's activations then take about 25 MB at the default 80
# samples a ray, under the 32 MB up to which glibc can keep freed blocks for reuse
# (njf_model.allocator); 4096 rays made every block a fresh mapping, and half of a render page faults.
RENDER_CHUNK_RAYS = 1024


def _tensor(value, dtype=torch.float32) -> torch.Tensor:
    return value.to(dtype) if isinstance(value, torch.Tensor) else torch.as_tensor(np.asarray(value), dtype=dtype)


def image_pixels(width: int, height: int) -> torch.Tensor:
    """(H*W, 2) pixel centres (x, y) in row-major order."""
    yy, xx = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                            indexing="ij")
    return torch.stack([xx.flatten(), yy.flatten()], dim=-1)


@dataclass
class Rendered:
    """Per pixel (N,): depth (m), opacity, rgb (N, 3), surface point (N, 3) world, surface Jacobian
    (N, 3, n) world per normalised command, flow (N, 2) px in the rendering camera if a delta was given."""

    depth: torch.Tensor
    opacity: torch.Tensor
    rgb: torch.Tensor
    surface: torch.Tensor
    jacobian: torch.Tensor
    flow: torch.Tensor | None


class TrainedModel:
    """A trained Neural Jacobian Field in evaluation mode."""

    def __init__(self, field: NeuralJacobianField, meta: dict, step: int):
        self.field, self.meta, self.step = field.eval(), meta, step
        self.near, self.far = meta["near_m"], meta["far_m"]
        self.coarse = meta.get("inference_coarse_samples", 64)
        self.fine = meta.get("inference_fine_samples", 16)
        self.command_names = meta["command_names"]
        self.resolution = tuple(meta["resolution"])
        box = meta.get("robot_box")
        self.box = None if box is None else (torch.tensor(box["low"]), torch.tensor(box["high"]))
        # (width, height) of the input views the encoder was trained on: a larger copy the crop zooms into
        self.input_resolution = tuple(meta.get("input_resolution") or self.resolution)


    @classmethod
    def load(cls, run: Path | str, checkpoint: Path | str | None = None) -> TrainedModel:
        run = Path(run)
        path = Path(checkpoint) if checkpoint else latest_checkpoint(run)
        if path is None or not path.is_file() or not (run / "model.json").is_file():
            raise NjfError(f"{run} holds no trained model (no checkpoint); train one with `njf train`")
        meta = json.loads((run / "model.json").read_text())
        state = torch.load(path, weights_only=False)
        config = dict(meta["field"])
        config["encoder_widths"] = tuple(config["encoder_widths"])
        field = NeuralJacobianField(FieldConfig(**{**BEFORE_SETTINGS_EXISTED, **config}))
        field.load_state_dict(state["model"])
        return cls(field, meta, state["step"])

    @property
    def needs_command(self) -> bool:
        """Whether the run's field sees the command its input image was taken at (``model.command_input``
        or ``model.command_geometry``)."""
        return bool(self.field.config.command_input or self.field.config.command_geometry)

    @torch.no_grad()
    def encode(self, image, K, world_from_camera, command=None) -> Encoding:
        """One view: image (H, W, 3) uint8 at the training resolution or, for a run that crops its input,
        at :attr:`input_resolution`; K (3, 3) at the training resolution; world_from_camera (4, 4);
        ``command`` (n,), the normalised command the image was taken at: needed where
        :attr:`needs_command`, ignored elsewhere."""
        image = _tensor(image, torch.uint8)
        size = tuple(image.shape[1::-1])
        if size not in (self.resolution, self.input_resolution):
            wanted = " or ".join(f"{w}x{h}" for w, h in dict.fromkeys((self.resolution, self.input_resolution)))
            raise NjfError(f"the image is {size[0]}x{size[1]}, the model takes {wanted}; resize it first")
        K = _tensor(K)
        if size != self.resolution:
            K = scaled_intrinsics(K, size[0] / self.resolution[0])
        if self.needs_command:
            if command is None:
                raise NjfError("this run's field sees the command its input image was taken at "
                               "(model.command_input or model.command_geometry): pass the command with the image")
            command = _tensor(command).reshape(1, -1)
            if command.shape[1] != len(self.command_names):
                raise NjfError(f"the command has {command.shape[1]} channels, the run takes {len(self.command_names)}")
        else:
            command = None
        return self.field.encode(image[None], K[None], _tensor(world_from_camera)[None], command)

    def input_image(self, sample, i: int) -> np.ndarray:
        """Camera i of a shard sample as this run's encoder takes it: its larger copy where the run was
        trained on one and the sample has it, else its image at the training resolution."""
        if sample.input_rgb is not None and tuple(sample.input_rgb.shape[2:0:-1]) == self.input_resolution:
            return sample.input_rgb[i]
        return sample.rgb[i]

    def outside_box(self, depth: np.ndarray, K, world_from_camera) -> np.ndarray:
        """(H, W) bool: the pixels whose surface point at ``depth`` (z-depth, m; 0 where unknown)
        lies outside the run's robot box. Rays are sampled only inside the box, so the run cannot
        render these pixels at their depth (all False for a run without a box)."""
        if self.box is None:
            return np.zeros(depth.shape, bool)
        height, width = depth.shape
        origins, directions = pixel_rays(_tensor(K, torch.float64), _tensor(world_from_camera, torch.float64),
                                         image_pixels(width, height).to(torch.float64))
        points = origins + torch.as_tensor(depth, dtype=torch.float64).reshape(-1, 1) * directions
        low, high = (corner.to(torch.float64) for corner in self.box)
        outside = ((points < low) | (points > high)).any(-1).reshape(height, width).numpy()
        return outside & (depth > 0)

    @torch.no_grad()
    def query(self, encoding: Encoding, points) -> FieldOutputs:
        """σ, c, J at world points (N, 3) (batch of one)."""
        return self.field.query(encoding, _tensor(points)[None])

    @torch.no_grad()
    def render(self, encoding: Encoding, K, world_from_camera, pixels, *, delta=None,
               chunk: int = RENDER_CHUNK_RAYS) -> Rendered:
        """Render the rays through ``pixels`` (N, 2) of a camera (K, world_from_camera), ``chunk`` rays
        at a time.

        Rays that miss the robot box are not sampled at all: they render nothing (opacity 0,
        depth at their far end, no motion).
        """
        K, pose, pixels = _tensor(K)[None], _tensor(world_from_camera)[None], _tensor(pixels)
        delta = None if delta is None else _tensor(delta)[None]
        origins, directions = pixel_rays(K, pose, pixels[None])
        entry, exit_, hit = ray_bounds(origins, directions, self.box, self.near, self.far)
        n, rows = pixels.shape[0], torch.nonzero(hit[0]).flatten()
        out = Rendered(depth=exit_[0].clone(), opacity=torch.zeros(n), rgb=torch.zeros(n, 3),
                       surface=origins[0] + exit_[0, :, None] * directions[0],
                       jacobian=torch.zeros(n, 3, len(self.command_names)),
                       flow=None if delta is None else torch.zeros(n, 2))
        flow_kwargs = {} if delta is None else {"delta": delta, "target_K": K, "target_world_from_camera": pose}
        for start in range(0, rows.numel(), chunk):
            part = rows[start:start + chunk]
            rendered = render_coarse_to_fine(self.field.bind(encoding), origins[:, part],
                                             directions[:, part], entry[:, part], exit_[:, part], coarse=self.coarse,
                                             fine=self.fine, **flow_kwargs)
            for name in ("depth", "opacity", "rgb", "surface", "jacobian") + (("flow",) if delta is not None else ()):
                getattr(out, name)[part] = getattr(rendered, name)[0]
        return out

    @torch.no_grad()
    def pixel_jacobians(self, encoding: Encoding, K, world_from_camera, pixels) -> tuple[torch.Tensor, Rendered]:
        """(N, 2, n) image-space Jacobians d(pixel)/d(δu) of the surface points seen at ``pixels``,
        through the projection's derivative; and the rendering they came from."""
        rendered = self.render(encoding, K, world_from_camera, pixels)
        K, pose = _tensor(K), _tensor(world_from_camera)
        camera = to_camera(rendered.surface[None], pose[None])[0]
        x, y, z = camera.unbind(-1)
        z = z.clamp(min=1e-6)
        zeros = torch.zeros_like(z)
        d_pixel_d_camera = torch.stack([torch.stack([K[0, 0] / z, zeros, -K[0, 0] * x / z ** 2], -1),
                                        torch.stack([zeros, K[1, 1] / z, -K[1, 1] * y / z ** 2], -1)], -2)
        d_camera_d_world = pose[:3, :3].T
        return d_pixel_d_camera @ d_camera_d_world @ rendered.jacobian, rendered
