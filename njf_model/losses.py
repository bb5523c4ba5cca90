"""Training losses (the paper's L_RGB, L_depth and L_motion): squared errors on sampled rays.

Each term is a mean over the rays where its target is known (valid depth, known flow), so
the weights keep their meaning whatever the batch holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from njf_model.render import RenderOutputs
from njf_model.shapes import Bool, Float, Tensor


@dataclass
class RayTargets:
    rgb: Float[Tensor, "B R 3"]  # [0, 1]
    depth: Float[Tensor, "B R"]  # metres
    depth_valid: Bool[Tensor, "B R"]
    flow: Float[Tensor, "B R 2"]  # pixels of the target view
    flow_valid: Bool[Tensor, "B R"]


@dataclass
class LossWeights:
    rgb: float = 1.0
    depth: float = 1.0  # per (10 cm)^2: depth errors are scaled by DEPTH_UNIT_M first
    flow: float = 0.1  # per pixel^2


DEPTH_UNIT_M = 0.1


def _masked_mean(values: Tensor, valid: Tensor) -> Tensor:
    return (values * valid).sum() / valid.sum().clamp(min=1)


def rendering_losses(outputs: RenderOutputs, targets: RayTargets, weights: LossWeights) -> dict[str, Tensor]:
    """{'rgb', 'depth', 'flow', 'total'}; the flow term is 0 when nothing was rendered for it."""
    rgb = ((outputs.rgb - targets.rgb) ** 2).sum(-1).mean()
    depth = _masked_mean(((outputs.depth - targets.depth) / DEPTH_UNIT_M) ** 2, targets.depth_valid)
    if outputs.flow is None:
        flow = torch.zeros(())
    else:
        flow = _masked_mean(((outputs.flow - torch.nan_to_num(targets.flow)) ** 2).sum(-1), targets.flow_valid)
    total = weights.rgb * rgb + weights.depth * depth + weights.flow * flow
    return {"rgb": rgb, "depth": depth, "flow": flow, "total": total}
