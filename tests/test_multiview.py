"""Multi-view triangulation (flexrig_env.perception.multiview) on synthetic views of a line rig."""

import numpy as np
import pytest

from flexrig_env.perception.multiview import triangulate_views

CENTRES = (0.0, 0.5, 2.0)  # the 3-drone line rig of the multi-drone issue: baselines 0.5 and 1.5 m


def _rig(centres=CENTRES):
    """Cameras looking along +z, their centres on the world x axis: P = [I | -c]."""
    return [np.hstack([np.eye(3), -np.array([[c], [0.0], [0.0]])]) for c in centres]


def _views(P, X, sigma, seed=0):
    rng = np.random.default_rng(seed)
    h = np.einsum("vij,nj->vni", np.asarray(P)[:, :, :3], X) + np.asarray(P)[:, None, :, 3]
    return h[..., :2] / h[..., 2:3] + rng.normal(0.0, sigma, (len(P), len(X), 2))


def _points(n, seed=1):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-2, 4, n), rng.uniform(-1, 1, n), rng.uniform(8, 10, n)])


def test_noise_free_views_give_the_points_back():
    X = _points(200)
    P = _rig()
    x = _views(P, X, 0.0)
    for iterations in (0, 5):
        out = triangulate_views(P, x, iterations=iterations)
        assert out.valid.all()
        np.testing.assert_allclose(out.points, X, atol=1e-9)
        assert np.nanmax(out.rms) < 1e-12


def test_three_views_beat_the_best_pair_by_the_geometry_of_the_baselines():
    """With 0.5 px of noise (f = 400 px), the depth error of points at 8-10 m: all three views
    against the best pair (the 2 m one). For collinear cameras the inverse depth is the slope of
    image x against the camera centre, so its variance is sigma^2 / sum (c - mean c)^2: the third
    camera lowers the depth error by sqrt(2 / 2.1667) = 0.961 (better than the best pair, by what the
    geometry allows, not by accident of the noise)."""
    X = _points(20000)
    P = _rig()
    x = _views(P, X, 0.5 / 400.0)
    pairs = {}
    for a, b in ((0, 1), (1, 2), (0, 2)):
        out = triangulate_views([P[a], P[b]], x[[a, b]])
        assert out.valid.all()
        pairs[(a, b)] = np.sqrt(np.mean((out.points[:, 2] - X[:, 2]) ** 2))
    best = min(pairs.values())
    assert best == pairs[(0, 2)]
    three = triangulate_views(P, x)
    assert three.valid.all()
    rms_three = np.sqrt(np.mean((three.points[:, 2] - X[:, 2]) ** 2))
    spread = lambda c: float(np.sum((np.asarray(c) - np.mean(c)) ** 2))  # noqa: E731
    expected = np.sqrt(spread((0.0, 2.0)) / spread(CENTRES))
    assert rms_three < best
    assert rms_three / best == pytest.approx(expected, abs=0.015)
    # the short pair alone is far worse: the long baseline is what fixes the depth
    assert pairs[(0, 1)] > 3 * best


def test_refinement_lowers_the_reprojection_error_of_the_linear_solution():
    X = _points(2000)
    P = _rig()
    x = _views(P, X, 2.0 / 400.0, seed=3)
    linear = triangulate_views(P, x, iterations=0)
    refined = triangulate_views(P, x, iterations=10)
    assert np.all(refined.rms <= linear.rms + 1e-15)
    assert np.mean(refined.rms) < np.mean(linear.rms)


def test_a_point_seen_by_two_of_three_views_is_the_two_view_point():
    X = _points(50)
    P = _rig()
    x = _views(P, X, 1e-3, seed=4)
    seen = np.ones((3, 50), dtype=bool)
    seen[1, :25] = False
    x[1, :25] = 1e6  # what an unseen view holds must not matter
    out = triangulate_views(P, x, seen)
    pair = triangulate_views([P[0], P[2]], x[[0, 2], :25])
    np.testing.assert_allclose(out.points[:25], pair.points, atol=1e-12)
    np.testing.assert_array_equal(out.views, [2] * 25 + [3] * 25)


def test_failures_come_back_with_their_reason():
    P = _rig()
    X = np.array([[0.5, 0.0, 9.0], [0.5, 0.0, 9.0], [0.5, 0.2, -6.0]])
    x = _views(P, X, 0.0)
    seen = np.ones((3, 3), dtype=bool)
    seen[1:, 0] = False  # point 0: one view only
    out = triangulate_views(P, x, seen)
    assert "seen by 1 view" in out.reasons[0]
    assert out.reasons[1] is None
    assert out.reasons[2] == "behind a camera that sees it"
    assert np.isnan(out.points[[0, 2]]).all() and np.isfinite(out.points[1]).all()
    np.testing.assert_array_equal(out.valid, [False, True, False])


@pytest.mark.parametrize("kwargs, message", [
    ({"projections": [np.eye(3)]}, "3x4"),
    ({"observations": np.zeros((2, 4, 2))}, "observations must have shape"),
    ({"seen": np.ones((3, 5), dtype=bool)}, "seen must have shape"),
    ({"observations": np.full((3, 4, 2), np.nan)}, "NaN"),
    ({"iterations": -1}, "iterations"),
])
def test_bad_input_is_named(kwargs, message):
    args = {"projections": _rig(), "observations": np.zeros((3, 4, 2)), "seen": None, "iterations": 3}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        triangulate_views(**args)
