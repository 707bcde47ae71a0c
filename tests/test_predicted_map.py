"""The predicted map (perception="predicted"'s model): its cells against the ground-truth evaluation's,
its errors against the closed-form stereo model, and the env-side task."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
from scipy.special import erf

import flexrig_env
from flexrig_env.assets.world import world_geometry
from flexrig_env.envs.predicted_task import PREDICTED_TERMS, PredictedTask, formation_gate
from flexrig_env.params import CameraParams
from flexrig_env.perception.camera import CameraModel, CameraPose
from flexrig_env.perception.evaluation import stereo_seen_cells
from flexrig_env.perception.predicted import (
    CALIBRATED,
    ERROR_BINS,
    LEVELS,
    REFERENCE_PARALLAX,
    PredictedMap,
    dense_window,
    mixture_median,
    rotation_sigma,
    stereo_error,
)

# OpenCV camera axes looking along world +x: x right = -y, y down = -z, z forward = +x.
LOOK_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@pytest.fixture(scope="module")
def env():
    e = flexrig_env.parallel_env(scenario="paper_in_formation", perception=None)
    e.reset(seed=0)
    yield e
    e.close()


def _fly_poses(env, n=60):
    """Camera poses along a path in front of the cubes (the drones are moved, not flown)."""
    poses = []
    for k in range(n):
        x, y = 1.0 + 0.08 * k, 0.6 * math.sin(0.2 * k)
        left = CameraPose(LOOK_X.copy(), np.array([x, y, 2.0]))
        right = CameraPose(LOOK_X.copy(), np.array([x, y - 1.2, 2.0]))
        poses.append((left, right))
    return poses


def test_covered_cells_are_cells_both_cameras_see(env):
    pm = PredictedMap(env.model, env.sim.camera_model, env.world)
    pairs = []
    for left, right in _fly_poses(env):
        if pm.tick(env.data, left, right) is not None:
            pairs.append((left, right))
    assert len(pairs) >= 3 and pm.keyframes == len(pairs)
    cam = env.scenario.camera
    stereo = stereo_seen_cells(env.model, env.data, pm.cells, pairs, env.intrinsics, cam.width, cam.height)
    assert np.array_equal(pm.seen, stereo)  # the same cells as the evaluation's denominator
    assert pm.covered.any() and not (pm.covered & ~stereo).any()
    assert np.all(pm.uncovered[~stereo] == 1.0) and np.all(pm.empty[~stereo] == 1.0)
    assert 0.0 < pm.completeness() <= 1.0


def _wall_model(wall_x=6.0):
    xml = f"""<mujoco><worldbody>
      <geom name="floor" type="plane" size="30 30 0.1" pos="0 0 -10" group="0"/>
      <geom name="cube0_0" type="box" size="0.5 4 3" pos="{wall_x + 0.5} 0 0" group="0"/>
    </worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def test_synthetic_pair_agrees_with_closed_form():
    model = _wall_model()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    camera = CameraModel(CameraParams())
    world = world_geometry(model)
    params = dataclasses.replace(CALIBRATED, min_shared_cells=1)
    pm = PredictedMap(model, camera, world, params=params)
    b = 1.0
    left, right = CameraPose(LOOK_X.copy(), np.zeros(3)), CameraPose(LOOK_X.copy(), np.array([0.0, -b, 0.0]))
    obs = pm.observe(data, left, right)
    on_wall = np.abs(pm.cells[obs.cells, 0] - 6.0) < 1e-9
    assert on_wall.all() and len(obs.cells) > 100  # the wall's face, nothing behind it
    c = pm.cells[obs.cells]
    f = camera.K[0, 0]
    # Face on, the baseline across the rays: sigma = sqrt(floor^2 + (z^2 dphi / (f b) f)^2) at the axis,
    # and in general the law of sines: r_right dphi / sin(parallax), times cos(incidence).
    r_l, r_r = np.linalg.norm(c, axis=1), np.linalg.norm(c - right.position, axis=1)
    parallax = np.arccos(np.einsum("ij,ij->i", c, c - right.position) / (r_l * r_r))
    # the pair's rotation uncertainty at its median parallax over the cells in both images, occlusion
    # aside (the wall's face at 6 m and its back at 7 m here)
    assert b / 7.5 < obs.viewpoint < b / 6.0
    rotation = params.rotation_sigma_deg * (obs.viewpoint / REFERENCE_PARALLAX) ** params.rotation_parallax_power
    assert rotation_sigma(obs.viewpoint, params) == pytest.approx(rotation)
    dphi = math.sqrt(2 * (params.pixel_sigma / f) ** 2 + math.radians(rotation) ** 2)
    expected = np.hypot(params.floor_sigma, r_r * dphi / np.sin(parallax) * (6.0 / r_l))
    np.testing.assert_allclose(obs.sigma, expected, rtol=1e-9)
    axis = np.argmin(np.linalg.norm(c[:, 1:] - [-b / 2, 0.0], axis=1))  # the cell between the two rays
    textbook = math.hypot(params.floor_sigma, 6.0 ** 2 * dphi / b)
    assert obs.sigma[axis] == pytest.approx(textbook, rel=0.01)
    np.testing.assert_allclose(obs.p_within, (1 - params.outlier_fraction) * erf(0.05 / (math.sqrt(2) * expected)))
    np.testing.assert_allclose(stereo_error(6.0, 6.0, b / 6.0, 1.0, f, params, rotation),
                               math.hypot(params.floor_sigma, 6.0 * dphi / math.sin(b / 6.0)))
    # one keyframe: block matching fills the texture quantiles below its chance, a feature any
    pm.integrate(obs)
    hit = obs.p_dense[:, None] > LEVELS[None, :]
    good = 1 - (1 - hit * obs.p_within[:, None]) * (1 - (obs.p_feature * obs.p_within)[:, None])
    assert pm.completeness() == pytest.approx(float(good.mean()))
    assert np.all(obs.p_dense > 0.5)  # 6 m face on over 1 m: inside the block matcher's window


def test_a_wall_beyond_the_window_gets_features_only():
    model = _wall_model(wall_x=10.0)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    pm = PredictedMap(model, CameraModel(CameraParams()), world_geometry(model))
    left, right = CameraPose(LOOK_X.copy(), np.zeros(3)), CameraPose(LOOK_X.copy(), np.array([0.0, -1.0, 0.0]))
    obs = pm.observe(data, left, right)
    assert len(obs.cells) > 100 and np.all(obs.p_dense == 0.0) and np.all(obs.p_feature > 0.0)
    near = pm.observe(data, left, CameraPose(LOOK_X.copy(), np.array([0.0, -3.0, 0.0])))
    assert np.median(near.sigma) < np.median(obs.sigma)  # a longer baseline, a smaller error


def test_error_grows_with_range_and_falls_with_baseline():
    f = 579.4
    near = stereo_error(4.0, 4.0, 1.0 / 4.0, 1.0, f)
    far = stereo_error(8.0, 8.0, 1.0 / 8.0, 1.0, f)
    wide = stereo_error(8.0, 8.0, 2.0 / 8.0, 1.0, f)
    assert near < wide < far
    assert stereo_error(8.0, 8.0, 1.0 / 8.0, 0.3, f) < far  # grazing: less error normal to the surface


def test_dense_window_follows_the_disparity_search():
    f = 579.4
    assert dense_window(f, 1.0, 5.0) == pytest.approx((3.0, 8.0))
    lo, hi = dense_window(f, 4.0, 5.0)  # fb = 2318 px: the 256-disparity search starts at 193
    assert lo == pytest.approx(f * 4.0 / (193 + 256 - 1.5)) and hi == 8.0
    assert dense_window(f, 1.0, 2.5)[0] == pytest.approx(2.25)  # nearer features widen it
    # ... until the 256-disparity search cuts it: lo = 48, so the nearest is f / (48 + 256 - 1.5)
    assert dense_window(f, 1.0, 1.0)[0] == pytest.approx(f / (48 + 256 - 1.5))


def test_mixture_median():
    w = np.zeros(len(ERROR_BINS))
    w[30] = 1.0
    params = dataclasses.replace(CALIBRATED, outlier_fraction=0.0)
    assert mixture_median(w, params) == pytest.approx(0.6745 * ERROR_BINS[30], rel=1e-3)
    assert mixture_median(np.zeros(len(ERROR_BINS))) is None


def test_replay_is_deterministic(env):
    runs = []
    for _ in range(2):
        pm = PredictedMap(env.model, env.sim.camera_model, env.world)
        for left, right in _fly_poses(env, 30):
            pm.tick(env.data, left, right)
        runs.append((pm.uncovered.copy(), pm.error_weights.copy(), pm.keyframes))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2]


def test_task_terms_info_and_summary(env):
    task = PredictedTask(env.sim)
    task.camera_tick(env.sim, False)
    assert task.terms == dict.fromkeys(PREDICTED_TERMS, 0.0)
    assert task.info["last_reason"] == "waiting for formation" and task.info["predicted_completeness"] is None
    assert formation_gate(env.sim, env.formation.offset(env.sim.time))  # the built-in starts in formation
    task.camera_tick(env.sim, True)  # the first gated tick is a keyframe
    assert task.info["keyframe"] and task.info["predicted_cells_seen"] > 0
    assert 0.0 < task.terms["predicted_coverage"] <= 1.0 and 0.0 < task.terms["predicted_error"] <= 1.0
    assert 0.0 < task.info["predicted_completeness"] <= 1.0 and task.info["predicted_median_error"] > 0
    assert task.info["predicted_cells_covered"] <= task.info["predicted_cells_seen"]
    task.camera_tick(env.sim, True)  # nothing moved: no new keyframe
    assert not task.info["keyframe"] and task.terms["predicted_coverage"] == 0.0
    s = task.summary()
    assert s["cells_stereo_seen"] == task.info["predicted_cells_seen"] and s["keyframes"] == 1
    task.reset()
    assert task.info["predicted_cells_seen"] == 0 and task.map.keyframes == 0
