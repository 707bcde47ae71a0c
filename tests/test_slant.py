"""The slanted-window refinement of block-matched disparities (perception/slant.py)."""

import cv2
import pytest
import numpy as np

from flexrig_env.perception import slant
from flexrig_env.perception.slant import refine_slanted


def _pair(slope: float, d0: float = 40.0, shape=(120, 200)):
    """A textured left image and the right image of a plane whose disparity is ``d0 + slope (v - 60)``."""
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), 1.5)
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    truth = d0 + slope * (v - 60.0)
    right = cv2.remap(texture, u + truth, v, cv2.INTER_CUBIC)  # right(x, v) = left(x + d(v), v)
    return texture, right, truth


def _samples(truth):
    v, u = np.mgrid[30:90:3, 60:190:3]  # the right image holds every window (u - d >= 14)
    return u.ravel(), v.ravel(), truth[v, u].ravel().astype(np.float64)


def test_a_slanted_plane_is_refined_to_its_disparity():
    left, right, truth = _pair(slope=0.45)  # the floor's slope on the paper's flight
    u, v, true_d = _samples(truth)
    start = true_d + 0.4  # a square window's match, 0.4 px off
    refined, mask = refine_slanted(left, right, u, v, start, 9)
    assert mask.mean() > 0.9
    assert np.median(np.abs(refined - true_d)) < 0.05  # from 0.4 px
    assert np.all(refined[~mask] == start[~mask])  # what is not refined stays as matched


def test_a_plane_facing_the_camera_keeps_the_block_matchers_disparity():
    left, right, truth = _pair(slope=0.0)
    u, v, true_d = _samples(truth)
    start = true_d + 0.05
    refined, mask = refine_slanted(left, right, u, v, start, 9)
    assert mask.mean() < 0.05  # no slope found: the matcher's sub-pixel disparity stays
    assert np.array_equal(refined[~mask], start[~mask])


def test_a_match_the_fit_moves_too_far_is_not_refined():
    left, right, truth = _pair(slope=0.45)
    u, v, true_d = _samples(truth)
    start = true_d + 2.5  # a different match, not a sub-pixel error
    refined, mask = refine_slanted(left, right, u, v, start, 9)
    moved = np.abs(refined - start)
    assert np.all(moved[mask] < slant.MAX_MOVE) and np.array_equal(refined[~mask], start[~mask])
    assert np.median(np.abs(refined - true_d)) > 1.0  # not pulled onto a match 2.5 px away


def test_flat_windows_and_no_points():
    flat = np.full((60, 80), 90, np.uint8)
    u, v = np.array([40, 41]), np.array([30, 31])
    refined, mask = refine_slanted(flat, flat, u, v, np.array([5.0, 6.0]), 9)
    assert not mask.any() and np.array_equal(refined, [5.0, 6.0])  # nothing to fit: no NaN, no change
    refined, mask = refine_slanted(flat, flat, u[:0], v[:0], np.zeros(0), 9)
    assert refined.shape == (0,) and mask.shape == (0,)


def test_the_compiled_fit_is_the_numpy_reference():
    lib, status = slant.slant_library()
    if lib is None:
        pytest.skip(f"the compiled fit is not available here: {status}")
    rng = np.random.default_rng(5)
    for slope, offset in ((0.45, 0.4), (0.0, 0.05), (0.3, 1.2), (-0.5, -0.3)):
        left, right, truth = _pair(slope=slope)
        u, v, true_d = _samples(truth)
        u, v = np.concatenate([u, [0, 199, 3]]), np.concatenate([v, [0, 119, 60]])  # windows over the border
        start = np.concatenate([true_d + offset + rng.normal(0, 0.1, len(true_d)), [2.0, 80.0, 40.0]])
        compiled, c_mask = refine_slanted(left, right, u, v, start, 9)
        reference, n_mask = refine_slanted(left, right, u, v, start, 9, compiled=False)
        assert np.array_equal(c_mask, n_mask)
        assert np.max(np.abs(compiled - reference)) < 1e-9
