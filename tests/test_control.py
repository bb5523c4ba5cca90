"""The controller: exact solves with a hand-built field, bounds, the closed loop on the finger."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from conftest import njf, tiny_finger_shards
from njf_model import control
from njf_model.broyden import BroydenController
from njf_model.cameras import project
from njf_model.control import (ControlParams, ImageTarget, JacobianController, blur_gray, box_qp, huber_weights,
                               projection_jacobians, solve, solve_image, surface_jacobians)
from njf_model.field import FieldOutputs

TINY = ["--set", "batch_size=2", "--set", "rays_per_image=96", "--set", "coarse_samples=10", "--set",
        "fine_samples=4", "--set", "model.width=32", "--set", "model.feature_dim=16", "--set",
        "model.encoder_widths=[8,16,16]", "--set", "log_every=20", "--set", "checkpoint_every=20",
        "--set", "inference_coarse_samples=16", "--set", "inference_fine_samples=8"]
K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
POSE = torch.eye(4)


def wall_query(points: torch.Tensor) -> FieldOutputs:
    """An opaque wall at z = 1 m whose Jacobian (3 x 3) varies with x and y, so points differ."""
    slab = ((points[..., 2] - 1.0).abs() < 0.02).float()
    x, y = points[..., 0], points[..., 1]
    base = torch.tensor([[0.02, -0.01, 0.0], [0.0, 0.03, 0.01], [0.05, 0.01, -0.02]])
    J = base + torch.stack([torch.stack([y, x, 0 * x], -1), torch.stack([0 * x, y, x], -1),
                            torch.stack([x * y, 0 * x, y], -1)], -2) * 0.1
    return FieldOutputs(slab * 500.0, torch.full(points.shape[:-1] + (3,), 0.5), J)


@pytest.fixture(scope="module")
def rendered():
    pixels = np.array([[x, y] for x in (3.0, 15.0, 28.0) for y in (4.0, 12.0, 20.0)])
    surface, J3, depth, opacity = surface_jacobians(wall_query, K, POSE, pixels, 0.5, 1.5, coarse=200, fine=32)
    assert torch.allclose(opacity, torch.ones(len(pixels)), atol=1e-3)
    return pixels, surface, J3


def test_solver_recovers_a_known_command_change_in_3d_and_2d(rendered) -> None:
    pixels, surface, J3 = rendered
    true_du = np.array([0.03, -0.05, 0.02])
    exact = ControlParams(damping=0.0, max_step=0.5)
    moved = surface + (J3 @ torch.as_tensor(true_du, dtype=torch.float32))
    du_3d = solve(J3.numpy().astype(np.float64), (moved - surface).numpy(), np.zeros(3), exact)
    np.testing.assert_allclose(du_3d, true_du, atol=1e-5)

    J2 = projection_jacobians(surface, J3, K, POSE).numpy().astype(np.float64)
    before, _ = project(surface[None], K[None], POSE[None])
    after, _ = project(moved[None], K[None], POSE[None])
    np.testing.assert_allclose(before[0].numpy(), pixels, atol=2e-3)  # surface points lie on their rays
    du_2d = solve(J2, (after - before)[0].numpy(), np.zeros(3), exact)
    np.testing.assert_allclose(du_2d, true_du, atol=2e-3)  # the projection is nearly linear at this size
    gradient = ControlParams(method="gradient", damping=0.0, max_step=0.5, gradient_iterations=600, gradient_lr=0.005)
    np.testing.assert_allclose(solve(J2, (after - before)[0].numpy(), np.zeros(3), gradient), true_du, atol=5e-3)


def test_guided_rendering_matches_the_full_rendering(rendered) -> None:
    pixels, surface, J3 = rendered
    guided = surface_jacobians(wall_query, K, POSE, pixels, 0.5, 1.5, depth_guess=np.full(len(pixels), 0.99),
                               guided=16, guide_width_m=0.03)
    assert torch.allclose(guided[0], surface, atol=6e-3)  # within the guided samples spacing (4 mm)
    assert torch.allclose(guided[1], J3, atol=2e-3)


def half_wall_query(points: torch.Tensor) -> FieldOutputs:
    """The wall, only where x < 0: rays right of the image centre see nothing."""
    out = wall_query(points)
    return FieldOutputs(out.density * (points[..., 0] < 0).float(), out.rgb, out.jacobian)


class HalfWallModel:
    """What the controller needs of a trained model, over the half wall."""

    near, far, coarse, fine, box = 0.5, 1.5, 64, 16, None
    field = SimpleNamespace(bind=lambda encoding: half_wall_query)

    def encode(self, image, K, world_from_camera, command=None):
        self.command = command  # what a run trained with model.command_input would see
        return None


def test_skipped_rays_come_back_empty_and_the_others_unchanged(rendered) -> None:
    pixels, surface, J3 = rendered
    skip = np.arange(len(pixels)) % 2 == 1
    out = surface_jacobians(wall_query, K, POSE, pixels, 0.5, 1.5, coarse=200, fine=32, skip=skip)
    assert torch.allclose(out[0][~skip], surface[~skip]) and torch.allclose(out[1][~skip], J3[~skip])
    assert (out[3][skip] == 0).all() and (out[1][skip] == 0).all()
    nothing = surface_jacobians(wall_query, K, POSE, pixels, 0.5, 1.5, skip=np.ones(len(pixels), bool), n_commands=3)
    assert nothing[1].shape == (len(pixels), 3, 3) and (nothing[3] == 0).all()


def test_rays_that_show_nothing_are_rendered_again_only_every_few_steps(monkeypatch) -> None:
    skips = []
    real = control.surface_jacobians

    def spy(*args, skip=None, **kwargs):
        skips.append(skip.copy())
        return real(*args, skip=skip, **kwargs)

    monkeypatch.setattr(control, "surface_jacobians", spy)
    points = np.array([[x, y] for x in (3.0, 28.0) for y in (4.0, 12.0, 20.0)])  # left three hit, right three miss
    controller = JacobianController(HalfWallModel(), K.numpy(), POSE.numpy(),
                                    ControlParams(recheck_every=4, min_points=3))
    for _ in range(9):
        result = controller.step(None, points, points + 1.0, np.ones(len(points), bool), np.zeros(3))
        assert result.used.tolist() == [True] * 3 + [False] * 3
    skips = np.array(skips)
    assert not skips[0].any() and not skips[:, :3].any()  # the first look renders all; hits are never skipped
    assert (skips[1:, 3:] == False).sum(0).tolist() == [2, 2, 2]  # noqa: E712 (each miss: once in 4 steps)


def test_too_few_points_hold_the_robot_still() -> None:
    points = np.array([[3.0, y] for y in (4.0, 8.0, 12.0, 16.0, 20.0)])  # five points on the wall
    targets, visible, u = points + 1.0, np.ones(len(points), bool), np.array([0.1, -0.2, 0.3])
    model = HalfWallModel()
    enough = JacobianController(model, K.numpy(), POSE.numpy(), ControlParams(min_points=5))
    result = enough.step(None, points, targets, visible, u)
    assert result.used.all() and np.abs(result.du).max() > 1e-3
    assert np.array_equal(model.command, u)  # the frame is encoded with the command it was taken at
    too_few = JacobianController(HalfWallModel(), K.numpy(), POSE.numpy(), ControlParams(min_points=6))
    result = too_few.step(None, points, targets, visible, u)
    assert not result.used.any() and np.all(result.du == 0)


def test_the_online_correction_learns_a_joint_the_model_has_backwards(rendered) -> None:
    pixels, surface, J3 = rendered
    model_J = projection_jacobians(surface, J3, K, POSE).numpy().astype(np.float64)  # (9, 2, 3) px per unit
    plant = model_J.copy()
    plant[:, :, 1] *= -1.0  # the robot moves the other way along channel 1 than the field says
    goal_u = np.array([0.2, 0.3, -0.1])
    targets = pixels + plant @ goal_u
    wall = SimpleNamespace(near=0.5, far=1.5, coarse=64, fine=16, box=None, encode=lambda *args: None,
                           field=SimpleNamespace(bind=lambda encoding: wall_query))

    def final_error(correction: float) -> float:
        controller = JacobianController(wall, K.numpy(), POSE.numpy(), ControlParams(correction=correction))
        u = np.zeros(3)
        for _ in range(40):
            points = pixels + plant @ u
            u = np.clip(u + controller.step(None, points, targets, np.ones(len(pixels), bool), u).du, -1, 1)
        return float(np.abs(u - goal_u).max())

    assert final_error(0.5) < 0.01
    assert final_error(0.0) > 0.1  # without it the loop pushes channel 1 the wrong way


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_gate_uses_the_correction_only_where_the_model_is_wrong(rendered, seed: int) -> None:
    # Targets drawn anew each step, so that δu is not driven by the tracker's noise; the points are
    # tracked with 0.03 px of noise. Where the field is exact the residuals learn only that noise and
    # predict the motion worse than the model alone: the gate settles on the model. Where the field
    # has a channel backwards the corrected Jacobians predict better: the gate settles on them.
    pixels, surface, J3 = rendered
    model_J = projection_jacobians(surface, J3, K, POSE).numpy().astype(np.float64)
    wall = SimpleNamespace(near=0.5, far=1.5, coarse=64, fine=16, box=None, encode=lambda *args: None,
                           field=SimpleNamespace(bind=lambda encoding: wall_query))

    def corrected_steps(plant: np.ndarray, params: ControlParams) -> list[bool]:
        rng = np.random.default_rng(seed)
        controller, u, used = JacobianController(wall, K.numpy(), POSE.numpy(), params), np.zeros(3), []
        for _ in range(30):
            points = pixels + plant @ u + rng.normal(0.0, 0.03, pixels.shape)
            targets = pixels + plant @ rng.uniform(-0.5, 0.5, 3)
            result = controller.step(None, points, targets, np.ones(len(pixels), bool), u)
            used.append(result.corrected)
            u = np.clip(u + result.du, -1, 1)
        return used

    backwards = model_J.copy()
    backwards[:, :, 1] *= -1.0
    assert not any(corrected_steps(model_J, ControlParams())[-10:])
    assert all(corrected_steps(backwards, ControlParams())[-10:])
    assert all(corrected_steps(model_J, ControlParams(gate_correction=False))[1:])  # ungated: always, once learnt
    assert not any(corrected_steps(backwards, ControlParams(correction=0.0)))


def test_bounds_hold_and_the_bounded_solution_is_optimal() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(10, 2, 4))
    want = A @ np.array([0.5, -0.4, 0.02, 0.3])  # far beyond one step
    u = np.array([0.0, -0.95, 0.0, 0.98])
    du = solve(A, want, u, ControlParams(damping=0.0, max_step=0.1))
    assert np.all(np.abs(du) <= 0.1 + 1e-12) and np.all(np.abs(u + du) <= 1 + 1e-12)
    H, g = np.einsum("kdi,kdj->ij", A, A) / 10, np.einsum("kdi,kd->i", A, want) / 10
    objective = lambda x: 0.5 * x @ H @ x - g @ x  # noqa: E731
    low, high = np.maximum(-0.1, -1 - u), np.minimum(0.1, 1 - u)
    for _ in range(300):  # no feasible point is better
        other = rng.uniform(low, high)
        assert objective(du) <= objective(other) + 1e-9
    assert np.allclose(box_qp(np.eye(2), np.array([5.0, -0.2]), -np.ones(2), np.ones(2)), [1.0, -0.2])


def test_with_a_huber_scale_a_few_wrong_points_no_longer_pull_the_step() -> None:
    rng = np.random.default_rng(1)
    A = rng.normal(size=(40, 2, 3))
    true_du = np.array([0.02, -0.03, 0.01])
    want = A @ true_du
    want[:3] += 6.0  # three points the tracker put 8 px from where they are
    loose = ControlParams(damping=0.0, max_step=0.5)
    plain = solve(A, want, np.zeros(3), loose)
    robust = solve(A, want, np.zeros(3), replace(loose, robust_px=0.5))
    assert np.linalg.norm(plain - true_du) > 0.05  # least squares follows the wrong points
    assert np.linalg.norm(robust - true_du) < 0.25 * np.linalg.norm(plain - true_du)
    np.testing.assert_allclose(huber_weights(np.array([[0.3, 0.4], [3.0, 4.0]]), 1.0), [1.0, 0.2])


def test_the_damping_grows_after_steps_that_fall_short_of_their_prediction_and_shrinks_after_good_ones() -> None:
    controller = JacobianController(None, K.numpy(), POSE.numpy(), ControlParams(max_damping_scale=16.0))
    targets, used = np.zeros((4, 2)), np.array([True, True, True, False])
    error = np.full((4, 2), 2.0)

    def last_step_predicting(residual: float) -> None:
        controller._last_step = (targets.copy(), used, error.copy(), np.full((4, 2), residual))

    for expected in (4.0, 16.0, 16.0):  # predicted to reach the target, the step achieved nothing
        last_step_predicting(0.0)
        controller._judge_last_step(targets, used, error)
        assert controller.damping_scale == expected
    last_step_predicting(0.0)
    controller._judge_last_step(targets, used, np.full((4, 2), 0.1))  # it did what it predicted
    assert controller.damping_scale == 8.0
    last_step_predicting(0.0)
    controller._judge_last_step(targets + 1.0, used, error)  # a new reference step: a new problem
    assert controller.damping_scale == 1.0
    fixed = JacobianController(None, K.numpy(), POSE.numpy(), ControlParams(adaptive_damping=False))
    fixed._last_step = (targets.copy(), used, error.copy(), np.zeros((4, 2)))
    fixed._judge_last_step(targets, used, error)
    assert fixed.damping_scale == 1.0


def test_with_patience_the_damping_starts_again_after_that_many_steps_at_its_cap() -> None:
    targets, used, error = np.zeros((4, 2)), np.ones(4, bool), np.full((4, 2), 2.0)

    def scales(params: ControlParams, steps: int) -> list[float]:
        controller, seen = JacobianController(None, K.numpy(), POSE.numpy(), params), []
        for _ in range(steps):  # every step predicted to reach the target and achieved nothing
            controller._last_step = (targets.copy(), used, error.copy(), np.zeros((4, 2)))
            controller._judge_last_step(targets, used, error)
            seen.append(controller.damping_scale)
        return seen

    assert scales(ControlParams(max_damping_scale=16.0), 6) == [4.0, 16.0, 16.0, 16.0, 16.0, 16.0]
    # at the cap on steps 2 and 3: started again on the third, and grows from there
    assert scales(ControlParams(max_damping_scale=16.0, damping_patience=2), 6) == [4.0, 16.0, 1.0, 4.0, 16.0, 1.0]


def test_with_judge_sigmas_a_shortfall_within_the_measurement_noise_leaves_the_damping_alone() -> None:
    rng = np.random.default_rng(0)
    targets, used = np.zeros((100, 2)), np.ones(100, bool)
    before = np.full((100, 2), 1.0)  # 2 px² per point; predicted to fall to 1.62 px² (expected 0.38)
    predicted = np.full((100, 2), 0.9)

    def judged(params: ControlParams, after: np.ndarray) -> float:
        controller = JacobianController(None, K.numpy(), POSE.numpy(), params)
        controller._last_step = (targets.copy(), used, before.copy(), predicted.copy())
        controller._judge_last_step(targets, used, after)
        return controller.damping_scale

    # achieved 0.07 px² on average (under a quarter of 0.38), but the points scatter by ±0.6 px²: a
    # standard error of 0.06, so the shortfall is within two of them
    noisy = np.sqrt(np.clip(2.0 - 0.07 + rng.normal(scale=0.6, size=100), 0.0, None))[:, None] * np.sqrt(0.5) * np.ones(2)
    assert judged(ControlParams(judge_sigmas=0.0), noisy) == 4.0  # on the ratio alone
    assert judged(ControlParams(judge_sigmas=2.0), noisy) == 1.0
    # a step that achieved nothing at every point is short however it is judged
    assert judged(ControlParams(judge_sigmas=2.0), before.copy()) == 4.0


def test_servoing_on_the_image_brings_a_shifted_frame_back_onto_its_target_exactly() -> None:
    # The robot's image moves by the shift d plus s M u (tracking px; M: model px per unit command, every
    # point's 2D Jacobian), so only u* = -M⁻¹ d / s shows the target frame again. The image residual, solved
    # through the points' Jacobians, walks there, with no tracker in between.
    rng = np.random.default_rng(3)
    scale, shift, M = 4.0, np.array([1.3, -0.9]), np.array([[1.0, 0.3], [-0.2, 1.0]])
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 2.0)
    targets = np.array([[x, y] for x in (10.0, 20.0, 30.0) for y in (8.0, 15.0, 22.0)])  # model px (40x30)
    J = np.repeat(M[None], len(targets), axis=0)
    # the robot: only the 11x11 windows round the targets' tracking pixels, so windows put elsewhere
    # (round the targets' model px, say) count nothing and make no step
    robot = np.zeros(texture.shape, np.float32)
    for x, y in np.rint((targets + 0.5) * scale - 0.5).astype(int):
        robot[y - 5:y + 6, x - 5:x + 6] = 1.0
    target = ImageTarget(blur_gray(texture), robot, scale)
    goal = -np.linalg.solve(M, shift) / scale

    def filmed(u):
        dx, dy = shift + scale * M @ u
        return cv2.warpAffine(texture, np.float32([[1, 0, dx], [0, 1, dy]]), (160, 120), flags=cv2.INTER_CUBIC,
                              borderMode=cv2.BORDER_REFLECT)
    u, params = np.zeros(2), ControlParams(image_damping=1e-6, max_step=1.0)
    first = solve_image(J, targets, filmed(u), target, u, params)
    assert np.linalg.norm(first - goal) < 0.2 * np.linalg.norm(goal)  # one linear step: most of the way
    for _ in range(6):
        u = u + solve_image(J, targets, filmed(u), target, u, params)
    np.testing.assert_allclose(u, goal, atol=2e-3)
    # pixels the target frame does not show as robot are left out: none left, no step
    nowhere = ImageTarget(target.gray, np.zeros(texture.shape, np.float32), scale)
    assert np.array_equal(solve_image(J, targets, filmed(np.zeros(2)), nowhere, np.zeros(2), params), np.zeros(2))
    with pytest.raises(ValueError, match="live frame at the target's resolution"):
        solve_image(J, targets, filmed(u)[:60], target, u, params)


def test_broyden_learns_a_linear_plant() -> None:
    rng = np.random.default_rng(1)
    plant = rng.normal(size=(6, 2, 2)) * 20  # px per unit
    start, goal_u = rng.normal(size=(6, 2)) * 5, np.array([0.3, -0.2])
    targets, u = start + plant @ goal_u, np.zeros(2)
    controller = BroydenController(6, 2, control=ControlParams(max_step=0.1))
    for _ in range(30):
        points = start + plant @ u
        controller.observe(points, np.ones(6, bool))
        u = u + controller.step(points, targets, np.ones(6, bool), u)
    np.testing.assert_allclose(u, goal_u, atol=1e-3)


def test_the_broyden_baseline_keeps_plain_least_squares_when_njf_gets_a_huber_scale() -> None:
    rng = np.random.default_rng(2)
    estimate = rng.normal(size=(12, 2, 3)) * 10
    points, targets = rng.normal(size=(12, 2)), rng.normal(size=(12, 2))
    targets[:2] += 8.0  # two points far off, which a Huber scale would down-weight

    def first_solved_step(control: ControlParams) -> np.ndarray:
        controller = BroydenController(12, 3, control=control)
        controller.J[:], controller._probing = estimate, 3  # exploration done
        return controller.step(points, targets, np.ones(12, bool), np.zeros(3))

    plain = ControlParams(max_step=0.5)
    assert not np.allclose(solve(estimate, targets - points, np.zeros(3), replace(plain, robust_px=1.0)),
                           solve(estimate, targets - points, np.zeros(3), plain))  # the scale matters here
    np.testing.assert_array_equal(first_solved_step(replace(plain, robust_px=1.0)), first_solved_step(plain))


def test_reference_points_are_kept_where_the_field_renders_the_robot() -> None:
    from njf_data.errors import NjfError
    from njf_model.closed_loop import Reference, keep_robot_points, lift_reference

    def half_wall(points: torch.Tensor) -> FieldOutputs:  # the wall of wall_query, only where x < 0
        out = wall_query(points)
        return FieldOutputs(out.density * (points[..., 0] < 0).float(), out.rgb, out.jacobian)

    def model_of(query):
        return SimpleNamespace(encode=lambda image, K, pose, command=None: None,
                               field=SimpleNamespace(bind=lambda encoding: query),
                               near=0.5, far=1.5, coarse=200, fine=32, box=None)

    on, off = [5.0, 10.0], [25.0, 10.0]  # pixel x < 15.5 looks at x < 0
    tracks = np.array([[on, on, on], [off, off, off], [on, on, off], [off, on, off]])  # (N=4, K=3, 2)
    reference = Reference(gray=np.zeros((3, 24, 32)), images=np.zeros((3, 24, 32, 3)), tracks=tracks,
                          markers=np.zeros((3, 1, 3)), joints=np.zeros((3, 2)), commands=np.zeros((3, 2)))
    kept = keep_robot_points(reference, model_of(half_wall), K, POSE, count=2)
    np.testing.assert_array_equal(kept.tracks, tracks[[0, 2]])  # the two on the robot in the most frames
    np.testing.assert_array_equal(kept.on_robot, [[True, True, True], [True, True, False]])
    # each kept point's surface in each frame, for 3D targets: on the wall (z = 1 m) where it shows the robot
    assert kept.world_points.shape == (2, 3, 3)
    np.testing.assert_allclose(kept.world_points[kept.on_robot][:, 2], 1.0, atol=0.02)
    rays = np.linalg.inv(K.numpy()) @ np.append(on, 1.0)
    np.testing.assert_allclose(kept.world_points[0, 0], rays / rays[2], atol=0.02)
    lifted = replace(kept, world_points=None)  # what lift_reference, which 3D targets no longer need, gives
    lift_reference(lifted, model_of(half_wall), K, POSE)
    np.testing.assert_allclose(lifted.world_points, kept.world_points)
    # the robot's mask around the kept points of each frame, as the tracker weights its windows by
    masked = keep_robot_points(reference, model_of(half_wall), K, POSE, count=2, mask_size=(32, 24))
    assert masked.masks.shape == (3, 24, 32)
    assert masked.masks[0, 10, 5] > 0.9 and masked.masks[0, 10, 7] > 0.9  # at and beside a point on the wall
    assert masked.masks[0, 10, 12] == 0 and masked.masks[0, 20, 5] == 0  # beyond the margin: not rendered
    assert masked.masks[2, 10, 24] < 0.1  # beside point 1's frame-2 position, past the wall's edge
    kept = keep_robot_points(reference, model_of(half_wall), K, POSE, count=4)
    assert len(kept.tracks) == 3  # a point the field never shows on the robot is dropped whatever the count
    with pytest.raises(NjfError, match="none of the reference points"):
        empty = lambda p: FieldOutputs(0 * wall_query(p).density, wall_query(p).rgb, wall_query(p).jacobian)  # noqa: E731
        keep_robot_points(reference, model_of(empty), K, POSE, count=2)


def test_points_lost_from_the_target_frame_are_found_from_the_frame_before() -> None:
    import cv2

    from njf_model.closed_loop import Reference, Views, locate

    views = Views((32, 24), (128, 96))
    texture = cv2.GaussianBlur(np.random.default_rng(0).uniform(0, 255, (96, 128)), (0, 0), 2).astype(np.uint8)
    blank = np.full_like(texture, 128)  # frame 1 shows nothing Lucas-Kanade can hold on to
    tracks = np.stack([np.array([[x, y] for x in (8.0, 16.0, 24.0) for y in (8.0, 16.0)])] * 2, axis=1)
    reference = Reference(gray=np.stack([texture, blank]), images=np.zeros((2, 24, 32, 3)), tracks=tracks,
                          markers=np.zeros((2, 1, 3)), joints=np.zeros((2, 1)), commands=np.zeros((2, 1)))
    live = np.roll(texture, (1, 2), axis=(0, 1))  # the robot just short of frame 1: half a model pixel from frame 0
    _, from_blank = locate(replace(reference, gray=reference.gray[[1, 1]]), 1, live, views)
    assert not from_blank.any()  # with nothing to fall back on, every point is lost
    positions, visible = locate(reference, 1, live, views)
    assert visible.all()
    np.testing.assert_allclose(positions - tracks[:, 0], np.tile([[0.5, 0.25]], (len(tracks), 1)), atol=0.05)


def _bar_reference(views, frame, bar, track_points):
    """A one-frame reference of the bar scene (tests/test_masked_lk.py) with the bar's mask at the model's
    resolution, as the field renders it."""
    import cv2

    from njf_model.closed_loop import Reference

    mask = cv2.resize(bar, views.model_size, interpolation=cv2.INTER_AREA)[None]  # the field's, (K, H, W)
    return Reference(gray=frame.astype(np.uint8)[None], images=np.zeros((1, 24, 32, 3)),
                     tracks=views.to_model(track_points)[:, None], markers=np.zeros((1, 1, 3)),
                     joints=np.zeros((1, 1)), commands=np.zeros((1, 1)), masks=mask)


def test_the_tracker_weights_its_windows_by_the_references_robot_mask() -> None:
    from njf_model.closed_loop import Views, locate
    from tests.test_masked_lk import SHIFT, bar_scene

    views = Views((32, 24), (128, 96))  # tracking at 4x: the bar is 3 model pixels wide
    frame, bar = bar_scene((0.0, 0.0))
    live, _ = bar_scene(SHIFT)
    track_points = np.array([[x, y] for x in (59.0, 60.0, 67.0, 68.0) for y in (30.0, 40.0, 50.0, 60.0)])
    reference = _bar_reference(views, frame, bar, track_points)
    truth = reference.tracks[:, 0] + SHIFT / views.scale
    plain, seen = locate(replace(reference, masks=None), 0, live.astype(np.uint8), views)
    weighted, seen_weighted = locate(reference, 0, live.astype(np.uint8), views)
    assert seen.all() and seen_weighted.all()
    plain_error = np.linalg.norm(plain - truth, axis=1)
    weighted_error = np.linalg.norm(weighted - truth, axis=1)
    assert np.median(weighted_error) < 0.5 * np.median(plain_error)
    assert np.median(weighted_error) < 0.015  # model pixels: 0.06 tracking pixels (plain: 0.24)


def test_the_tracker_holds_a_thin_link_from_where_it_found_it_on_the_previous_frame() -> None:
    from njf_model.closed_loop import Views, locate
    from tests.test_masked_lk import bar_scene

    views = Views((32, 24), (128, 96))
    shift = np.array([6.0, 3.0])  # tracking pixels: more than the 5-px bar's width
    frame, bar = bar_scene((0.0, 0.0), left=60, width=5)
    live, _ = bar_scene(shift, left=60, width=5)
    points = np.array([[x, y] for x in (61.0, 62.0, 63.0) for y in (30.0, 40.0, 50.0, 60.0)])
    reference = _bar_reference(views, frame, bar, points)
    truth = views.to_model(points + shift)
    # the premise: the plain window is mostly background, and pyramidal Lucas-Kanade stays on it
    alone, seen = locate(reference, 0, live.astype(np.uint8), views)
    assert seen.all() and np.median(np.linalg.norm(alone - truth, axis=1)) > 1.0
    # from the previous frame's positions (a tenth of a model pixel off) the window's robot pixels match
    prior = (truth + 0.1, np.ones(len(points), bool))
    held, seen = locate(reference, 0, live.astype(np.uint8), views, prior=prior)
    assert seen.all()
    np.testing.assert_allclose(held, truth, atol=0.01)


def test_the_tracker_refined_coarse_to_fine_follows_a_link_further_than_one_scale_does() -> None:
    from njf_model.closed_loop import Views, locate
    from tests.test_masked_lk import bar_scene

    views = Views((32, 24), (128, 96))
    shift = np.array([9.0, -5.0])  # tracking pixels: beyond the weighted window's half-width (6)
    frame, bar = bar_scene((0.0, 0.0), left=52, width=16)
    live, _ = bar_scene(shift, left=52, width=16)
    points = np.array([[x, y] for x in np.arange(54.0, 67.0, 3.0) for y in (30.0, 40.0, 50.0, 60.0)])
    reference = _bar_reference(views, frame, bar, points)
    truth = views.to_model(points + shift)
    # the premise: pyramidal Lucas-Kanade settles on the background and one scale cannot reach the bar
    one, seen = locate(reference, 0, live.astype(np.uint8), views, levels=1)
    assert seen.sum() >= 5 and np.median(np.linalg.norm(one - truth, axis=1)[seen]) > 1.0
    three, seen_three = locate(reference, 0, live.astype(np.uint8), views, levels=3)
    np.testing.assert_array_equal(seen_three, seen)  # refining does not change which points are seen
    np.testing.assert_allclose(three[seen], truth[seen], atol=0.01)


def test_a_wrong_prior_does_not_move_a_point_the_tracker_found() -> None:
    from njf_model.closed_loop import Views, locate
    from tests.test_masked_lk import SHIFT, bar_scene

    views = Views((32, 24), (128, 96))
    frame, bar = bar_scene((0.0, 0.0), left=56)
    live, _ = bar_scene(SHIFT, left=56)
    points = np.array([[x, y] for x in (60.0, 62.0, 64.0) for y in (30.0, 40.0, 50.0, 60.0)])
    reference = _bar_reference(views, frame, bar, points)
    found, _ = locate(reference, 0, live.astype(np.uint8), views)
    for offset in ([3.0, 0.0], [-3.0, 2.0]):  # tracking pixels
        prior = (views.to_model(points + SHIFT + offset), np.ones(len(points), bool))
        with_prior, seen = locate(reference, 0, live.astype(np.uint8), views, prior=prior)
        assert seen.all()
        np.testing.assert_allclose(with_prior, found, atol=1e-3)


def test_the_live_check_finds_a_poor_match_where_the_live_video_disagrees_and_where_it_took_the_point() -> None:
    from njf_model.closed_loop import Views, wrong_matches
    from tests.test_masked_lk import bar_scene

    views = Views((32, 24), (128, 96))
    before, after = np.array([2.0, 1.0]), np.array([3.0, 1.5])  # tracking pixels: the bar on two live frames
    # the bar scene's contrast stretched fourfold (its grey levels spread 14 about 128), so that a window
    # off the bar differs from its template by more than LIVE_CHECK_RESIDUAL, as in poppy's frames
    stretch = lambda image: np.clip((image - 128.0) * 4 + 128, 0, 255)  # noqa: E731
    frame, bar = bar_scene((0.0, 0.0), left=52, width=16)
    previous, live = (stretch(bar_scene(shift, left=52, width=16)[0]).astype(np.uint8) for shift in (before, after))
    points = np.array([[x, y] for x in np.arange(56.0, 65.0, 4.0) for y in (30.0, 40.0, 50.0, 60.0)])
    reference = _bar_reference(views, stretch(frame), bar, points)
    held = (previous, views.to_model(points + before), np.ones(len(points), bool))
    seen = np.ones(len(points), bool)
    right = views.to_model(points + after)
    wrong, followed = wrong_matches(reference, 0, live, views, right, seen, held, 1.0)
    assert not wrong.any() and np.array_equal(followed, right)  # a right match keeps its position
    # matches 12 tracking pixels (3 model px) to the left: half on the table, far from where the
    # live video took the points, which is where the bar took them
    off = right - [3.0, 0.0]
    wrong, followed = wrong_matches(reference, 0, live, views, off, seen, held, 1.0)
    assert wrong.all()
    np.testing.assert_allclose(followed, right, atol=0.1)
    # within the allowed distance, unseen on this frame, or not held on the last: not judged, not moved
    for args in ((off, seen, held, 4.0), (off, ~seen, held, 1.0), (off, seen, held[:2] + (~seen,), 1.0)):
        wrong, followed = wrong_matches(reference, 0, live, views, *args)
        assert not wrong.any() and np.array_equal(followed, off)
    # without the reference's masks there is no residual on robot pixels to judge by
    assert not wrong_matches(replace(reference, masks=None), 0, live, views, off, seen, held, 1.0)[0].any()


# --- the closed loop with a tiny trained finger run ---------------------------------------------

@pytest.fixture(scope="module")
def finger_run(tmp_path_factory) -> tuple[Path, Path]:
    root = tiny_finger_shards(tmp_path_factory.mktemp("control") / "finger", cameras=3, steps=6)
    run = root.parent / "run"
    assert njf("train", root, "--out", run, "--steps", "20", *TINY, "--quiet") == 0
    return root, run


FINGER_HINGES = ["knuckle", "middle"]  # the bundled finger's channels, both hinges


def write_task(folder: Path, **changes) -> Path:
    task = {"name": "reach", "robot": "finger", "camera": "cam02", "targets": "2d", "advance_px": 0.3,
            "final_px": 0.15, "max_steps": 8, "points": 40, "interpolate": 2, "track_scale": 4,
            "commands": [[0, 0], [0.6, 0.6]]} | changes
    path = folder / f"{task['name']}.json"
    path.write_text(json.dumps(task))
    return path


def test_closed_loop_on_the_finger_reduces_the_distance_to_goal(finger_run, tmp_path: Path) -> None:
    from njf_model.control_eval import control, write_pictures

    dataset, run = finger_run
    document, pictures = control(run, str(write_task(tmp_path)), dataset=dataset)
    njf_run = document["scenarios"]["clean"]
    goal = [t["goal_error_mm"] for t in njf_run["distance_to_goal"]]
    assert njf_run["steps"] >= 1 and njf_run["points"] > 0
    assert goal[-1] < 0.7 * goal[0], f"distance to goal went from {goal[0]:.1f} to {goal[-1]:.1f} mm"
    assert document["baseline"]["steps"] >= 1  # the Broyden baseline ran on the same task
    # The sim's truth about the points: at rest the robot is in the reference's first pose, so the
    # true distance to the first targets is small (a convention slip in lifting would make it large).
    first = njf_run["distance_to_goal"][0]
    assert first["true_rms_px"] < 0.5 and njf_run["tracking_error_px"] >= 0
    # ... and each of its joints where the reference's first frame has it; the per-joint errors at the
    # end name the finger's hinges and average to the reported mean
    assert first["max_joint_error_deg"] < 2.0, first
    per_joint = njf_run["final_joint_errors_deg"]
    assert sorted(per_joint) == FINGER_HINGES
    assert np.mean(list(per_joint.values())) == pytest.approx(njf_run["final_joint_error_deg"])
    paths = write_pictures(document, pictures, tmp_path / "out")
    assert json.loads(paths["metrics"].read_text())["task"] == "reach"
    assert paths["plot_clean"].stat().st_size > 0 and paths["sheet_clean"].stat().st_size > 0


def test_max_advance_limits_the_reference_steps_advanced_on_one_frame(finger_run, tmp_path: Path) -> None:
    from njf_model.control_eval import control

    dataset, run = finger_run
    # Every reference step but the last reads as reached (advance_px is huge): without a limit the
    # loop runs to the last one on its first frame; with one, a frame advances at most one step.
    task = str(write_task(tmp_path, advance_px=1e3, max_steps=3, interpolate=3))
    ahead = {}
    for limit in (0, 1):
        document, _ = control(run, task, dataset=dataset, tracking="oracle", controllers=("njf",), max_advance=limit)
        assert document["max_advance"] == limit
        trace = document["scenarios"]["clean"]["distance_to_goal"]
        ahead[limit] = max(t["reference_step"] - t["step"] for t in trace)
    assert ahead[0] == 8  # all nine reference steps' last one, on frame 0
    assert ahead[1] == 1


def test_the_tasks_live_check_runs_in_the_loop_and_is_reported(finger_run, tmp_path: Path, monkeypatch) -> None:
    import njf_model.closed_loop as closed_loop
    from njf_model.control_eval import control

    dataset, run = finger_run
    calls = []
    judge = closed_loop.wrong_matches
    monkeypatch.setattr(closed_loop, "wrong_matches", lambda *a, **k: calls.append(1) or judge(*a, **k))
    task = str(write_task(tmp_path, max_steps=4))
    for check in (0.0, 0.5):
        document, _ = control(run, task, dataset=dataset, controllers=("njf",), live_check_px=check)
        assert document["live_check_px"] == check and document["scenarios"]["clean"]["steps"] >= 1
        # judged while on, never while off
        assert (len(calls) > 0) == (check > 0)
    # Every match held on the previous frame judged wrong, and the live video taking each point 5 px
    # right of its match. Followed, the loop holds those positions: from the second pass on (the first
    # has no previous frame to judge by) the tracker is at least about 5 px from the sim's truth (more as
    # the loop, misled, drives the finger off). Dropped, the second pass sees no point; then none is held, none judged, and the
    # third sees them all again.
    def everything_wrong(reference, k, live_gray, views, points, visible, previous, max_px, levels=None):
        return visible & previous[2], points + [5.0, 0.0]
    monkeypatch.setattr(closed_loop, "wrong_matches", everything_wrong)
    traces = {}
    for action in ("follow", "drop"):
        document, _ = control(run, task, dataset=dataset, controllers=("njf",), live_check_px=0.5,
                              live_check_action=action)
        clean = document["scenarios"]["clean"]
        assert document["live_check_action"] == action and clean["contradicted_matches"] > 0
        traces[action] = clean["distance_to_goal"]
    follow = traces["follow"]
    assert follow[0]["tracking_error_px"] < 2.0 and len(follow) > 2
    assert all(t["tracking_error_px"] > 3.5 for t in follow[1:])
    unseen = lambda t: t["rms_px"] is None or np.isinf(t["rms_px"])  # noqa: E731
    assert [unseen(t) for t in traces["drop"][:3]] == [False, True, False]


def test_the_last_reference_step_servos_on_the_image_when_the_task_says_so(finger_run, tmp_path: Path,
                                                                          monkeypatch) -> None:
    import njf_model.broyden as broyden
    import njf_model.control as controller
    from njf_model.control_eval import control

    dataset, run = finger_run
    calls = []
    for module in (controller, broyden):  # the NJF controller's solve and the baseline's
        solve_on_image = module.solve_image
        monkeypatch.setattr(module, "solve_image",
                            lambda *a, f=solve_on_image, m=module.__name__, **k: calls.append(m) or f(*a, **k))
    # every step but the last reads as reached at once; the last (final_px 0) is servoed on to the step limit
    task = str(write_task(tmp_path, advance_px=1e3, final_px=0.0, max_steps=12, interpolate=1))
    # the image with a gate no reading passes (1e-6 px) is the points; one every reading passes is the image
    for alignment, gate in (("points", 0.0), ("image", 0.0), ("image", 1e3), ("image", 1e-6)):
        calls.clear()
        document, _ = control(run, task, dataset=dataset, final_alignment=alignment, image_from_px=gate)
        assert (document["final_alignment"], document["image_from_px"]) == (alignment, gate)
        clean = document["scenarios"]["clean"]
        njf_trace = clean["distance_to_goal"]
        # three reference steps: the first two reached, the last never (final_px 0)
        assert clean["reference_steps_done"] == 2
        at_last = sum(t["reference_step"] == 2 for t in njf_trace[:-1])  # commands sent at the last step
        assert at_last > 0
        if alignment == "points" or gate == 1e-6:
            assert calls == [] and clean["image_steps"] == 0
        else:  # once per NJF command at the last step, and for the baseline's commands there too
            assert calls.count("njf_model.control") == at_last == clean["image_steps"]
            assert "njf_model.broyden" in calls


def test_the_trackers_scales_are_the_tasks_unless_the_call_sets_them(finger_run, tmp_path: Path, monkeypatch) -> None:
    import njf_model.closed_loop as closed_loop
    from njf_model.control_eval import control

    dataset, run = finger_run
    levels_used = []
    locate = closed_loop.locate
    monkeypatch.setattr(closed_loop, "locate", lambda *a, levels=None, **k: levels_used.append(levels) or
                        locate(*a, levels=levels, **k))
    for in_task, in_call, expected in ((None, None, closed_loop.MASK_PYRAMID_LEVELS), (2, None, 2), (2, 1, 1)):
        levels_used.clear()
        task = write_task(tmp_path, name=f"levels{in_task}{in_call}", max_steps=2,
                          **({"refine_levels": in_task} if in_task else {}))
        document, _ = control(run, str(task), dataset=dataset, controllers=("njf",), refine_levels=in_call)
        assert document["refine_levels"] == expected
        assert levels_used and set(levels_used) == {expected}


def test_the_image_step_takes_over_under_its_gate_and_hands_back_over_twice_it() -> None:
    from njf_model.closed_loop import image_step_on

    readings = [3.0, 0.9, 0.5, 0.29, 0.5, 0.59, 0.61, 0.4, 0.2]
    on, states = False, []
    for rms in readings:
        on = image_step_on(on, rms, 0.3)
        states.append(on)
    assert states == [False, False, False, True, True, True, False, False, True]
    assert image_step_on(False, 50.0, 0.0)  # no gate: the image throughout


def test_advance_after_moves_on_from_a_step_held_that_many_commands(finger_run, tmp_path: Path) -> None:
    from njf_data.errors import NjfError
    from njf_model.closed_loop import Task
    from njf_model.control_eval import control

    dataset, run = finger_run
    # No error is under 0 px, so no reference step is ever reached: without advance_after the loop holds
    # the first; with 2 it sends two commands towards each of the five steps' first four, then holds the last.
    for after, skipped, last_step in ((0, 0, 0), (2, 4, 4)):
        task = str(write_task(tmp_path, name=f"hold{after}", advance_px=0.0, final_px=0.0, max_steps=10,
                              advance_after=after))
        document, _ = control(run, task, dataset=dataset, tracking="oracle", controllers=("njf",))
        clean = document["scenarios"]["clean"]
        assert document["advance_after"] == after and clean["skipped_reference_steps"] == skipped
        trace = clean["distance_to_goal"]
        assert trace[-1]["reference_step"] == last_step and clean["reference_steps_done"] == 0
        # step 1 is judged on three frames: two that send a command, and the one the loop moves on from
        assert [t["reference_step"] for t in trace].count(1) == (3 if after else 0)
        assert clean["stop_reason"] == "step_limit" and not clean["reached"]
    with pytest.raises(NjfError, match="advance_after=-1 must be a whole number"):
        Task.from_json(json.loads(write_task(tmp_path, advance_after=-1).read_text()))
    with pytest.raises(NjfError, match="advance_after=True must be a whole number"):
        Task.from_json(json.loads(write_task(tmp_path, advance_after=True).read_text()))
    # a task changed in code is checked as a task file is
    good = Task.from_json(json.loads(write_task(tmp_path).read_text()))
    with pytest.raises(NjfError, match="final_patience=2.5 must be a whole number"):
        replace(good, final_patience=2.5)
    for bad in (0, 1.5, True):
        with pytest.raises(NjfError, match=f"refine_levels={bad!r} must be a whole number of scales"):
            Task.from_json(json.loads(write_task(tmp_path, refine_levels=bad).read_text()))
    for key in ("live_check_px", "image_from_px"):
        for bad in (-1, True, "1"):
            with pytest.raises(NjfError, match=f"{key}={bad!r} must be a distance"):
                Task.from_json(json.loads(write_task(tmp_path, **{key: bad}).read_text()))
    with pytest.raises(NjfError, match="live_check_action='keep' must be one of drop, follow"):
        Task.from_json(json.loads(write_task(tmp_path, live_check_action="keep").read_text()))
    with pytest.raises(NjfError, match="final_alignment='pixels' must be one of points, image"):
        Task.from_json(json.loads(write_task(tmp_path, final_alignment="pixels").read_text()))
    with pytest.raises(NjfError, match="targets='world' must be one of 2d, 3d"):
        Task.from_json(json.loads(write_task(tmp_path, targets="world").read_text()))


def test_final_patience_stops_the_loop_once_the_last_step_stops_improving(finger_run, tmp_path: Path) -> None:
    from njf_data.errors import NjfError
    from njf_model.closed_loop import FINAL_GAIN, OracleError, Task
    from njf_model.control_eval import control

    dataset, run = finger_run
    # final_px 0 is never met, and every step but the last reads as reached at once: without
    # final_patience the loop servos on the last step to its step limit; with it, it stops there as
    # soon as its RMS has gone `patience` frames without a new low. The oracle's positions get a
    # tracker's noise, which the RMS levels out on (exact ones fall geometrically to nothing).
    patience, limit = 3, 40
    stops = {}
    for value in (0, patience):
        task = str(write_task(tmp_path, name=f"settle{value}", advance_px=1e3, final_px=0.0, max_steps=limit,
                              final_patience=value))
        document, _ = control(run, task, dataset=dataset, tracking="oracle", controllers=("njf",),
                              oracle_error=OracleError(noise_px=0.2))
        clean = document["scenarios"]["clean"]
        assert document["final_patience"] == value
        stops[value] = clean
    assert stops[0]["stop_reason"] == "step_limit" and stops[0]["steps"] == limit
    settled = stops[patience]
    assert settled["stop_reason"] == "converged" and settled["reached"] and settled["steps"] < limit
    assert settled["reference_steps_done"] == settled["reference_steps"]
    rms = [t["rms_px"] for t in settled["distance_to_goal"]]
    lowest = min(rms[:-patience])
    assert all(r >= (1 - FINAL_GAIN) * lowest for r in rms[-patience:])  # no new low in its last frames
    with pytest.raises(NjfError, match="final_patience=-2 must be a whole number"):
        Task.from_json(json.loads(write_task(tmp_path, final_patience=-2).read_text()))


def test_the_oracle_tracker_gives_the_true_positions(finger_run, tmp_path: Path) -> None:
    from njf_model.control_eval import control

    dataset, run = finger_run
    document, _ = control(run, str(write_task(tmp_path, max_steps=4)), dataset=dataset, tracking="oracle")
    assert document["tracking"] == "oracle"
    for result in (document["scenarios"]["clean"], document["baseline"]):
        assert result["tracking_error_px"] == 0.0
        assert result["final_true_rms_px"] == pytest.approx(result["final_rms_px"])
    goal = [t["goal_error_mm"] for t in document["baseline"]["distance_to_goal"]]
    assert goal[-1] < goal[0]  # Broyden on exact positions moves the finger towards the goal


def test_a_made_up_tracker_error_shrinks_what_the_oracle_reports(finger_run, tmp_path: Path) -> None:
    from njf_data.errors import NjfError
    from njf_model.closed_loop import OracleError
    from njf_model.control_eval import control

    dataset, run = finger_run
    task = str(write_task(tmp_path, max_steps=2))
    document, _ = control(run, task, dataset=dataset, tracking="oracle", controllers=("njf",),
                          oracle_error=OracleError(shrink=0.5))
    assert document["oracle_error"] == {"shrink": 0.5, "noise_px": 0.0, "seed": 0}
    for step in document["scenarios"]["clean"]["distance_to_goal"]:
        # reported = target + 0.5 (true - target): half the true distance still to go
        assert step["rms_px"] == pytest.approx(0.5 * step["true_rms_px"], rel=1e-6, abs=1e-9)
    with pytest.raises(NjfError, match="tracking='oracle'"):
        control(run, task, dataset=dataset, tracking="lk", controllers=("njf",), oracle_error=OracleError(0.5))


def test_a_loop_without_the_njf_controller_is_one_clear_error(finger_run, tmp_path: Path) -> None:
    from njf_data.errors import NjfError
    from njf_model.control_eval import control

    dataset, run = finger_run
    with pytest.raises(NjfError, match="must include 'njf'"):
        control(run, str(write_task(tmp_path, max_steps=2)), dataset=dataset, controllers=("broyden",))


def test_a_track_scale_given_by_the_caller_overrides_the_tasks(finger_run, tmp_path: Path) -> None:
    from njf_data.dataset import Dataset
    from njf_model.control_eval import control

    dataset, run = finger_run
    task = str(write_task(tmp_path, max_steps=1))  # the task tracks at 4x
    capture = Dataset.open(dataset).manifest.cameras[0]
    for given, expected in ((None, 4), (2.0, 2)):
        document, _ = control(run, task, dataset=dataset, controllers=("njf",), track_scale=given)
        width, height = document["resolution"]
        track = [expected * width, expected * height]
        assert document["track_resolution"] == track
        # filmed at the tracking resolution where that is finer than the capture's, else at the capture's
        finer = track[0] > capture.width and track[1] > capture.height
        assert document["film_resolution"] == (track if finer else [capture.width, capture.height])


def test_the_texture_scenario_changes_the_table_and_not_the_robot() -> None:
    from njf_model.closed_loop import SimWorld

    frames = {}
    for scenario in ("clean", "texture"):
        world = SimWorld("finger", "cam02", 3, 128, 96, scenario)
        frames[scenario] = world.renderer.render(world.robot.data, world.camera, depth=False, segmentation=True)
        world.close()
    difference = np.abs(frames["texture"].rgb.astype(float) - frames["clean"].rgb.astype(float)).max(-1)
    robot = frames["clean"].segmentation >= 0
    assert robot.any() and (difference[robot] <= 2).mean() > 0.95  # the robot is drawn as before
    assert (difference[~robot] > 12).mean() > 0.3  # much of what is not the robot (the table) changed


def test_the_control_camera_films_at_a_finer_tracking_resolution_than_the_capture() -> None:
    from njf_data.errors import NjfError
    from njf_model.closed_loop import SimWorld

    world = SimWorld("finger", "cam02", 3, 128, 96, film_size=(256, 192))
    fine = world.frame()
    coarse = world.renderer.render(world.robot.data, world.camera, depth=False, segmentation=True)
    robot_fine = world.renderer.render(world.robot.data, world.film_camera, depth=False,
                                       segmentation=True).segmentation >= 0
    world.close()
    assert fine.shape == (192, 256, 3) and coarse.rgb.shape == (96, 128, 3)
    # the same camera with more pixels: the robot where the capture's frame has it, and its colours
    robot = coarse.segmentation >= 0
    halved = cv2.resize(robot_fine.astype(np.float32), (128, 96), interpolation=cv2.INTER_AREA) > 0.5
    assert robot.sum() > 20 and (halved & robot).sum() / (halved | robot).sum() > 0.9
    colours = cv2.resize(fine, (128, 96), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(colours - coarse.rgb)[robot].mean() < 12
    with pytest.raises(NjfError, match="films at most"):
        SimWorld("finger", "cam02", 3, 128, 96, film_size=(4000, 3000))


def test_the_film_is_the_tracking_resolution_where_finer_than_the_capture_within_what_the_sim_renders() -> None:
    from njf_data.sim.scene import MAX_RENDER_SIZE
    from njf_model.closed_loop import film_size

    assert film_size((640, 480), (640, 480)) is None and film_size((320, 240), (640, 480)) is None
    assert film_size((1280, 960), (640, 480)) == (1280, 960)
    width, height = film_size((2560, 1920), (640, 480))  # beyond the sim: its largest of that shape
    assert width <= MAX_RENDER_SIZE[0] and height <= MAX_RENDER_SIZE[1] and abs(width / height - 4 / 3) < 0.01


def test_the_truth_is_read_at_a_resolution_the_sim_can_render() -> None:
    from njf_model.closed_loop import truth_camera
    from njf_data.sim.scene import MAX_RENDER_SIZE

    world = SimpleNamespace(camera=SimpleNamespace(scaled=lambda width, height: (width, height)))
    assert truth_camera(world, (128, 96)) == ((512, 384), 4)
    size, scale = truth_camera(world, (800, 600))  # 4x would be 3200 x 2400
    assert scale >= 1 and size[0] <= MAX_RENDER_SIZE[0] and size[1] <= MAX_RENDER_SIZE[1]


def test_an_unreachable_target_stops_at_the_step_limit_with_a_report(finger_run, tmp_path: Path, capsys) -> None:
    dataset, run = finger_run
    task = write_task(tmp_path, name="never", final_px=0.0, max_steps=3)  # no error is below 0 px
    assert njf("control", run, "--task", task, "--dataset", dataset, "--out", tmp_path / "out", "--json") == 0
    document = json.loads(capsys.readouterr().out)
    assert document["steps"] == 3
    clean = document["scenarios"]["clean"]
    assert clean["stop_reason"] == "step_limit" and clean["reached"] is False
    assert np.isfinite(clean["final_marker_error_mm"])


def test_the_loop_seed_is_taken_and_recorded(finger_run, tmp_path: Path, capsys) -> None:
    dataset, run = finger_run
    task = write_task(tmp_path, max_steps=2)
    for seed in (0, 3):
        assert njf("control", run, "--task", task, "--dataset", dataset, "--seed", str(seed),
                   "--out", tmp_path / f"out{seed}", "--json") == 0
        assert json.loads(capsys.readouterr().out)["seed"] == seed


def test_the_trackers_refinement_scales_are_taken_recorded_and_checked(finger_run, tmp_path: Path, capsys) -> None:
    from njf_data.errors import NjfError
    from njf_model.control_eval import control

    dataset, run = finger_run
    task = write_task(tmp_path, max_steps=2)
    assert njf("control", run, "--task", task, "--dataset", dataset, "--refine-levels", "3",
               "--out", tmp_path / "out", "--json") == 0
    assert json.loads(capsys.readouterr().out)["refine_levels"] == 3
    assert njf("control", run, "--task", task, "--dataset", dataset, "--refine-levels", "0") != 0
    with pytest.raises(NjfError, match="at least 1"):
        control(run, str(task), dataset=dataset, controllers=("njf",), refine_levels=0)


def test_the_command_line_sets_the_live_check_and_the_last_steps_alignment_over_the_tasks(finger_run, tmp_path: Path,
                                                                                       capsys) -> None:
    from njf_cli.control_commands import control_options
    from njf_model.closed_loop import FINAL_ALIGNMENTS, LIVE_CHECK_ACTIONS, Task

    # the command line's choices (written out to keep its import light) are the loop's
    choices = {p.name: tuple(p.type.choices) for p in control_options(lambda: None).__click_params__
               if p.name in ("final_alignment", "live_check_action")}
    assert choices == {"final_alignment": FINAL_ALIGNMENTS, "live_check_action": LIVE_CHECK_ACTIONS}
    dataset, run = finger_run
    task = write_task(tmp_path, max_steps=2)
    common = ("control", run, "--task", task, "--dataset", dataset, "--out", tmp_path / "out", "--json")
    assert njf(*common) == 0
    document = json.loads(capsys.readouterr().out)  # the task's own: no check, the points
    assert (document["live_check_px"], document["live_check_action"], document["final_alignment"]) == (0, "drop",
                                                                                                        "points")
    assert document["image_from_px"] == Task.image_from_px
    assert njf(*common, "--live-check-px", "0.5", "--live-check-action", "follow", "--final-alignment", "image",
               "--image-from-px", "0.4") == 0
    document = json.loads(capsys.readouterr().out)
    assert (document["live_check_px"], document["live_check_action"], document["final_alignment"]) == (0.5, "follow",
                                                                                                        "image")
    assert document["image_from_px"] == 0.4
    assert njf(*common, "--final-alignment", "pixels") != 0
    assert njf(*common, "--image-from-px", "-1") != 0


def test_encoding_beside_the_tracker_sends_the_same_commands_as_one_after_the_other(finger_run, tmp_path: Path,
                                                                                  capsys) -> None:
    from njf_model.control_eval import control

    import threading

    from njf_model.control import JacobianController

    dataset, run = finger_run
    task = str(write_task(tmp_path, max_steps=4))
    loops, encodes = {}, []
    original = JacobianController.encode

    def watched(self, image, u):  # where each frame was encoded, and whether autograd was off there
        encoded = original(self, image, u)
        encodes.append((threading.current_thread() is threading.main_thread(), encoded.encoding.features.requires_grad))
        return encoded

    for overlap in (True, False):
        encodes.clear()
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(JacobianController, "encode", watched)
            document, pictures = control(run, task, dataset=dataset, controllers=("njf",), overlap_encode=overlap)
        assert document["overlap_encode"] is overlap
        result = pictures["clean"]["njf"]
        assert result.steps >= 2 and result.timings_ms["encode"] > 0
        assert {main for main, _ in encodes} == {not overlap} and not any(grad for _, grad in encodes)
        # a frame taken again without a command sent (the next reference step from it) keeps its encoding
        passes = [t["step"] for t in result.trace]
        assert len(passes) > len(set(passes))  # the task advances from a frame at least once
        assert len(encodes) == (len(set(passes)) if overlap else result.steps)
        loops[overlap] = (result.final_command, [t["rms_px"] for t in result.trace])
    np.testing.assert_array_equal(loops[True][0], loops[False][0])
    assert loops[True][1] == loops[False][1]
    assert njf("control", run, "--task", task, "--dataset", dataset, "--serial-encode", "--out", tmp_path / "out",
               "--json") == 0
    assert json.loads(capsys.readouterr().out)["overlap_encode"] is False


def test_an_unknown_task_is_one_clear_error(finger_run, capsys) -> None:
    dataset, run = finger_run
    assert njf("control", run, "--task", "juggle", "--dataset", dataset) == 1
    assert "no task 'juggle'" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["control", "eval-control"])
def test_the_command_line_defaults_are_the_controllers(command) -> None:
    # The CLI spells its defaults out (it imports torch only when it runs); they must not drift
    # from ControlParams, which the Python API and the demo use.
    import click
    from njf_cli.main import cli

    from njf_model.closed_loop import OVERLAP_ENCODE

    defaults = {p.name: p.default for p in cli.commands[command].params}
    params = ControlParams()
    for name in ("damping", "max_step", "min_points", "robust_px", "correction"):
        assert defaults[name] == getattr(params, name), name
    assert defaults["always_correct"] == (not params.gate_correction)
    # no default of its own: the task's refine_levels decides, else MASK_PYRAMID_LEVELS (tested above)
    assert defaults["refine_levels"] in (None, getattr(click.core, "UNSET", None))
    assert defaults["overlap_encode"] == OVERLAP_ENCODE
