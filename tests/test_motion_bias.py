"""The leader-motion measurement of odometry's relative-attitude bias, on synthetic truth."""

import numpy as np
import pytest

from flexrig_env.perception.bundle import rotation_matrix, rotation_vector
from flexrig_env.perception.motion_bias import estimate_bias, triangulate_known_baseline

F = 580.0  # px: the env's focal length, for the noise and the robust scale


def _scene(seed=0, motion=(0.25, 0.05, 0.7), noise_px=0.3):
    """Cube-like points 4-9 m ahead of the left camera, a right camera 1 m to its right whose
    odometry carries a 0.5 degree bias, and the left camera's next view after ``motion`` (m)."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-3, 3, 400), rng.uniform(-2, 1, 400), rng.uniform(4, 9, 400)])
    b_left = np.array([-1.0, 0.0, 0.0])  # c_left - c_right: the right camera sits at +x
    R_true = rotation_matrix(np.radians([0.2, -1.0, 0.3]))
    bias = np.radians(0.5) * np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    R_odometry = rotation_matrix(bias).T @ R_true  # the truth is bias R_odometry
    R_rel = rotation_matrix(np.radians([0.5, 2.0, -0.3]))
    t_rel = -R_rel @ np.asarray(motion)

    def project(R, t):
        h = X @ R.T + t
        return h[:, :2] / h[:, 2:3] + rng.normal(0, noise_px / F, (len(X), 2))

    return project(np.eye(3), np.zeros(3)), project(R_true, R_true @ b_left), project(R_rel, t_rel), \
        R_rel, t_rel, R_odometry, b_left, bias, X


def test_triangulation_with_a_known_baseline_recovers_the_points():
    x1, x2, _, _, _, R_odometry, b_left, bias, X = _scene(noise_px=0.0)
    R_true = rotation_matrix(bias) @ R_odometry
    np.testing.assert_allclose(triangulate_known_baseline(R_true, b_left, x1, x2), X, atol=1e-9)


def test_the_next_view_measures_the_bias():
    x1, x2, seen, R_rel, t_rel, R_odometry, b_left, bias, _ = _scene()
    m = estimate_bias(x1, x2, seen, R_rel, t_rel, R_odometry, b_left, np.zeros(3), F)
    assert m.ok, m.reason
    error_deg = np.degrees(rotation_vector(rotation_matrix(m.bias) @ rotation_matrix(bias).T))
    # Of a 0.5 degree bias, from 0.3 px of noise: a few thousandths of a degree about the camera's
    # x and y axes (y, the vertical, is the one that scales the pair's depths), about 0.01 about
    # the optical axis; the errors within three of the reported standard deviations.
    assert np.all(m.sigma_deg < [0.006, 0.006, 0.015])
    assert np.all(np.abs(error_deg) < 3 * m.sigma_deg)
    assert m.rms_px == pytest.approx(0.3 * np.sqrt(2), rel=0.3)
    # Odometry alone (no correction) reprojects worse than the measured bias does.
    worse = estimate_bias(x1, x2, seen, R_rel, t_rel, R_odometry, b_left, np.zeros(3), F, iterations=0)
    assert worse.rms_px > 2 * m.rms_px


def test_a_leader_that_did_not_move_measures_nothing():
    x1, x2, seen, R_rel, t_rel, R_odometry, b_left, _, _ = _scene(motion=(0.0, 0.0, 0.0))
    m = estimate_bias(x1, x2, seen, R_rel, t_rel, R_odometry, b_left, np.zeros(3), F)
    assert not m.ok and ("parallax" in m.reason or "singular" in m.reason)


def test_trimming_leaves_out_the_outliers_that_pull_a_huber_estimate():
    # One track in eight lost onto a neighbouring texture 2-6 px to the right: under Huber weights
    # each still pulls with a constant force and the bias comes out off; trimmed at 2.5 times the
    # median error they are left out and the estimate is back within its noise.
    x1, x2, seen, R_rel, t_rel, R_odometry, b_left, bias, _ = _scene(seed=3)
    rng = np.random.default_rng(7)
    lost = rng.random(len(seen)) < 0.125
    seen = seen.copy()
    seen[lost, 0] += rng.uniform(2, 6, lost.sum()) / F

    def error_deg(m):
        return np.abs(np.degrees(rotation_vector(rotation_matrix(m.bias) @ rotation_matrix(bias).T)))

    huber = estimate_bias(x1, x2, seen, R_rel, t_rel, R_odometry, b_left, np.zeros(3), F)
    trimmed = estimate_bias(x1, x2, seen, R_rel, t_rel, R_odometry, b_left, np.zeros(3), F, trim=2.5)
    assert huber.ok and trimmed.ok
    assert trimmed.points < len(x1) - 0.9 * lost.sum()  # the lost tracks (and a few good ones) left out
    # About the vertical axis, the one that scales the pair's depths: 0.022 degrees off, then 0.006.
    assert error_deg(trimmed)[1] < 0.5 * error_deg(huber)[1]
    assert np.all(error_deg(trimmed) < 3 * trimmed.sigma_deg)
    clean = estimate_bias(*_scene(seed=3)[:7], np.zeros(3), F, trim=2.5)  # no outliers: trimming costs little
    assert np.all(error_deg(clean) < 3 * clean.sigma_deg)
