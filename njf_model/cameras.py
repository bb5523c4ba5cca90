"""Pinhole cameras in torch: rays through pixels and projection of points.

Conventions (docs/conventions.md): OpenCV optical frame, pixel centres at integers,
``world_from_camera`` maps camera-frame points to the world. Ray directions are scaled so
their camera-frame z component is 1: the ray parameter t of ``origin + t * direction``
is then the z-depth, the quantity our depth images store.
"""

from __future__ import annotations

import torch

from njf_model.shapes import Float, Tensor, shaped


@shaped
def pixel_rays(K: Float[Tensor, "*batch 3 3"], world_from_camera: Float[Tensor, "*batch 4 4"],
               pixels: Float[Tensor, "*batch R 2"]) -> tuple[Float[Tensor, "*batch R 3"], Float[Tensor, "*batch R 3"]]:
    """World-space (origins, directions) of the rays through ``pixels`` (x, y)."""
    x = (pixels[..., 0] - K[..., None, 0, 2]) / K[..., None, 0, 0]
    y = (pixels[..., 1] - K[..., None, 1, 2]) / K[..., None, 1, 1]
    directions_camera = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    rotation = world_from_camera[..., :3, :3]
    directions = directions_camera @ rotation.transpose(-1, -2)
    origins = world_from_camera[..., None, :3, 3].expand_as(directions)
    return origins, directions


@shaped
def to_camera(points: Float[Tensor, "*batch N 3"], world_from_camera: Float[Tensor, "*batch 4 4"]
              ) -> Float[Tensor, "*batch N 3"]:
    """World points expressed in the camera frame."""
    rotation = world_from_camera[..., :3, :3]
    return (points - world_from_camera[..., None, :3, 3]) @ rotation


@shaped
def project(points: Float[Tensor, "*batch N 3"], K: Float[Tensor, "*batch 3 3"],
            world_from_camera: Float[Tensor, "*batch 4 4"]) -> tuple[Float[Tensor, "*batch N 2"], Float[Tensor, "*batch N"]]:
    """(pixels (x, y), z-depth) of world points; z is clamped away from 0 for the division."""
    camera = to_camera(points, world_from_camera)
    z = camera[..., 2]
    safe_z = torch.where(z.abs() < 1e-6, torch.full_like(z, 1e-6), z)
    x = camera[..., 0] / safe_z * K[..., None, 0, 0] + K[..., None, 0, 2]
    y = camera[..., 1] / safe_z * K[..., None, 1, 1] + K[..., None, 1, 2]
    return torch.stack([x, y], dim=-1), z


def scaled_intrinsics(K: Float[Tensor, "*batch 3 3"], s: float | Tensor) -> Float[Tensor, "*batch 3 3"]:
    """K of the same view resized by s, pixel centres kept aligned (as njf_data.shards.resample does)."""
    scaled = K.clone()
    scaled[..., 0, 0], scaled[..., 1, 1], scaled[..., 0, 1] = K[..., 0, 0] * s, K[..., 1, 1] * s, K[..., 0, 1] * s
    scaled[..., 0, 2], scaled[..., 1, 2] = (K[..., 0, 2] + 0.5) * s - 0.5, (K[..., 1, 2] + 0.5) * s - 0.5
    return scaled
