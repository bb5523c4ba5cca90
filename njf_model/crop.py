"""The input view cropped to the robot: the encoder sees the robot box's projection, zoomed.

The robot covers a few percent of a 128x96 camera image (about 220 pixels of poppy-arm), and
the encoder's features are at half that resolution. Cropping the input image to where the
robot box (:mod:`njf_model.bounds`) projects, at the same output size, spends the encoder's
pixels on the robot instead of the table and the backdrop. The crop is a change of
intrinsics: the cropped image is what a camera with ``K_crop`` would see, so the field
projects points with ``K_crop`` and nothing else changes. The box is fixed for a run, so a
fixed camera always gets the same crop. The source image may be larger than the crop (`njf shard
--input-scale` keeps such copies of the input view, njf_data/shards/sample.py): then the zoom shows
detail the training resolution does not have.
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F

from njf_model.cameras import project
from njf_model.shapes import Float, Tensor, UInt8, shaped


@shaped
def crop_windows(K: Float[Tensor, "B 3 3"], world_from_camera: Float[Tensor, "B 4 4"], low: Tensor, high: Tensor,
                 source_size: tuple[int, int], output_size: tuple[int, int]
                 ) -> tuple[Float[Tensor, "B 2"], Float[Tensor, "B"]]:
    """(left-top corner, source pixels per output pixel) of each view's crop: the bounding rectangle of
    the box's eight projected corners, widened to the output's aspect ratio; the whole image where a
    corner lies behind the camera (its aspect ratio must then be the output's). Corners in the source
    image's pixel coordinates (pixel centres at integers: the image spans [-0.5, W - 0.5])."""
    width, height = output_size
    corners = torch.tensor(list(itertools.product(*zip(low.tolist(), high.tolist()))), dtype=K.dtype)
    pixels, z = project(corners.expand(K.shape[0], 8, 3), K, world_from_camera)
    x, y = pixels[..., 0], pixels[..., 1]
    x0, x1, y0, y1 = x.amin(1) - 0.5, x.amax(1) + 0.5, y.amin(1) - 0.5, y.amax(1) + 0.5
    scale = torch.maximum((x1 - x0) / width, (y1 - y0) / height)
    corner = torch.stack([(x0 + x1) / 2 - scale * width / 2, (y0 + y1) / 2 - scale * height / 2], -1)
    behind = (z <= 1e-3).any(1)
    corner = torch.where(behind[:, None], torch.full_like(corner, -0.5), corner)
    scale = torch.where(behind, torch.full_like(scale, source_size[0] / width), scale)
    return corner, scale


def cropped_intrinsics(K: Tensor, corner: Tensor, scale: Tensor) -> Tensor:
    """K of the cropped view: pixel u of the crop looks where (pixel coordinate) corner + (u + 0.5) * scale
    of the original does."""
    cropped = K.clone()
    cropped[:, 0, 0] = K[:, 0, 0] / scale
    cropped[:, 1, 1] = K[:, 1, 1] / scale
    cropped[:, 0, 2] = (K[:, 0, 2] - corner[:, 0]) / scale - 0.5
    cropped[:, 1, 2] = (K[:, 1, 2] - corner[:, 1]) / scale - 0.5
    return cropped


def _grid(corner: Tensor, scale: Tensor, source_size: tuple[int, int], output_size: tuple[int, int]
          ) -> Float[Tensor, "B H W 2"]:
    """grid_sample coordinates (align_corners=False) of the crop's pixel centres in the source image."""
    (source_width, source_height), (width, height) = source_size, output_size
    u = torch.arange(width, dtype=corner.dtype) + 0.5
    v = torch.arange(height, dtype=corner.dtype) + 0.5
    x = corner[:, 0, None] + u[None] * scale[:, None]  # (B, W) pixel coordinates in the source
    y = corner[:, 1, None] + v[None] * scale[:, None]
    x, y = (x + 0.5) / source_width * 2 - 1, (y + 0.5) / source_height * 2 - 1
    return torch.stack([x[:, None, :].expand(-1, height, -1), y[:, :, None].expand(-1, -1, width)], -1)


def resample(maps: Tensor, grid: Tensor, mode: str) -> Tensor:
    """(B, h, w[, C]) maps of the source view seen through the crop's ``grid`` (zeros outside). The grid's
    coordinates are relative to the image's extent, so maps of the same view at another resolution
    (its measured depth at the training resolution) go through the same crop."""
    channels_last = maps.dim() == 4
    x = maps.permute(0, 3, 1, 2) if channels_last else maps[:, None]
    out = F.grid_sample(x.float(), grid, mode=mode, padding_mode="zeros", align_corners=False)
    return out.permute(0, 2, 3, 1) if channels_last else out[:, 0]


@shaped
def crop_to_box(images: UInt8[Tensor, "B H W 3"], K: Float[Tensor, "B 3 3"], world_from_camera: Float[Tensor, "B 4 4"],
                low: Tensor, high: Tensor, output_size: tuple[int, int] | None = None
                ) -> tuple[Tensor, Float[Tensor, "B 3 3"], Tensor]:
    """The images cropped to the box's projection at ``output_size`` (width, height; default their own),
    their K, and the sampling grid (for cropping other maps of the same views with :func:`resample`).
    Black outside the image."""
    source_size = (images.shape[2], images.shape[1])
    output_size = output_size or source_size
    corner, scale = crop_windows(K, world_from_camera, low, high, source_size, output_size)
    grid = _grid(corner, scale, source_size, output_size)
    cropped = resample(images, grid, "bilinear").round().clamp(0, 255).to(torch.uint8)
    return cropped, cropped_intrinsics(K, corner, scale), grid
