"""Turning shard samples into one training step's batch: views, rays, sample depths, targets.

For each timestep of the batch (the paper's training loop) one camera is the input view
and another the target view. Target rays go through pixel centres, a share of them drawn
from the robot's pixels so the Jacobian gets enough signal; sample depths are stratified
over [near, far] plus a few around the measured depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from njf_model.augment import randomise_input
from njf_model.bounds import ray_bounds
from njf_model.cameras import pixel_rays, scaled_intrinsics
from njf_model.losses import RayTargets
from njf_model.render import depths_around, stratified_depths


@dataclass
class StepBatch:
    input_images: torch.Tensor  # (B, H, W, 3) uint8, randomised (or B, sH, sW, 3: the larger copy)
    input_K: torch.Tensor  # (B, 3, 3) of the input images
    input_world_from_camera: torch.Tensor  # (B, 4, 4)
    input_depth: torch.Tensor  # (B, H, W) measured depth of the input view (m, 0 = invalid)
    input_mask: torch.Tensor  # (B, H, W) bool robot mask of the input view
    origins: torch.Tensor  # (B, R, 3)
    directions: torch.Tensor  # (B, R, 3)
    depths: torch.Tensor  # (B, R, S) sorted sample z-depths
    backdrop: torch.Tensor  # (B, R) end of each ray's sampled stretch: where what it misses is rendered
    target_K: torch.Tensor
    target_world_from_camera: torch.Tensor
    delta: torch.Tensor  # (B, n)
    targets: RayTargets
    anchors: torch.Tensor  # (B, R, 3) the measured surface point of each ray (world; NaN where none is known)
    hit: torch.Tensor  # (B, R) bool: the ray crosses the robot box (all True without one); the others see nothing
    command: torch.Tensor | None = None  # (B, n) the normalised command the input images were taken at


def collate(samples: list[dict]) -> dict:
    """Stack loader tensors of several samples (episode/step kept as lists)."""
    out = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        out[key] = torch.stack(values) if isinstance(values[0], torch.Tensor) else values
    return out


def _pick_views(cameras: int, batch: int, input_view_fraction: float, generator: torch.Generator
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(input, target) camera indices per sample.

    The target is another camera, as in the paper, except for ``input_view_fraction`` of the
    samples, which render the input view itself: control renders the rays of the camera it
    sees through, so the field must be good there too.
    """
    inputs = torch.randint(cameras, (batch,), generator=generator)
    if cameras == 1:
        return inputs, inputs
    shift = torch.randint(1, cameras, (batch,), generator=generator)
    same = torch.rand(batch, generator=generator) < input_view_fraction
    return inputs, torch.where(same, inputs, (inputs + shift) % cameras)


def _pick_pixels(mask: torch.Tensor, rays: int, robot_fraction: float, generator: torch.Generator,
                 flow: torch.Tensor | None = None, moving_fraction: float = 0.0) -> torch.Tensor:
    """(R, 2) integer pixel positions (x, y) of one target view.

    ``moving_fraction`` of the robot rays are drawn with a probability proportional to the
    length of the view's flow (H, W, 2; NaN unknown counts as still), the rest uniformly: the
    links that move most are the small distal ones, whose servos otherwise get a few rays a step."""
    height, width = mask.shape
    robot = torch.nonzero(mask.flatten()).flatten()
    n_robot = int(round(robot_fraction * rays)) if robot.numel() else 0
    chosen = torch.randint(height * width, (rays - n_robot,), generator=generator)
    if n_robot:
        n_moving = int(round(moving_fraction * n_robot)) if flow is not None else 0
        if n_moving:
            speed = torch.nan_to_num(torch.linalg.vector_norm(flow.float().reshape(-1, 2)[robot], dim=-1), nan=0.0)
            if speed.sum() > 0:
                chosen = torch.cat([chosen, robot[torch.multinomial(speed, n_moving, replacement=True,
                                                                    generator=generator)]])
            else:
                n_moving = 0
        chosen = torch.cat([chosen, robot[torch.randint(robot.numel(), (n_robot - n_moving,), generator=generator)]])
    return torch.stack([chosen % width, chosen // width], dim=-1)


def make_batch(batch: dict, *, rays: int, robot_fraction: float, coarse: int, fine: int, near: float, far: float,
               depth_sigma: float, background_probability: float, patch_probability: float,
               generator: torch.Generator, input_view_fraction: float = 0.0,
               box: tuple[torch.Tensor, torch.Tensor] | None = None, large_inputs: bool = False,
               moving_fraction: float = 0.0, recolour_probability: float = 0.0) -> StepBatch:
    """One step's batch from collated loader tensors (B timesteps of C cameras).

    With ``box`` (low, high world corners, see :mod:`njf_model.bounds`) each ray is sampled
    only inside it; a ray whose measured surface lies beyond its stretch is *empty*: it must
    render nothing, which carves the robot's silhouette into the field. With ``large_inputs``
    the input view is the shards' larger copy of it, where they keep one (``input_rgb``), with
    its K; its depth and mask stay at the training resolution.
    """
    size, cameras = batch["rgb"].shape[0], batch["rgb"].shape[1]
    inputs, targets = _pick_views(cameras, size, input_view_fraction, generator)
    rows = torch.arange(size)
    input_K = batch["K"][rows, inputs]
    if large_inputs and "input_rgb" in batch:
        images, masks = batch["input_rgb"][rows, inputs], batch["input_mask"][rows, inputs]
        input_K = scaled_intrinsics(input_K, images.shape[2] / batch["rgb"].shape[3])
    else:
        images, masks = batch["rgb"][rows, inputs], batch["mask"][rows, inputs]
    input_images = randomise_input(images, masks, generator, background_probability=background_probability,
                                   patch_probability=patch_probability, recolour_probability=recolour_probability)
    pixels = torch.stack([_pick_pixels(batch["mask"][b, targets[b]], rays, robot_fraction, generator,
                                       batch["flow"][b, targets[b]], moving_fraction) for b in range(size)])
    x, y = pixels[..., 0], pixels[..., 1]
    target_K, target_pose = batch["K"][rows, targets], batch["world_from_camera"][rows, targets]
    origins, directions = pixel_rays(target_K, target_pose, pixels.float())

    def at_pixels(images: torch.Tensor) -> torch.Tensor:
        return images[rows, targets][rows[:, None], y, x]

    entry, exit_, hit = ray_bounds(origins, directions, box, near, far)
    depth = at_pixels(batch["depth"])
    flow = at_pixels(batch["flow"])
    inside = (depth >= entry - depth_sigma) & (depth <= exit_ + depth_sigma)
    empty = depth > exit_ + depth_sigma
    ray_targets = RayTargets(rgb=at_pixels(batch["rgb"]).float() / 255.0, depth=depth,
                             depth_valid=(depth > 0) & inside, flow=flow,
                             flow_valid=torch.isfinite(flow).all(-1) & ~empty, empty=empty)
    measured = (depth > 0) & inside & ~empty
    anchors = torch.where(measured[..., None], origins + depth[..., None] * directions, torch.nan)
    guided = depths_around(depth, (depth > 0) & inside, fine, depth_sigma, entry, exit_, generator=generator)
    sample_depths = torch.cat([stratified_depths(entry, exit_, (size, rays), coarse, jitter=True, generator=generator),
                               guided], -1)
    return StepBatch(input_images, input_K, batch["world_from_camera"][rows, inputs],
                     batch["depth"][rows, inputs], batch["mask"][rows, inputs], origins,
                     directions, torch.sort(sample_depths, -1).values, exit_, target_K, target_pose, batch["delta"],
                     ray_targets, anchors, hit, command=batch.get("command"))
