"""Volume rendering of RGB, depth and flow from any field (the paper's "Training via
Differentiable Rendering").

The renderer takes a ``query(points) -> FieldOutputs`` function and knows nothing of the
network behind it. Along each target ray it samples z-depths between near and far (rays
are scaled so that t is the z-depth), composites density into weights, and renders

- RGB and depth: Σ w c and Σ w t;
- flow: every sample is advected by its Jacobian, x + J δu; the original and advected
  points are composited (with weights normalised by the ray's opacity, so the result is
  the expected surface point), both are projected into the target camera, and the flow is
  the difference of the projections. With the surface Jacobian (njf_model/field.py) J is
  queried once, at the surface point, instead of at every sample.

Sampling: stratified samples over [near, far]; then either samples around a known depth
(training: we have RGB-D) or importance samples from a first coarse pass (inference).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from njf_model.cameras import project
from njf_model.field import FieldOutputs
from njf_model.shapes import Float, Tensor, shaped

# points (B, N, 3) -> FieldOutputs; one whose outputs have no per-sample Jacobian also has .jacobian(points)
Query = Callable[[Tensor], FieldOutputs]


@dataclass
class RenderOutputs:
    rgb: Float[Tensor, "B R 3"]
    depth: Float[Tensor, "B R"]
    opacity: Float[Tensor, "B R"]
    flow: Float[Tensor, "B R 2"] | None
    surface: Float[Tensor, "B R 3"]  # the expected surface point (world)
    jacobian: Float[Tensor, "B R 3 n"]  # composited Jacobian at the surface (world)
    sample_depths: Float[Tensor, "B R S"] | None = None  # where each ray was sampled (z-depth)
    sample_weights: Float[Tensor, "B R S"] | None = None  # and the compositing weight of each sample


def _per_ray(value: float | Tensor, shape: tuple[int, int]) -> Tensor:
    """A bound given for all rays (a float) or per ray (B, R), as (B, R, 1)."""
    return torch.as_tensor(value, dtype=torch.float32).expand(shape)[..., None]


@shaped
def stratified_depths(near: float | Tensor, far: float | Tensor, shape: tuple[int, int], samples: int, *,
                      jitter: bool, generator: torch.Generator | None = None) -> Float[Tensor, "B R S"]:
    """``samples`` z-depths per ray, one in each of equal bins of [near, far] (random within it if jitter).

    ``near`` and ``far`` are one value for all rays or one per ray (B, R).
    """
    offset = torch.rand(*shape, samples, generator=generator) if jitter else torch.full((*shape, samples), 0.5)
    near, far = _per_ray(near, shape), _per_ray(far, shape)
    return near + (far - near) * (torch.arange(samples, dtype=torch.float32) + offset) / samples


@shaped
def depths_around(depth: Float[Tensor, "B R"], valid: Tensor, samples: int, sigma: float, near: float | Tensor,
                  far: float | Tensor, generator: torch.Generator | None = None) -> Float[Tensor, "B R S"]:
    """Samples drawn around a measured depth (uniform over [near, far] where it is invalid)."""
    near, far = _per_ray(near, depth.shape), _per_ray(far, depth.shape)
    around = depth[..., None] + sigma * torch.randn(*depth.shape, samples, generator=generator)
    uniform = near + (far - near) * torch.rand(*depth.shape, samples, generator=generator)
    return torch.minimum(torch.maximum(torch.where(valid[..., None], around, uniform), near), far)


@shaped
def importance_depths(depths: Float[Tensor, "B R S"], weights: Float[Tensor, "B R S"], samples: int
                      ) -> Float[Tensor, "B R T"]:
    """Deterministic samples from the piecewise-constant pdf of ``weights`` over sorted ``depths``."""
    pdf = weights + 1e-5
    pdf = pdf / pdf.sum(-1, keepdim=True)
    cdf = torch.cumsum(pdf, -1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf], -1)
    u = ((torch.arange(samples, dtype=depths.dtype) + 0.5) / samples).expand(*depths.shape[:-1], samples).contiguous()
    index = torch.searchsorted(cdf, u, right=True).clamp(1, depths.shape[-1])
    below = torch.gather(cdf, -1, index - 1)
    above = torch.gather(cdf, -1, index.clamp(max=depths.shape[-1]))
    fraction = (u - below) / (above - below).clamp(min=1e-8)
    padded = torch.cat([depths, depths[..., -1:]], -1)
    left = torch.gather(padded, -1, index - 1)
    right = torch.gather(padded, -1, index)
    return left + fraction * (right - left)


@shaped
def composite_weights(density: Float[Tensor, "B R S"], depths: Float[Tensor, "B R S"],
                      ray_length_per_depth: Float[Tensor, "B R"]) -> Float[Tensor, "B R S"]:
    """Alpha-compositing weights T_i (1 - exp(-σ_i δ_i)) with δ the metric length of each interval."""
    deltas = torch.cat([depths[..., 1:] - depths[..., :-1], torch.full_like(depths[..., :1], 1e-3)], -1)
    alpha = 1.0 - torch.exp(-density * deltas * ray_length_per_depth[..., None])
    transmittance = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1.0 - alpha + 1e-10], -1), -1)[..., :-1]
    return alpha * transmittance


def render_rays(query: Query, origins: Tensor, directions: Tensor, depths: Tensor, *,
                delta: Tensor | None = None, target_K: Tensor | None = None,
                target_world_from_camera: Tensor | None = None, backdrop: Tensor | None = None,
                anchors: Tensor | None = None) -> RenderOutputs:
    """Render rays (B, R) at the given sorted sample depths (B, R, S).

    With ``delta`` (B, n) and the target camera, also renders the flow the command change
    would cause in that camera. ``backdrop`` (B, R): the depth at which what a ray did not
    hit is rendered (the end of its sampled stretch), so a half-transparent ray's depth is
    not pulled towards the camera.

    A query whose outputs carry no per-sample Jacobian (the surface Jacobian,
    :mod:`njf_model.field`) is asked ``query.jacobian(points)`` once per ray, at the rendered
    surface point, or at ``anchors`` (B, R, 3; NaN where unknown): training passes the
    measured surface points, so the flow loss trains the Jacobian, not the geometry.
    """
    batch, rays, samples = depths.shape
    points = origins[:, :, None, :] + depths[..., None] * directions[:, :, None, :]
    outputs = query(points.reshape(batch, rays * samples, 3))
    density = outputs.density.reshape(batch, rays, samples)
    weights = composite_weights(density, depths, directions.norm(dim=-1))
    opacity = weights.sum(-1)
    rgb = (weights[..., None] * outputs.rgb.reshape(batch, rays, samples, 3)).sum(-2)
    depth = (weights * depths).sum(-1)
    if backdrop is not None:
        depth = depth + (1.0 - opacity) * backdrop
    normalised = weights / opacity.clamp(min=1e-6)[..., None]
    surface = (normalised[..., None] * points).sum(-2)
    if outputs.jacobian is not None:
        # Σ w (x + J δu) = x̄ + (Σ w J) δu: the composited Jacobian moves the composited point.
        jacobian = outputs.jacobian.reshape(batch, rays, samples, 3, -1)
        surface_jacobian = (normalised[..., None, None] * jacobian).sum(2)
        moving = surface
    else:
        moving = surface.detach()
        if anchors is not None:
            moving = torch.where(torch.isfinite(anchors), anchors, moving)
        surface_jacobian = query.jacobian(moving)
    flow = None
    if delta is not None:
        moved = moving + (surface_jacobian @ delta[:, None, :, None])[..., 0]
        before, _ = project(moving, target_K, target_world_from_camera)
        after, _ = project(moved, target_K, target_world_from_camera)
        flow = after - before
    return RenderOutputs(rgb, depth, opacity, flow, surface, surface_jacobian, depths, weights)


def render_rays_that_hit(query: Query, hit: Tensor, origins: Tensor, directions: Tensor, depths: Tensor, *,
                         backdrop: Tensor, anchors: Tensor | None = None, **flow_kwargs) -> RenderOutputs:
    """:func:`render_rays` for only the rays with ``hit`` (B, R) set, those that cross the robot box.

    The others render nothing, as they do at inference (``TrainedModel.render``): opacity 0, the
    depth of their ``backdrop``, no colour, no motion, and no samples queried. Each batch row's
    hitting rays are gathered to the front and padded to the row with the most; the padding is
    rendered and discarded. Training draws half its rays anywhere in the target view, and a large
    share of those miss the box: querying the field at their samples cost a step as much as
    useful rays do and taught it nothing.
    """
    if bool(hit.all()):
        return render_rays(query, origins, directions, depths, backdrop=backdrop, anchors=anchors, **flow_kwargs)
    batch, rays, samples = depths.shape
    count = max(int(hit.sum(-1).max()), 1)  # at least one ray, so the loss keeps its graph
    order = torch.argsort((~hit).to(torch.int8), dim=-1, stable=True)[:, :count]  # hitting rays first

    def per_ray(values: Tensor, per_row: Tensor) -> Tensor:
        """``per_row`` (B, count) broadcast over the trailing dimensions of ``values`` (B, ·, ...)."""
        return per_row.reshape(batch, count, *([1] * (values.dim() - 2))).expand(batch, count, *values.shape[2:])

    def gathered(values: Tensor) -> Tensor:
        return torch.gather(values, 1, per_ray(values, order))

    rendered = render_rays(query, gathered(origins), gathered(directions), gathered(depths),
                           backdrop=gathered(backdrop), anchors=None if anchors is None else gathered(anchors),
                           **flow_kwargs)
    kept = gathered(hit)  # False on the padding

    def scattered(part: Tensor | None, nothing: Tensor) -> Tensor | None:
        if part is None:
            return None
        return nothing.scatter(1, per_ray(part, order), torch.where(per_ray(part, kept), part, gathered(nothing)))

    surface = origins + backdrop[..., None] * directions
    n = rendered.jacobian.shape[-1]
    return RenderOutputs(
        rgb=scattered(rendered.rgb, origins.new_zeros(batch, rays, 3)),
        depth=scattered(rendered.depth, backdrop),
        opacity=scattered(rendered.opacity, origins.new_zeros(batch, rays)),
        flow=scattered(rendered.flow, origins.new_zeros(batch, rays, 2)),
        surface=scattered(rendered.surface, surface),
        jacobian=scattered(rendered.jacobian, origins.new_zeros(batch, rays, 3, n)),
        sample_depths=depths,
        sample_weights=scattered(rendered.sample_weights, depths.new_zeros(batch, rays, samples)))


def render_coarse_to_fine(query: Query, origins: Tensor, directions: Tensor, near: float | Tensor,
                          far: float | Tensor, *, coarse: int, fine: int, **flow_kwargs) -> RenderOutputs:
    """Inference: a coarse pass without gradients places the fine samples; one pass renders all.

    ``near`` and ``far``: one value for all rays or one per ray (B, R); what a ray does not
    hit is rendered at its ``far``.
    """
    shape = origins.shape[:2]
    coarse_depths = stratified_depths(near, far, shape, coarse, jitter=False)
    with torch.no_grad():
        first = query((origins[:, :, None, :] + coarse_depths[..., None] * directions[:, :, None, :])
                      .reshape(shape[0], -1, 3))
        weights = composite_weights(first.density.reshape(*shape, coarse), coarse_depths, directions.norm(dim=-1))
        fine_depths = importance_depths(coarse_depths, weights, fine)
    depths, _ = torch.sort(torch.cat([coarse_depths, fine_depths], -1), -1)
    backdrop = _per_ray(far, shape)[..., 0]
    return render_rays(query, origins, directions, depths, backdrop=backdrop, **flow_kwargs)
