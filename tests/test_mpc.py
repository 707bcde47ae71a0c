"""The formation NMPC: its model against MuJoCo, its bounds, hover, the paper's experiment, failures."""

import mujoco
import numpy as np
import pytest

import flexrig_env
from flexrig_env.controllers import (CascadeConfig, CascadeMPCPolicy, MPCConfig, MPCPolicy, MPCProblem,
                                     ReferenceController)
from flexrig_env.controllers.cascade import OuterProblem, attitude_for
from flexrig_env.controllers.dynamics import dynamics, rk4_step
from flexrig_env.metrics import FlightRecorder, formation_metrics
from flexrig_env.params import QuadrotorParams
from helpers import fly


def _state(env, agent):
    s = env.sim.state(agent)
    return np.concatenate([s.position, s.velocity, s.quaternion, s.angular_velocity])


def test_casadi_model_matches_mujoco_accelerations():
    """Same state, same rotor thrusts: CasADi's x_dot equals MuJoCo's accelerations (incl. gyroscopic terms)."""
    env = flexrig_env.parallel_env(scenario="hover")
    env.reset(seed=0)
    p = env.scenario.quadrotor
    f = dynamics(p)
    rng = np.random.default_rng(1)
    h = env.sim.handles["leader"]
    for _ in range(10):
        q = rng.normal(size=4)
        env.data.qpos[h.qpos] = [0, 0, 3, *(q / np.linalg.norm(q))]
        env.data.qvel[h.qvel] = rng.normal(0, 1, 6)
        thrusts = rng.uniform(0, p.max_rotor_thrust, 4)
        env.data.ctrl[h.actuators] = thrusts
        mujoco.mj_forward(env.model, env.data)
        xdot = np.asarray(f(_state(env, "leader"), p.mixer @ thrusts)).ravel()
        qacc = env.data.qacc[h.qvel]
        np.testing.assert_allclose(xdot[3:6], qacc[:3], atol=1e-9)
        np.testing.assert_allclose(xdot[10:13], qacc[3:], atol=1e-8)


def test_rk4_one_step_prediction_matches_mujoco():
    """Over one 10 ms control period MuJoCo (two 5 ms Euler steps) and the RK4 model agree to 0.1 mm."""
    env = flexrig_env.parallel_env(scenario="hover")
    env.reset(seed=0)
    p = env.scenario.quadrotor
    step = rk4_step(p, env.control_dt)
    h = env.sim.handles["leader"]
    env.data.qvel[h.qvel] = [0.5, -0.2, 0.1, 0.3, -0.2, 0.1]
    mujoco.mj_forward(env.model, env.data)
    thrusts = np.array([1.4, 1.2, 1.3, 1.1])
    x0 = _state(env, "leader")
    env.data.ctrl[h.actuators] = thrusts
    mujoco.mj_step(env.model, env.data, nstep=env.substeps)
    pred = np.asarray(step(x0, p.mixer @ thrusts)).ravel()
    actual = _state(env, "leader")
    np.testing.assert_allclose(pred[0:3], actual[0:3], atol=1e-4)
    np.testing.assert_allclose(pred[3:6], actual[3:6], atol=2e-3)
    np.testing.assert_allclose(pred[6:10], actual[6:10], atol=1e-3)


def test_solution_respects_input_and_velocity_bounds():
    p = QuadrotorParams()
    cfg = MPCConfig(horizon=10, max_speed=1.0, max_rate=2.0)
    prob = MPCProblem(p, cfg)
    x0 = np.array([0, 0, 2.0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0])
    far = np.tile([3.0, 2.0, 4.0], (cfg.horizon, 1))  # far away: the bounds must bind
    params = prob.pack(x0, far, np.zeros((cfg.horizon, 3)), np.tile([1.0, 0, 0, 0], (cfg.horizon, 1)),
                       np.full(4, p.hover_thrust / 4), cfg.attitude_weight, np.ones(3))
    res = prob.solve(params, prob.initial_guess(x0))
    assert res.success, res.status
    assert res.thrusts.min() >= -1e-6 and res.thrusts.max() <= p.max_rotor_thrust + 1e-6
    assert np.abs(res.states[1:, 3:6]).max() <= cfg.max_speed + 1e-6
    assert np.abs(res.states[1:, 10:13]).max() <= cfg.max_rate + 1e-6
    assert np.abs(res.states[1:, 3:6]).max() > 0.9 * cfg.max_speed  # it did push against the bound
    lo, hi = p.input_bounds  # Eq. 11 holds for u = M f
    u = res.thrusts @ p.mixer.T
    assert (u >= lo - 1e-6).all() and (u <= hi + 1e-6).all()


def _fly(env, policies, steps, seed=0):
    """Fly and return the recorded arrays, the last infos and the policies' diagnostics per step."""
    rec = FlightRecorder()
    log = fly(env, policies, steps, seed, recorder=rec)
    return rec.arrays(), log[-1], [entry["policies"] for entry in log]


def test_hover_is_stable():
    env = flexrig_env.parallel_env(scenario="hover", perception=None)
    pol = {a: MPCPolicy(env, a) for a in env.possible_agents}
    data, infos, _ = _fly(env, pol, 500)
    assert infos["leader"]["termination_reason"] is None
    for agent in env.possible_agents:
        drift = np.linalg.norm(data[f"{agent}_position"] - data[f"{agent}_position"][0], axis=1)
        assert drift.max() < 0.03, (agent, drift.max())


@pytest.mark.slow
def test_paper_experiment_short_beats_the_paper():
    env = flexrig_env.parallel_env(max_cycles=800)
    pol = {a: MPCPolicy(env, a) for a in env.possible_agents}
    data, infos, diag = _fly(env, pol, 800)
    assert infos["leader"]["termination_reason"] is None and len(data["time"]) == 801
    m = formation_metrics(data)
    assert m["time_to_formation"] is not None and m["time_to_formation"] < 4.0
    for axis in ("roll_mad", "pitch_mad", "yaw_mad"):
        assert m[axis] <= 0.01, (axis, m[axis])  # the target; the paper: 0.02, 0.02, 0.07
    assert m["baseline_rmse"] <= 0.02
    assert m["overlap_min"] >= 0.5
    # The leader's plan was shared with the follower's MPC.
    assert "leader" in pol["follower"].board.plans
    assert diag[-1]["follower"]["vision_active"] and diag[-1]["follower"]["success"]


@pytest.mark.slow
def test_follower_mpc_beside_a_non_mpc_leader():
    env = flexrig_env.parallel_env(max_cycles=500, perception=None)
    pol = {"leader": ReferenceController(env, "leader"), "follower": MPCPolicy(env, "follower")}
    data, infos, _ = _fly(env, pol, 500)
    m = formation_metrics(data)
    assert infos["follower"]["termination_reason"] is None
    assert m["time_to_formation"] is not None and m["follower_position_rmse"] < 0.05
    assert "leader" not in pol["follower"].board.plans  # it predicted the leader itself


def test_forced_non_convergence_falls_back_without_raising():
    env = flexrig_env.parallel_env(scenario="hover", perception=None)
    pol = MPCPolicy(env, "leader", MPCConfig(max_iter=0))  # zero iterations: nothing is solved
    obs, infos = env.reset(seed=0)
    # A moving drone: the cold start (hover in place) is then not a trajectory of the model.
    moving = dict(infos["leader"], velocity=np.array([1.0, 0.0, 0.0]))
    action = pol.act(obs["leader"], moving)
    assert np.isfinite(action).all() and action.shape == (4,)
    assert pol.last_info["success"] is False and pol.last_info["fallback"] == "hover"
    hover = env.actuation.action_from_inputs([env.scenario.quadrotor.hover_thrust, 0, 0, 0])
    np.testing.assert_allclose(action, hover, atol=1e-6)


def test_failure_after_success_flies_the_previous_plan():
    env = flexrig_env.parallel_env(scenario="hover", perception=None)
    pol = MPCPolicy(env, "leader")
    obs, infos = env.reset(seed=0)
    pol.act(obs["leader"], infos["leader"])
    assert pol.last_info["success"]
    bad = dict(infos["leader"], position=np.array([np.nan, 0.0, 2.0]), time=infos["leader"]["time"] + pol.config.dt)
    action = pol.act(obs["leader"], bad)  # a NaN state: the solve fails
    assert np.isfinite(action).all()
    assert pol.last_info["success"] is False and pol.last_info["fallback"] == "previous_plan"


def test_invalid_config():
    with pytest.raises(ValueError, match="horizon"):
        MPCConfig(horizon=0)
    with pytest.raises(ValueError, match="solver"):
        MPCConfig(solver="snopt")
    with pytest.raises(ValueError, match="attitude_weight"):
        MPCConfig(attitude_weight=-1.0)
    with pytest.raises(ValueError, match="max_speed"):
        MPCConfig(max_speed=0.0)
    with pytest.raises(ValueError, match="unknown agent"):
        MPCPolicy(flexrig_env.parallel_env(), "wingman")


def test_ipopt_and_sqp_agree():
    p = QuadrotorParams()
    x0 = np.array([0, 0, 2.0, 0.2, 0, 0, 1, 0, 0, 0, 0, 0, 0])
    sols = []
    for solver in ("ipopt", "sqp"):
        cfg = MPCConfig(horizon=10, solver=solver, max_iter=100, min_step=0.0)  # both converged to tolerance
        prob = MPCProblem(p, cfg)
        ref = np.tile([0.5, -0.3, 2.2], (cfg.horizon, 1))
        params = prob.pack(x0, ref, np.zeros((cfg.horizon, 3)), np.tile([1.0, 0, 0, 0], (cfg.horizon, 1)),
                           np.full(4, p.hover_thrust / 4), 40.0, np.ones(3))
        res = prob.solve(params, prob.initial_guess(x0))
        assert res.success, (solver, res.status)
        sols.append(res)
    assert sols[0].cost == pytest.approx(sols[1].cost, rel=1e-4)
    np.testing.assert_allclose(sols[0].thrusts, sols[1].thrusts, atol=2e-3)


def test_sqp_ends_early_when_its_step_is_small():
    # A join-like problem (1.5 m away, yaw-only attitude weight): Gauss-Newton SQP converges linearly
    # on its large residuals. The default ends once the step is under 0.1 (and solves its QPs with
    # HPIPM's "speed_abs"); full convergence (HPIPM "speed", no step criterion) puts the cost and
    # the plan in the same place.
    p = QuadrotorParams()
    x0 = np.array([0, 0, 2.0, 0.2, 0, 0, 1, 0, 0, 0, 0, 0, 0])
    out = {}
    for name, cfg in (("full", MPCConfig(max_iter=100, min_step=0.0, hpipm_mode="speed")),
                      ("default", MPCConfig(max_iter=100))):
        prob = MPCProblem(p, cfg)
        params = prob.pack(x0, np.tile([1.2, -0.8, 2.5], (cfg.horizon, 1)), np.zeros((cfg.horizon, 3)),
                           np.tile([1.0, 0, 0, 0], (cfg.horizon, 1)), np.full(4, p.hover_thrust / 4), 2.0,
                           np.array([0.0, 0.0, 1.0]))
        out[name] = prob.solve(params, prob.initial_guess(x0))
        assert out[name].success, out[name].status
    full, early = out["full"], out["default"]
    assert full.status == "Solve_Succeeded" and early.status == "Search_Direction_Becomes_Too_Small"
    assert early.iterations <= full.iterations // 2
    assert early.cost == pytest.approx(full.cost, rel=1e-5)
    np.testing.assert_allclose(early.thrusts, full.thrusts, atol=0.05)  # N, of 1.25 N at hover
    np.testing.assert_allclose(early.states, full.states, atol=0.03)
    with pytest.raises(ValueError, match="min_step"):
        MPCConfig(min_step=-1.0)
    with pytest.raises(ValueError, match="hpipm_mode"):
        MPCConfig(hpipm_mode="fast")


@pytest.mark.slow
def test_varying_baseline_schedule_is_followed():
    sc = flexrig_env.builtin_scenario("paper_sinusoid").replace(baseline_schedule=((5.0, 2.0),))
    env = flexrig_env.parallel_env(scenario=sc, max_cycles=900, perception=None)
    pol = {a: MPCPolicy(env, a) for a in env.possible_agents}
    data, infos, _ = _fly(env, pol, 900)
    assert infos["leader"]["termination_reason"] is None
    t, baseline = data["time"], data["baseline"]
    # In formation at Dy = 1 m until the horizon (1.05 s) sees the switch coming, then at 2 m.
    assert np.abs(baseline[(t > 3.0) & (t < 5.0 - pol["follower"].config.horizon * pol["follower"].config.dt)]
                  - 1.0).max() < 0.02
    assert np.abs(baseline[t > 7.5] - 2.0).max() < 0.02


@pytest.mark.slow
@pytest.mark.parametrize("action_type", ["rotor_speeds", "thrust_rates"])
def test_mpc_flies_the_other_action_types(action_type):
    env = flexrig_env.parallel_env(scenario="hover", action_type=action_type, perception=None, max_cycles=300)
    pol = {a: MPCPolicy(env, a) for a in env.possible_agents}
    data, infos, _ = _fly(env, pol, 300)
    assert infos["leader"]["termination_reason"] is None
    for agent in env.possible_agents:
        drift = np.linalg.norm(data[f"{agent}_position"] - data[f"{agent}_position"][0], axis=1)
        assert drift.max() < 0.05, (agent, action_type, drift.max())


@pytest.mark.slow
def test_centralized_mpc_holds_the_formation_with_coupled_attitudes():
    from flexrig_env.controllers import CentralizedMPC

    env = flexrig_env.parallel_env(scenario="paper_in_formation", perception=None, max_cycles=500)
    pol = CentralizedMPC(env).policies()
    data, infos, diag = _fly(env, pol, 500)
    assert infos["leader"]["termination_reason"] is None and len(data["time"]) == 501
    m = formation_metrics(data)
    assert m["time_to_formation"] is not None
    for axis in ("roll_mad", "pitch_mad", "yaw_mad"):
        assert m[axis] <= 0.01, (axis, m[axis])
    assert m["baseline_rmse"] <= 0.02 and m["leader_path_rmse"] < 0.05
    assert diag[-1]["leader"]["success"] and diag[-1]["leader"] == diag[-1]["follower"]  # one solve for both


@pytest.mark.slow
def test_cascade_reproduces_the_paper_structure_and_beats_its_attitude_figures():
    """The paper's inner/outer loops with Np = 4 each: take off, join, hold the formation."""
    env = flexrig_env.parallel_env(max_cycles=1200, perception="geometric")
    pol = {a: CascadeMPCPolicy(env, a) for a in env.possible_agents}
    assert pol["leader"].cascade.horizon == 4 and pol["leader"].cascade.dt == 0.1
    assert pol["leader"].config.horizon == 4
    data, infos, diag = _fly(env, pol, 1200)
    assert infos["leader"]["termination_reason"] is None
    m = formation_metrics(data)
    assert m["time_to_formation"] is not None and m["time_to_formation"] < 10.0
    for axis in ("roll_mad", "pitch_mad", "yaw_mad"):
        assert m[axis] <= 0.01, (axis, m[axis])
    assert m["baseline_rmse"] <= 0.02
    assert diag[-1]["follower"]["outer_status"] and diag[-1]["follower"]["success"]


def test_cascade_outer_loop_respects_its_bounds():
    cfg = CascadeConfig()
    outer = OuterProblem(cfg)
    # far away and moving: the accelerations saturate at the tilt limit, the speed bound holds
    ok, _, ps, vs, acc, _ = outer.solve(np.zeros(3), np.array([2.9, 0.0, 0.0]), np.array([0.0, 0.0, 9.81]),
                                        np.tile([-20.0, 10.0, 5.0], (4, 1)), np.zeros((4, 3)))
    assert ok
    horizontal = cfg.max_accel * np.sin(cfg.max_tilt)
    assert np.all(np.abs(acc[:, :2]) <= horizontal + 1e-6) and np.all(acc[:, 2] <= cfg.max_accel + 1e-6)
    assert np.all(np.abs(vs[1:]) <= cfg.max_speed + 1e-6)
    assert acc[0, 0] < 0 and acc[0, 1] > 0  # pushed towards the reference
    q = attitude_for(np.array([1.0, 0.0, 9.81]), 0.3)
    from flexrig_env.rotations import quat_to_mat

    R = quat_to_mat(q)
    np.testing.assert_allclose(R[:, 2], np.array([1.0, 0.0, 9.81]) / np.linalg.norm([1.0, 0.0, 9.81]), atol=1e-9)
    with pytest.raises(ValueError, match="max_accel"):
        CascadeConfig(max_accel=5.0)


@pytest.mark.slow
def test_the_mpc_follows_a_baseline_commanded_during_the_flight():
    env = flexrig_env.parallel_env(scenario="paper_in_formation", max_cycles=700, perception=None)
    pol = {a: MPCPolicy(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    for p in pol.values():
        p.reset(0)
    times, baselines = [], []
    for k in range(700):
        if k == 200:  # t = 2 s: no schedule announced it
            env.formation.set_baseline(1.8)
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
        times.append(infos["leader"]["time"])
        baselines.append(infos["leader"]["baseline"])
    assert infos["leader"]["termination_reason"] is None
    t, b = np.array(times), np.array(baselines)
    assert np.abs(b[(t > 1.0) & (t <= 2.0)] - 1.0).max() < 0.02
    assert np.abs(b[t > 5.5] - 1.8).max() < 0.02
