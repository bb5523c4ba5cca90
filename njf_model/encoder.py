"""The image encoder: a small CNN, trained from scratch, giving a feature volume at 1/2 resolution.

Like pixelNeRF's ResNet encoder it keeps features from several depths (fine detail from
the early layers, context from the deep ones), upsampled to a common 1/2 resolution and
mixed by a 1x1 convolution. It is much smaller: no pretrained weights can be had here,
and on a 2-core CPU every encoded image counts. GroupNorm instead of BatchNorm, since a
batch holds only a few images.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from njf_data.errors import NjfError
from njf_model.shapes import Float, Tensor, UInt8, shaped

IMAGE_MEAN, IMAGE_STD = 0.5, 0.25


def pixelwise(maps: Float[Tensor, "B C h w"], weight: Float[Tensor, "O C"], bias: Tensor | None = None
              ) -> Float[Tensor, "B h w O"]:
    """A 1x1 convolution of the maps as one matrix product over their pixels, returned pixel by
    pixel (B, h, w, O); ``.permute(0, 3, 1, 2)`` views it as channels-last maps.

    The encoder's maps are channels-last (the image comes in pixel by pixel), so their pixels are
    already rows and nothing is copied. A 1x1 convolution copied them into its own layout and
    handed on maps that bilinear upsampling reads about fifteen times slower than channels-last
    ones (measured: 1.4 against 0.08 ms for one 64-channel map at 1/2 of 128x96, one thread)."""
    batch, channels, height, width = maps.shape
    rows = F.linear(maps.permute(0, 2, 3, 1).reshape(-1, channels), weight, bias)
    return rows.reshape(batch, height, width, -1)


def _block(channels_in: int, channels_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(channels_in, channels_out, 3, stride=stride, padding=1, bias=False),
        nn.GroupNorm(8, channels_out), nn.ReLU(inplace=True),
        nn.Conv2d(channels_out, channels_out, 3, padding=1, bias=False),
        nn.GroupNorm(8, channels_out), nn.ReLU(inplace=True),
    )


def checked_widths(widths) -> tuple[int, ...]:
    """The stages' channels as a tuple, or a clear error: GroupNorm splits each into 8 groups."""
    widths = tuple(widths)
    if not widths or any(w <= 0 or w % 8 for w in widths):
        raise NjfError(f"model.encoder_widths={list(widths)}: give one or more positive multiples of 8 "
                       "(the channels of each stage), e.g. [32,64,128]")
    return widths


def checked_stage_blocks(blocks, widths: tuple[int, ...]) -> tuple[int, ...]:
    """Extra residual blocks per stage as a tuple (empty: none), or a clear error."""
    blocks = tuple(blocks)
    if blocks and (len(blocks) != len(widths) or any(not isinstance(b, int) or b < 0 for b in blocks)):
        raise NjfError(f"model.encoder_stage_blocks={list(blocks)}: give one whole number (0 or more) per stage "
                       f"of model.encoder_widths={list(widths)}, e.g. {[0] + [1] * (len(widths) - 1)}, or [] for none")
    return blocks


def checked_refine_blocks(blocks, feature_dim: int) -> int:
    """The number of refine blocks, or a clear error: a whole number, on features GroupNorm can split."""
    if not isinstance(blocks, int) or blocks < 0:
        raise NjfError(f"model.encoder_refine_blocks={blocks!r}: give a whole number, 0 or more")
    if blocks and feature_dim % 8:
        raise NjfError(f"model.encoder_refine_blocks={blocks} needs model.feature_dim a multiple of 8 "
                       f"(it is {feature_dim})")
    return blocks


class _Refine(nn.Module):
    """A residual pair of 3x3 convolutions, on the mixed half-resolution features or within a stage.

    The 1x1 mix only adds the levels pixel by pixel: a fine feature on a thin link cannot be
    read in the light of the coarse context around it. These layers can. The second
    convolution starts at zero, so an encoder with them starts as the one without.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.layers = nn.Sequential(
            nn.GroupNorm(8, channels), nn.ReLU(), nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.GroupNorm(8, channels), nn.ReLU(), nn.Conv2d(channels, channels, 3, padding=1),
        )
        nn.init.zeros_(self.layers[-1].weight)
        nn.init.zeros_(self.layers[-1].bias)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layers(x)


class ImageEncoder(nn.Module):
    """(B, H, W, 3) uint8 images -> (B, F, H/2, W/2) features.

    One stride-2 stage per entry of ``widths`` (its channels). Each stage widens what a feature
    sees: three stages see about 43 pixels of the input, four about 91. A link's depth depends
    on the pose of the links before it, which a small window does not show. ``refine_blocks``
    residual 3x3 blocks then work on the mixed features at half resolution (:class:`_Refine`).
    ``stage_blocks`` (one entry per stage, or empty) adds residual blocks at the end of a stage:
    a block at 1/4 or 1/8 resolution does a sixteenth or a sixty-fourth of the arithmetic of one
    at 1/2, where the pose of the arm is read. (Measured, ``(0, 1, 1)`` still made a training step
    18 % slower and did not fit better: docs/training.md.)
    """

    downsampling = 2

    def __init__(self, feature_dim: int = 64, widths: tuple[int, ...] = (32, 64, 128), refine_blocks: int = 0,
                 stage_blocks: tuple[int, ...] = ()):
        super().__init__()
        widths = checked_widths(widths)
        checked_refine_blocks(refine_blocks, feature_dim)
        stage_blocks = checked_stage_blocks(stage_blocks, widths) or (0,) * len(widths)
        inputs = (3,) + widths[:-1]
        self.stages = nn.ModuleList([
            nn.Sequential(_block(c_in, c_out, 2), *[_Refine(c_out) for _ in range(blocks)]) if blocks
            else _block(c_in, c_out, 2)
            for c_in, c_out, blocks in zip(inputs, widths, stage_blocks)])
        self.mix = nn.Conv2d(sum(widths), feature_dim, 1)
        self.refine = nn.Sequential(*[_Refine(feature_dim) for _ in range(refine_blocks)])
        self.feature_dim = feature_dim

    @shaped
    def forward(self, images: UInt8[Tensor, "B H W 3"]) -> Float[Tensor, "B F h w"]:
        x = (images.permute(0, 3, 1, 2).float() / 255.0 - IMAGE_MEAN) / IMAGE_STD
        levels = []
        for stage in self.stages:
            x = stage(x)
            levels.append(x)
        # The 1x1 mix is linear in each pixel and bilinear upsampling is linear in each channel, so
        # the two commute: mixing each level at its own resolution and upsampling the mixed
        # features is the mix of the upsampled levels, without upsampling and concatenating all
        # their channels at half resolution (there, the mix's backward alone took a tenth of a
        # training step).
        size = levels[0].shape[-2:]
        weights = self.mix.weight.flatten(1).split([level.shape[1] for level in levels], dim=1)
        mixed = pixelwise(levels[0], weights[0], self.mix.bias).permute(0, 3, 1, 2)
        for level, weight in zip(levels[1:], weights[1:]):
            mixed = mixed + F.interpolate(pixelwise(level, weight).permute(0, 3, 1, 2), size=size, mode="bilinear",
                                          align_corners=False)
        return self.refine(mixed)
