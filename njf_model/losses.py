"""Training losses (the paper's L_RGB, L_depth and L_motion) on sampled rays: squared errors, except
the depth's, absolute by default (``depth_loss``).

Each term is a mean over the rays where its target is known (valid depth, known flow), so
the weights keep their meaning whatever the batch holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from njf_data.errors import NjfError
from njf_model.render import RenderOutputs
from njf_model.shapes import Bool, Float, Tensor


@dataclass
class RayTargets:
    rgb: Float[Tensor, "B R 3"]  # [0, 1]
    depth: Float[Tensor, "B R"]  # metres
    depth_valid: Bool[Tensor, "B R"]
    flow: Float[Tensor, "B R 2"]  # pixels of the target view
    flow_valid: Bool[Tensor, "B R"]
    empty: Bool[Tensor, "B R"] | None = None  # the ray's measured surface lies beyond its sampled stretch


@dataclass
class LossWeights:
    rgb: float = 1.0
    depth: float = 1.0  # per (10 cm)^2: depth errors are scaled by DEPTH_UNIT_M first
    flow: float = 0.1  # per pixel^2
    input_depth: float = 1.0  # per 10 cm of absolute error
    empty: float = 1.0  # per unit of opacity rendered by rays that should see nothing
    depth_loss: str = "absolute"  # how a rendered depth error counts: "absolute", or "squared" (the paper's L2)
    free_space: float = 0.0  # per unit of compositing weight placed before a ray's measured surface
    free_space_margin_m: float = 0.015  # how far before the measured depth the space counts as free

    def __post_init__(self):
        if self.depth_loss not in DEPTH_LOSSES:
            raise NjfError(f"depth_loss={self.depth_loss!r} is not one of {', '.join(DEPTH_LOSSES)}")


DEPTH_UNIT_M = 0.1
# An absolute error is the robust choice where the measured depth has outliers: a depth camera's
# silhouette pixels often carry a depth between the robot and what lies behind it, and a squared
# error pulls the rendered edge towards them (on poppy the captured depth is 4.6 mm mean but 0.6 mm
# median from the truth on robot pixels; the absolute error cut held-out depth error by a fifth to a
# quarter at equal steps, docs/benchmarks.md).
DEPTH_LOSSES = ("squared", "absolute")


def _masked_mean(values: Tensor, valid: Tensor) -> Tensor:
    return (values * valid).sum() / valid.sum().clamp(min=1)


def rendering_losses(outputs: RenderOutputs, targets: RayTargets, weights: LossWeights) -> dict[str, Tensor]:
    """{'rgb', 'depth', 'flow', 'empty', 'free_space', 'total'}; the flow term is 0 when nothing was
    rendered for it.

    Colour is supervised only on rays that should hit something: what an empty ray sees lies
    outside the sampled stretch, so the field is asked to render nothing there instead.

    The free-space term is the weight a ray with a measured depth d composites from samples
    closer than d minus a margin: a depth camera says that space is empty. The depth loss
    alone cannot say so: a ray whose weight sits partly in front of the surface and partly
    behind it can still render the right expected depth.
    """
    hits = torch.ones_like(targets.depth, dtype=torch.bool) if targets.empty is None else ~targets.empty
    rgb = _masked_mean(((outputs.rgb - targets.rgb) ** 2).sum(-1), hits)
    empty = torch.zeros(()) if targets.empty is None else _masked_mean(outputs.opacity, targets.empty)
    depth_error = (outputs.depth - targets.depth) / DEPTH_UNIT_M
    depth_error = depth_error ** 2 if weights.depth_loss == "squared" else depth_error.abs()
    depth = _masked_mean(depth_error, targets.depth_valid)
    if outputs.flow is None:
        flow = torch.zeros(())
    else:
        flow = _masked_mean(((outputs.flow - torch.nan_to_num(targets.flow)) ** 2).sum(-1), targets.flow_valid)
    free_space = torch.zeros(())
    if outputs.sample_weights is not None:
        before = outputs.sample_depths < (targets.depth - weights.free_space_margin_m)[..., None]
        free_space = _masked_mean((outputs.sample_weights * before).sum(-1), targets.depth_valid)
    total = (weights.rgb * rgb + weights.depth * depth + weights.flow * flow + weights.empty * empty
             + weights.free_space * free_space)
    return {"rgb": rgb, "depth": depth, "flow": flow, "empty": empty, "free_space": free_space, "total": total}


def input_depth_loss(estimate: Float[Tensor, "B H W"], measured: Float[Tensor, "B H W"], robot: Bool[Tensor, "B H W"],
                     far: float) -> Tensor:
    """Mean absolute error of the encoder's depth estimate over the input view's measured pixels,
    half of it from the robot's pixels and half from the rest.

    The robot covers a few percent of an image; unbalanced, the estimate would learn the table
    and the backdrop and little of what matters. Beyond ``far`` (the backdrop) the target is
    ``far``, the most the estimate can say. An absolute error, not a squared one, keeps depth
    edges sharp: at a silhouette the estimate would otherwise settle between the robot and
    what lies behind it.
    """
    valid = measured > 0
    error = (estimate - measured.clamp(max=far)).abs() / DEPTH_UNIT_M
    return 0.5 * _masked_mean(error, valid & robot) + 0.5 * _masked_mean(error, valid & ~robot)
