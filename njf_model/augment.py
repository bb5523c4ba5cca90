"""Domain randomisation of the input view (the paper's "Domain Randomization Details").

Only the input image is perturbed; the supervision targets stay the undisturbed
observations. Backgrounds are replaced through the robot mask by procedural textures
(smooth colour noise, stripes, checkers) and random patches are laid over the foreground,
standing in for the paper's COCO crops without any download.

Recolouring the background instead (``recolour_probability``: a random two-colour map of its
brightness) keeps the table's edges, texture and shading, which tell where the camera is and
how large things are, and changes only its colours. On poppy it slowed fitting about as much as
replacement did, so lost table geometry is not what makes randomised inputs slow to fit
(docs/benchmarks.md, "Recolouring the input's background").
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from njf_model.shapes import Bool, Tensor, UInt8, shaped


def _procedural_texture(height: int, width: int, generator: torch.Generator) -> Tensor:
    """(H, W, 3) float in [0, 1]: one of smooth noise, stripes or checkers, in random colours."""
    kind = int(torch.randint(3, (1,), generator=generator))
    colours = torch.rand(2, 3, generator=generator)
    if kind == 0:
        cells = int(torch.randint(2, 12, (1,), generator=generator))
        noise = torch.rand(1, 3, cells, cells, generator=generator)
        return F.interpolate(noise, size=(height, width), mode="bicubic", align_corners=False)[0].permute(1, 2, 0).clamp(0, 1)
    yy, xx = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    period = float(torch.randint(3, 16, (1,), generator=generator))
    if kind == 1:
        angle = float(torch.rand(1, generator=generator)) * 3.1416
        phase = (xx * torch.cos(torch.tensor(angle)) + yy * torch.sin(torch.tensor(angle))) / period
        pattern = (torch.sin(phase * 6.2832) > 0).float()
    else:
        pattern = (((xx // period) + (yy // period)) % 2).float()
    return colours[0] * pattern[..., None] + colours[1] * (1 - pattern[..., None])


def _recolour(image: Tensor, generator: torch.Generator) -> Tensor:
    """(H, W, 3) float in [0, 1] with the same brightness pattern mapped between two random colours."""
    brightness = image.mean(dim=-1, keepdim=True)
    low, high = brightness.min(), brightness.max()
    brightness = (brightness - low) / (high - low).clamp(min=1e-6)
    dark, light = torch.rand(2, 3, generator=generator)
    return dark + brightness * (light - dark)


@shaped
def randomise_input(images: UInt8[Tensor, "B H W 3"], masks: Bool[Tensor, "B H W"], generator: torch.Generator, *,
                    background_probability: float = 0.5, patch_probability: float = 0.5,
                    recolour_probability: float = 0.0, max_patches: int = 3) -> UInt8[Tensor, "B H W 3"]:
    """Randomised copies of the input images; the robot (mask) is kept, its surroundings change.

    Each image's background is replaced with ``background_probability``; an image whose background
    was not replaced is recoloured with ``recolour_probability``. At 0 no random number is drawn
    for the recolouring, so runs without it keep their random stream.
    """
    out = images.float() / 255.0
    batch, height, width, _ = images.shape
    for b in range(batch):
        if float(torch.rand(1, generator=generator)) < background_probability:
            texture = _procedural_texture(height, width, generator)
            out[b] = torch.where(masks[b, ..., None], out[b], texture)
        elif recolour_probability > 0 and float(torch.rand(1, generator=generator)) < recolour_probability:
            out[b] = torch.where(masks[b, ..., None], out[b], _recolour(out[b], generator))
        if float(torch.rand(1, generator=generator)) < patch_probability:
            for _ in range(int(torch.randint(1, max_patches + 1, (1,), generator=generator))):
                h = int(torch.randint(height // 8, height // 3 + 1, (1,), generator=generator))
                w = int(torch.randint(width // 8, width // 3 + 1, (1,), generator=generator))
                top = int(torch.randint(0, height - h + 1, (1,), generator=generator))
                left = int(torch.randint(0, width - w + 1, (1,), generator=generator))
                out[b, top:top + h, left:left + w] = _procedural_texture(h, w, generator)
    return (out * 255.0).round().to(torch.uint8)
