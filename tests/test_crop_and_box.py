"""The robot box from the training masks, and the input view cropped to it."""

from __future__ import annotations

import numpy as np
import torch

from njf_model.bounds import robot_box
from njf_model.cameras import project
from njf_model.crop import crop_to_box
from njf_model.field import FieldConfig, NeuralJacobianField


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_from_camera of a camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], -1)
    pose[:3, 3] = eye
    return pose


K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 128, 96
CUBE_LOW, CUBE_HIGH = np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.05, 0.1])


def _cube_views(eyes: list[np.ndarray]) -> dict:
    """Depth and mask images of a 10 cm cube, ray-cast into cameras at ``eyes``."""
    depth, mask, poses = [], [], []
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    for eye in eyes:
        pose = _look_at(eye, np.array([0.0, 0.0, 0.05]))
        directions = np.stack([(xx - K[0, 2]) / K[0, 0], (yy - K[1, 2]) / K[1, 1], np.ones_like(xx)], -1)
        world = directions @ pose[:3, :3].T
        safe = np.where(np.abs(world) < 1e-9, 1e-9, world)
        t0, t1 = (CUBE_LOW - eye) / safe, (CUBE_HIGH - eye) / safe
        entry, exit_ = np.minimum(t0, t1).max(-1), np.maximum(t0, t1).min(-1)
        hit = exit_ > entry
        depth.append(np.where(hit, entry, 0.0).astype(np.float32))  # t is the z-depth: directions have z = 1
        mask.append(hit)
        poses.append(pose)
    return {"depth": torch.tensor(np.stack(depth)), "mask": torch.tensor(np.stack(mask)),
            "K": torch.tensor(np.stack([K] * len(eyes))), "world_from_camera": torch.tensor(np.stack(poses))}


EYES = [np.array([0.6, 0.0, 0.3]), np.array([0.0, 0.6, 0.3]), np.array([-0.45, -0.45, 0.35])]


def test_the_box_bounds_the_robot_and_ignores_mask_pixels_the_other_cameras_do_not_see_as_robot() -> None:
    views = _cube_views(EYES)
    low, high = robot_box([views], margin_m=0.0, quantile=0.0)
    assert np.allclose(low, CUBE_LOW, atol=0.01) and np.allclose(high, CUBE_HIGH, atol=0.01)
    # A silhouette pixel of camera 0 given the depth of the floor far behind the cube: lifted, it lies
    # where no other camera sees robot, so the box must not grow to hold it.
    wrong = dict(views)
    wrong["mask"], wrong["depth"] = views["mask"].clone(), views["depth"].clone()
    wrong["mask"][0, 5, 5], wrong["depth"][0, 5, 5] = True, 1.5
    low, high = robot_box([wrong], margin_m=0.0, quantile=0.0)
    assert np.allclose(low, CUBE_LOW, atol=0.01) and np.allclose(high, CUBE_HIGH, atol=0.01)


def _crop_of(image: np.ndarray, pose: np.ndarray):
    images = torch.tensor(image[None])
    return crop_to_box(images, torch.tensor(K[None], dtype=torch.float32),
                       torch.tensor(pose[None], dtype=torch.float32),
                       torch.tensor(CUBE_LOW, dtype=torch.float32), torch.tensor(CUBE_HIGH, dtype=torch.float32))


def test_the_crop_frames_the_box_and_its_intrinsics_say_where_each_point_appears() -> None:
    pose = _look_at(EYES[0], np.array([0.0, 0.0, 0.05]))
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    point = torch.tensor([[[0.02, -0.03, 0.07]]])
    pixel, _ = project(point, torch.tensor(K[None], dtype=torch.float32), torch.tensor(pose[None], dtype=torch.float32))
    col, row = (int(round(v)) for v in pixel[0, 0].tolist())
    image[row - 1:row + 2, col - 1:col + 2] = 255  # a white 3x3 spot where the point appears
    cropped, cropped_K, _ = _crop_of(image, pose)
    assert cropped.shape == (1, HEIGHT, WIDTH, 3)
    assert float(cropped_K[0, 0, 0]) > 1.5 * K[0, 0]  # the cube is small in the image: the crop zooms in
    pixel, _ = project(point, cropped_K, torch.tensor(pose[None], dtype=torch.float32))
    col, row = (int(round(v)) for v in pixel[0, 0].tolist())
    assert cropped[0, row, col].min() > 200  # the spot is where the crop's K projects the point
    corners = torch.tensor([[[x, y, z] for x in (CUBE_LOW[0], CUBE_HIGH[0]) for y in (CUBE_LOW[1], CUBE_HIGH[1])
                             for z in (CUBE_LOW[2], CUBE_HIGH[2])]], dtype=torch.float32)
    projected, _ = project(corners, cropped_K, torch.tensor(pose[None], dtype=torch.float32))
    x, y = projected[0, :, 0], projected[0, :, 1]
    assert x.min() >= -0.51 and x.max() <= WIDTH - 0.49 and y.min() >= -0.51 and y.max() <= HEIGHT - 0.49
    # tight: the box spans the crop's width or its height
    assert x.max() - x.min() > 0.9 * WIDTH or y.max() - y.min() > 0.9 * HEIGHT


def test_a_box_behind_the_camera_leaves_the_image_whole() -> None:
    behind = _look_at(EYES[0], 2 * EYES[0])  # looking away from the cube
    image = np.random.default_rng(0).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    cropped, cropped_K, _ = _crop_of(image, behind)
    assert np.allclose(cropped_K[0].numpy(), K, atol=1e-4)
    assert np.abs(cropped[0].numpy().astype(int) - image).max() <= 1


def test_the_field_encodes_the_crop_and_maps_input_view_maps_through_it() -> None:
    field = NeuralJacobianField(FieldConfig(n_commands=2, feature_dim=8, encoder_widths=(8, 8, 8), width=16,
                                            jacobian_hidden=16, box_low_m=tuple(CUBE_LOW), box_high_m=tuple(CUBE_HIGH)))
    views = _cube_views(EYES[:1])
    image = torch.zeros(1, HEIGHT, WIDTH, 3, dtype=torch.uint8)
    encoding = field.encode(image, views["K"].float(), views["world_from_camera"].float())
    assert encoding.crop_grid is not None and float(encoding.K[0, 0, 0]) > 1.5 * K[0, 0]
    seen_mask = field.as_encoded(encoding, views["mask"])
    assert seen_mask.dtype == torch.bool and seen_mask.shape == (1, HEIGHT, WIDTH)
    # the cube fills far more of the crop than of the original image
    assert seen_mask.float().mean() > 2 * views["mask"].float().mean()
    plain = NeuralJacobianField(FieldConfig(n_commands=2, feature_dim=8, encoder_widths=(8, 8, 8), width=16,
                                            jacobian_hidden=16, input_crop=False, box_low_m=tuple(CUBE_LOW),
                                            box_high_m=tuple(CUBE_HIGH)))
    encoding = plain.encode(image, views["K"].float(), views["world_from_camera"].float())
    assert encoding.crop_grid is None and torch.equal(plain.as_encoded(encoding, views["mask"]), views["mask"])


def test_a_crop_at_twice_the_size_gives_the_encoder_four_times_the_pixels_of_the_same_window() -> None:
    def field(size):
        return NeuralJacobianField(FieldConfig(n_commands=2, feature_dim=8, encoder_widths=(8, 8, 8), width=16,
                                               jacobian_hidden=16, box_low_m=tuple(CUBE_LOW),
                                               box_high_m=tuple(CUBE_HIGH), input_size=size))

    views = _cube_views(EYES[:1])
    image = torch.zeros(1, HEIGHT, WIDTH, 3, dtype=torch.uint8)
    K_, pose = views["K"].float(), views["world_from_camera"].float()
    single, double = field(None).encode(image, K_, pose), field((2 * WIDTH, 2 * HEIGHT)).encode(image, K_, pose)
    assert double.image_size == (2 * WIDTH, 2 * HEIGHT)
    assert double.features.shape[-2:] == (2 * single.features.shape[-2], 2 * single.features.shape[-1])
    # the same window of the scene: twice the focal length, the centre where a pixel twice as fine puts it
    assert torch.allclose(double.K[0, :2, :2], 2 * single.K[0, :2, :2], rtol=1e-5)
    assert torch.allclose(double.K[0, :2, 2], 2 * (single.K[0, :2, 2] + 0.5) - 0.5, atol=1e-3)
    seen = field((2 * WIDTH, 2 * HEIGHT)).as_encoded(double, views["mask"])
    assert seen.shape == (1, 2 * HEIGHT, 2 * WIDTH)
    assert abs(seen.float().mean() - field(None).as_encoded(single, views["mask"]).float().mean()) < 0.02
