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


def test_a_match_the_fit_moves_too_far_is_not_refined(monkeypatch):
    left, right, truth = _pair(slope=0.45)
    u, v, true_d = _samples(truth)
    start = true_d + 2.5  # a different match, not a sub-pixel error
    monkeypatch.setattr(slant, "MAX_MOVE", np.inf)  # ungated, many fits run off towards the truth
    ungated, _ = refine_slanted(left, right, u, v, start, 9, compiled=False)
    assert np.mean(np.abs(ungated - start) >= 1.0) > 0.2
    monkeypatch.undo()
    for compiled in (True, False):
        refined, mask = refine_slanted(left, right, u, v, start, 9, compiled=compiled)
        assert np.all(np.abs(refined - start) < slant.MAX_MOVE)  # the gate: kept as matched instead
        assert np.array_equal(refined[~mask], start[~mask])


@pytest.mark.parametrize("compiled", [True, False])
def test_flat_windows_and_no_points(compiled):
    flat = np.full((60, 80), 90, np.uint8)
    u, v = np.array([40, 41]), np.array([30, 31])
    refined, mask = refine_slanted(flat, flat, u, v, np.array([5.0, 6.0]), 9, compiled=compiled)
    assert not mask.any() and np.array_equal(refined, [5.0, 6.0])  # nothing to fit: no NaN, no change
    refined, mask = refine_slanted(flat, flat, u[:0], v[:0], np.zeros(0), 9, compiled=compiled)
    assert refined.shape == (0,) and mask.shape == (0,)
    left, right, truth = _pair(slope=0.45)
    refined, mask = refine_slanted(left, right, np.array([100, 101]), np.array([50, 50]),
                                   np.array([np.nan, np.inf]), 9, compiled=compiled)
    assert not mask.any() and np.isnan(refined[0]) and np.isinf(refined[1])  # not fitted, left as given


def test_bad_input_is_refused():
    left, right, _ = _pair(slope=0.45)
    u, v, d = np.array([100]), np.array([50]), np.array([40.0])
    with pytest.raises(ValueError, match="one shape"):
        refine_slanted(left, right[:60], u, v, d, 9)
    with pytest.raises(ValueError, match="block_size must be an odd int"):
        refine_slanted(left, right, u, v, d, 8)
    with pytest.raises(ValueError, match="one length"):
        refine_slanted(left, right, u, np.array([50, 51]), d, 9)
    with pytest.raises(ValueError, match="integer pixels of the 200x120 image"):
        refine_slanted(left, right, np.array([200]), v, d, 9)
    with pytest.raises(ValueError, match="integer pixels"):
        refine_slanted(left, right, np.array([100.5]), v, d, 9)


@pytest.mark.parametrize("block_size", [5, 9, 11])
def test_the_compiled_fit_is_the_numpy_reference(block_size):
    lib, status = slant.slant_library()
    if lib is None:
        pytest.skip(f"the compiled fit is not available here: {status}")
    rng = np.random.default_rng(5)
    for slope, offset in ((0.45, 0.4), (0.0, 0.05), (0.3, 1.2), (-0.5, -0.3)):
        left, right, truth = _pair(slope=slope)
        left[90:, :] = 120  # a flat band: windows without gradient (failed fits)
        u, v, true_d = _samples(truth)
        # windows over every border, and windows whose row segment ends at the image's last
        # column or one short of it (the C loop's fast path and its clamped path)
        extra_u, extra_v = [0, 199, 3, 199, 198, 150, 150], [0, 119, 60, 40, 40, 100, 110]
        u, v = np.concatenate([u, extra_u]), np.concatenate([v, extra_v])
        extra_d = [2.0, 0.5, 40.0, 4.0, 4.0, 40.0, 40.0]
        start = np.concatenate([true_d + offset + rng.normal(0, 0.1, len(true_d)), extra_d])
        compiled, c_mask = refine_slanted(left, right, u, v, start, block_size)
        reference, n_mask = refine_slanted(left, right, u, v, start, block_size, compiled=False)
        assert np.array_equal(c_mask, n_mask)
        assert np.max(np.abs(compiled - reference)) < 1e-9
