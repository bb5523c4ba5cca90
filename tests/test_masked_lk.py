"""The weighted-template Lucas-Kanade: a thin moving bar over a static textured background."""

from __future__ import annotations

import cv2
import numpy as np

from njf_data.motion.masked_lk import refine, refine_pyramid, residuals, template_pyramid, weighted_templates

SHIFT = np.array([0.6, -0.35])  # the bar's true motion, pixels


def texture(seed: int, shape=(96, 128), blur: float = 1.5) -> np.ndarray:
    noise = np.random.default_rng(seed).uniform(0, 255, shape).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), blur)


def bar_scene(shift, left: int = 58, width: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(gray, bar mask): a textured bar (columns ``left`` to ``left + width``), moved by ``shift``, over a
    background that stays."""
    bar, mask = texture(1), np.zeros((96, 128), np.float32)
    mask[20:76, left:left + width] = 1.0
    move = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    moved_bar = cv2.warpAffine(bar * mask, move, (128, 96), flags=cv2.INTER_CUBIC)
    moved_mask = cv2.warpAffine(mask, move, (128, 96), flags=cv2.INTER_LINEAR)
    return texture(2) * (1 - moved_mask) + moved_bar, moved_mask


def test_weighting_by_the_robot_mask_recovers_the_motion_the_plain_window_falls_short_of() -> None:
    reference, mask = bar_scene((0.0, 0.0))
    live, _ = bar_scene(SHIFT)
    points = np.array([[x, y] for x in (59.0, 60.0, 67.0, 68.0) for y in (30.0, 40.0, 50.0, 60.0)])
    # the premise: a plain window half on the background reports part of the bar's motion
    plain, status, _ = cv2.calcOpticalFlowPyrLK(reference.astype(np.uint8), live.astype(np.uint8),
                                                points.astype(np.float32).reshape(-1, 1, 2), None,
                                                winSize=(13, 13), maxLevel=1)
    assert status.all()
    plain_share = (plain.reshape(-1, 2) - points) @ SHIFT / (SHIFT @ SHIFT)
    assert np.median(plain_share) < 0.85
    # weights on the bar's inside, as the loop weights by 2 opacity - 1: within 2 px of its edge a pixel
    # and its gradient mix bar and background as the bar moves
    inside = cv2.erode(mask, np.ones((5, 5), np.uint8))
    templates = weighted_templates(reference, inside, points, radius=6)
    assert templates.usable.all()
    found, converged = refine(templates, live, plain.reshape(-1, 2))
    assert converged.all()
    np.testing.assert_allclose(found - points, np.tile(SHIFT, (len(points), 1)), atol=0.05)


def test_a_window_off_the_mask_is_not_refined_and_keeps_its_start() -> None:
    reference, mask = bar_scene((0.0, 0.0))
    live, _ = bar_scene(SHIFT)
    points = np.array([[64.0, 40.0], [20.0, 40.0]])  # on the bar; on the background only
    templates = weighted_templates(reference, cv2.erode(mask, np.ones((5, 5), np.uint8)), points, radius=6)
    np.testing.assert_array_equal(templates.usable, [True, False])
    start = points + 0.2
    found, converged = refine(templates, live, start)
    np.testing.assert_array_equal(converged, [True, False])
    np.testing.assert_array_equal(found[1], start[1])
    np.testing.assert_allclose(found[0] - points[0], SHIFT, atol=0.05)
    # a subset of the windows: rows index the templates, starts follow the rows
    only, _ = refine(templates, live, start[:1], rows=np.array([0]))
    np.testing.assert_allclose(only, found[:1])


def test_the_residual_is_least_where_the_robot_pixels_match() -> None:
    reference, mask = bar_scene((0.0, 0.0))
    live, _ = bar_scene(SHIFT)
    points = np.array([[62.0, 40.0], [64.0, 50.0], [20.0, 40.0]])  # on the bar; on the background only
    templates = weighted_templates(reference, cv2.erode(mask, np.ones((5, 5), np.uint8)), points, radius=6)
    at_truth = residuals(templates, live, points + SHIFT)
    # where the bar truly is its pixels match; where it was the background shows through instead
    assert np.all(at_truth[:2] < 0.2 * residuals(templates, live, points + SHIFT + [3.0, 0.0])[:2])
    assert np.all(at_truth[:2] < 0.5 * residuals(templates, live, points)[:2])
    assert np.isinf(at_truth[2])  # no robot pixel in the window: no match to judge
    np.testing.assert_allclose(residuals(templates, live, points[:1] + SHIFT, rows=np.array([0])), at_truth[:1])


def test_coarse_to_fine_finds_a_motion_beyond_the_window_that_one_level_cannot() -> None:
    far = np.array([7.3, -4.6])  # more than the 6-pixel half-width of a window
    reference, mask = bar_scene((0.0, 0.0), left=50, width=24)
    live, _ = bar_scene(far, left=50, width=24)
    points = np.array([[x, y] for x in (58.0, 62.0, 66.0) for y in (34.0, 46.0, 58.0)])
    inside = cv2.erode(mask, np.ones((5, 5), np.uint8))
    one_level, _ = refine(weighted_templates(reference, inside, points, radius=6), live, points)
    assert np.all(np.linalg.norm(one_level - (points + far), axis=1) > 1.0)
    pyramid = template_pyramid(reference, inside, points, levels=3, radius=6)
    assert len(pyramid) == 3 and pyramid[2].centres[0] @ [1, 0] == points[0, 0] / 4
    found, converged = refine_pyramid(pyramid, live, points)
    assert converged.all()
    np.testing.assert_allclose(found - points, np.tile(far, (len(points), 1)), atol=0.05)
    # one level of the pyramid is the plain refinement
    single = template_pyramid(reference, inside, points, levels=1, radius=6)
    start = points + far - 0.4
    np.testing.assert_allclose(refine_pyramid(single, live, start)[0],
                               refine(weighted_templates(reference, inside, points, radius=6), live, start)[0])
