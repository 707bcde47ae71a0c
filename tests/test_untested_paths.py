"""Paths that had no test (issue 15, section 6): non-default rates through the kernel's reference
table, unpickling where no compiler exists, odometry noise on the SfM scale, ICP in the map."""

import pickle

import mujoco
import numpy as np
import pytest

import flexrig_env
from flexrig_env import native
from flexrig_env.controllers import ReferenceController
from flexrig_env.envs import kernel as kernel_module
from flexrig_env.perception.pipeline import SfMPipeline


def _lockstep(c_env, py_env, steps, seed=4):
    """Fly the Python env with the reference controller; put the compiled env on each of its states
    and compare everything both compute (the reference table must follow the clock at this rate)."""
    pol = ReferenceController(py_env, "leader"), ReferenceController(py_env, "follower")
    obs, infos = py_env.reset(seed=seed)
    c_env.reset(seed=seed)
    for _ in range(steps):
        acts = {a: p.act(obs[a], infos[a]) for a, p in zip(py_env.agents, pol)}
        obs, _, _, _, infos = py_env.step(acts)
        c_env.data.qpos[:], c_env.data.qvel[:], c_env.data.time = py_env.data.qpos, py_env.data.qvel, py_env.data.time
        mujoco.mj_forward(c_env.model, c_env.data)
        (oc, ic, fc), (op, ip, fp) = c_env._compute(), py_env._compute()
        assert fc == fp
        np.testing.assert_allclose(oc, op, rtol=3e-7, atol=1e-7)
        np.testing.assert_allclose(ic, ip, rtol=1e-12, atol=1e-12)
    return infos


@pytest.mark.slow
@pytest.mark.parametrize("control_rate, physics_dt", [(20.0, 0.01), (200.0, 0.0025), (40.0, 0.005)])
def test_non_default_rates_through_the_reference_table(control_rate, physics_dt):
    kw = dict(scenario=flexrig_env.builtin_scenario("paper_in_formation").replace(baseline_schedule=((0.6, 1.5),)),
              perception=None, control_rate=control_rate, physics_dt=physics_dt)
    c_env, py_env = (flexrig_env.parallel_env(step_kernel=k, **kw) for k in ("c", "python"))
    assert c_env.substeps == round(1 / control_rate / physics_dt)
    infos = _lockstep(c_env, py_env, int(1.5 * control_rate))
    assert infos["follower"]["baseline_reference"] == 1.5 and infos["leader"]["time"] == pytest.approx(1.5)
    table = c_env._reference_table
    assert table.fills >= 1 and table.physics_dt == physics_dt and table.substeps == c_env.substeps


def test_unpickling_where_no_compiler_exists_falls_back_to_python(monkeypatch, tmp_path):
    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception=None, step_kernel="c")
    env.reset(seed=2)
    hover = {a: np.array([0.24, 0.0, 0.0, 0.0], np.float32) for a in env.agents}
    for _ in range(20):
        env.step(hover)
    blob = pickle.dumps(env)
    expected = [env.step(hover) for _ in range(30)]
    # Another machine: no compiler, no cached library.
    monkeypatch.setattr(kernel_module, "_LIBRARIES", {})
    monkeypatch.setattr(native, "find_compiler", lambda: None)
    monkeypatch.setenv("FLEXRIG_CACHE", str(tmp_path))
    copy = pickle.loads(blob)
    assert copy.step_kernel == "python" and "no C compiler" in copy.step_kernel_status and copy._kernel is None
    for want in expected:
        got = copy.step(hover)
        for agent in env.possible_agents:
            np.testing.assert_allclose(got[0][agent], want[0][agent], rtol=1e-6, atol=1e-6)
            assert got[1][agent] == pytest.approx(want[1][agent], rel=1e-9, abs=1e-9)


def _sfm_flight(noise, seed=0, steps=110):
    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception="sfm", odometry_noise=noise)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=seed)
    for _ in range(steps):
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
    points = env.sfm.map.points.copy()
    env.close()
    return points, infos["leader"]["map"]


@pytest.mark.slow
def test_odometry_noise_scales_the_map_and_repeats_from_the_seed():
    exact, info = _sfm_flight(0.0)
    noisy, noisy_info = _sfm_flight(0.2)
    again, _ = _sfm_flight(0.2)
    assert info["keyframes"] >= 1 and noisy_info["keyframes"] >= 1 and min(len(exact), len(noisy)) > 100
    assert np.array_equal(noisy, again)  # the noise is drawn from the reset seed
    # a wrong baseline scales the depths: the noisy map's points sit elsewhere than the exact map's
    assert len(noisy) != len(exact) or not np.allclose(noisy, exact)
    other, _ = _sfm_flight(0.2, seed=1)
    assert len(other) != len(noisy) or not np.allclose(other, noisy)


@pytest.mark.slow
def test_icp_registration_runs_and_keeps_the_map_on_the_surfaces():
    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception=None)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    with_icp = SfMPipeline(env.intrinsics, env.distortion, icp=True)
    results = []
    for k in range(300):
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
        if k % env.camera_period == 0:
            im = env.camera_images()
            res = with_icp.process(im["leader"], im["follower"], env.camera_pose("leader"), infos["leader"]["baseline"],
                                   right_pose=env.camera_pose("follower"))
            results.extend(res.merged)
    assert with_icp.keyframes >= 3 and len(results) >= 3
    assert all(r.icp_accepted in (True, False) for r in results)
    d = env.world.distance_to_surface(with_icp.map.points)
    assert np.median(d) < 0.05  # anchored by odometry; ICP may move a cloud but not off the surfaces
