"""The [disturbances] table in flight: wind, weak rotors, motor lag and the plan link change the
flight in the documented direction, seeded; offset-free MPC and the integral reference controller
hold the formation through them (the issue's targets on the paper's experiment, shortened)."""

import pickle
import re

import numpy as np
import pytest
from helpers import hover_action

import flexrig_env
from flexrig_env.controllers import MPCPolicy, ReferenceController
from flexrig_env.controllers.mpc import MPCConfig
from flexrig_env.controllers.reference import DISTURBANCE_INTEGRAL_GAIN
from flexrig_env.disturbances import Disturbances, Gust, RotorEfficiency
from flexrig_env.envs.description import PlanBoard
from flexrig_env.metrics import FlightRecorder, formation_metrics
from flexrig_env.scenario import Scenario, builtin_scenario, tomllib

GUSTY = Disturbances(wind=(1.0, 2.0, 0.0), turbulence=1.0, gusts=(Gust(0.5, 1.0, (0.0, 0.0, 1.0)),))


def env_with(disturbances: Disturbances, scenario: Scenario | None = None, **kwargs):
    sc = (scenario or Scenario()).replace(disturbances=disturbances)
    return flexrig_env.parallel_env(scenario=sc, perception=None, **kwargs)


def open_loop(env, steps: int, seed: int = 0) -> np.ndarray:
    """The leader held at hover thrust, the follower's rotors off: the leader's qpos per step."""
    env.reset(seed=seed)
    hover = hover_action(env)
    off = env.actuation.action_from_inputs([0.0, 0.0, 0.0, 0.0]).astype(np.float32)
    rows = []
    for _ in range(steps):
        env.step({"leader": hover, "follower": off})
        rows.append(env.data.qpos[env.sim.handles["leader"].qpos].copy())
    return np.array(rows)


def test_still_air_is_the_model_without_the_table():
    env = env_with(Disturbances())
    assert env.sim.air is None and env.model.na == 0
    assert np.all(env.model.actuator_gainprm[:, 0] == 1.0) and np.all(env.model.actuator_dyntype == 0)
    assert not env.description.plans.link and not Disturbances().active
    np.testing.assert_array_equal(open_loop(env, 50), open_loop(env_with(Disturbances()), 50))


def test_wind_from_plus_y_pushes_a_hovering_drone_toward_minus_y():
    still = open_loop(env_with(Disturbances()), 200)
    windy_env = env_with(Disturbances(wind=(0.0, -3.0, 0.0)))  # the air moves toward -y: wind from +y
    windy = open_loop(windy_env, 200)
    drift = windy[-1, 1] - still[-1, 1]
    assert drift < -0.1  # 2 s of 0.39 m/s^2 at the start: about 0.6 m, less as it picks up speed
    assert abs(windy[-1, 0] - still[-1, 0]) < 0.02  # nothing along x
    np.testing.assert_array_equal(windy_env.sim.air_velocity, [0.0, -3.0, 0.0])


def test_a_weak_rotor_rolls_and_yaws_the_drone():
    from flexrig_env.rotations import euler_from_quat

    weak = Disturbances(rotor_efficiency=RotorEfficiency(leader=(1.0, 1.0, 1.0, 0.8)))
    env = env_with(weak)
    assert env.model.actuator_gainprm[env.sim.handles["leader"].actuators[3], 0] == pytest.approx(0.8)
    still = np.array([euler_from_quat(q[3:]) for q in open_loop(env_with(Disturbances()), 30)])
    faulty = np.array([euler_from_quat(q[3:]) for q in open_loop(env, 30)])
    change = faulty[-1] - faulty[0]
    assert np.abs(still[-1] - still[0]).max() < 1e-9  # the start's yaw noise stays as it was
    assert np.hypot(change[0], change[1]) > 0.05  # the lost thrust tips it
    assert abs(change[2]) > 1e-3  # and its lost drag torque yaws it


def test_a_lag_of_almost_nothing_flies_as_no_lag():
    """A model built with the lag's states and a 1 us lag (domain randomization's zero) flies as
    the model without: the filtered thrust acts in the step it is commanded (actearly)."""
    from flexrig_env.envs.core import MIN_LAG

    plain, lagged = env_with(Disturbances()), env_with(Disturbances(motor_time_constant=0.02))
    lagged.sim.apply_conditions(Disturbances(motor_time_constant=MIN_LAG))
    rows = [open_loop(e, 100) for e in (plain, lagged)]
    np.testing.assert_allclose(rows[0], rows[1], atol=1e-12)


def test_a_motor_lag_is_a_first_order_response_of_the_thrust():
    tau = 0.05
    env = env_with(Disturbances(motor_time_constant=tau))
    env.reset(seed=0)
    hover = env.scenario.quadrotor.hover_thrust / 4
    leader = env.sim.handles["leader"].actuators
    np.testing.assert_allclose(env.data.act[env.model.actuator_actadr[leader]], hover)  # airborne: spinning
    follower = env.sim.handles["follower"].actuators
    assert np.all(env.data.act[env.model.actuator_actadr[follower]] == 0.0)  # on the floor: still
    full = env.actuation.action_from_inputs([4 * hover * 1.2, 0.0, 0.0, 0.0]).astype(np.float32)
    steps = int(round(tau / env.control_dt))
    for _ in range(steps):
        env.step({"leader": full, "follower": full})
    response = env.data.act[env.model.actuator_actadr[follower]] / env.data.ctrl[follower]
    np.testing.assert_allclose(response, 1.0 - np.exp(-1.0), rtol=0.02)  # 63% after one time constant


@pytest.mark.parametrize("action_type, lag", [("thrust_torque", 0.0), ("thrust_rates", 0.01)])
def test_one_seed_gives_one_disturbed_trajectory_bit_for_bit_on_both_step_paths(action_type, lag):
    d = Disturbances(wind=(0.0, 3.0, 0.0), turbulence=1.0, plan_loss=0.3, plan_delay=0.05, motor_time_constant=lag)
    runs = {}
    for kernel in ("c", "python"):
        for seed in (3, 3, 4):
            env = env_with(d, step_kernel=kernel, action_type=action_type)
            pol = {a: ReferenceController(env, a, integral_gain=DISTURBANCE_INTEGRAL_GAIN) for a in env.possible_agents}
            obs, infos = env.reset(seed=seed)
            rows = []
            for _ in range(150):
                obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
                rows.append(np.concatenate([env.data.qpos, env.sim.air_velocity]))
            runs.setdefault(kernel, []).append(np.array(rows))
    for a, b, c in runs.values():
        np.testing.assert_array_equal(a, b)
        assert np.abs(a[:, -3:] - c[:, -3:]).max() > 0.05  # another seed, another gust of wind
    np.testing.assert_allclose(runs["c"][0], runs["python"][0], atol=1e-9)


def test_the_turbulence_draws_once_from_the_reset_seed_and_still_air_never():
    """Turbulence draws from its own generator, seeded by one draw from the episode's; still air
    leaves the episode's generator where it was (so every other draw of a seed is unchanged)."""
    a, b = env_with(Disturbances()), env_with(GUSTY)
    a.reset(seed=11)
    b.reset(seed=11)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    fresh = env_with(Disturbances(), max_cycles=1)
    fresh.reset(seed=11)
    state = fresh.np_random.bit_generator.state
    assert a.np_random.bit_generator.state == state  # still air: not one draw
    fresh.np_random.integers(2**63)
    assert b.np_random.bit_generator.state == fresh.np_random.bit_generator.state  # turbulence: exactly one


def test_the_plan_link_delays_and_loses_messages():
    board = PlanBoard(delay=0.1)
    board.reset()
    board.publish("leader", "plan-0", 0.0)
    assert board.plans["leader"] == "plan-0" and board.received("leader", 0.05) is None
    board.publish("leader", "plan-1", 0.07)
    assert board.received("leader", 0.1) == "plan-0" and board.received("leader", 0.17) == "plan-1"

    lossy = PlanBoard(loss=1.0)
    with pytest.raises(RuntimeError, match="before reset"):
        lossy.publish("leader", "x", 0.0)
    lossy.reset(np.random.default_rng(0))
    lossy.publish("leader", "x", 0.0)
    assert lossy.received("leader", 1.0) is None and (lossy.sent, lossy.lost) == (1, 1)


def test_plan_loss_freezes_the_followers_copy_of_the_plan():
    env = env_with(Disturbances(plan_loss=0.5), scenario=builtin_scenario("paper_in_formation"), max_cycles=150)
    pol = {a: MPCPolicy(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    board = env.description.plans
    stale = 0
    while env.agents:
        obs, _, _, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
        held = board.received("leader", env.sim.time)
        stale += held is not None and held is not board.plans["leader"]
    assert 0 < board.lost < board.sent and stale > 0
    again = env_with(Disturbances(plan_loss=0.5), scenario=builtin_scenario("paper_in_formation"), max_cycles=150)
    pol = {a: MPCPolicy(again, a) for a in again.possible_agents}
    obs, infos = again.reset(seed=0)
    while again.agents:
        obs, _, _, _, infos = again.step({a: pol[a].act(obs[a], infos[a]) for a in again.agents})
    assert again.description.plans.lost == board.lost  # the losses are drawn from the reset seed


def test_a_disturbed_env_pickles_and_flies_on_identically():
    env = env_with(GUSTY)
    env.reset(seed=5)
    hover = hover_action(env)
    for _ in range(20):
        env.step({"leader": hover, "follower": hover})
    copy = pickle.loads(pickle.dumps(env))
    for e in (env, copy):
        for _ in range(20):
            e.step({"leader": hover, "follower": hover})
    np.testing.assert_array_equal(env.data.qpos, copy.data.qpos)


def test_the_table_round_trips_and_names_bad_values():
    sc = Scenario(disturbances=Disturbances(wind=(2.0, 0.0, 0.0), turbulence=0.5,
                                            gusts=(Gust(15.0, 2.0, (0.0, 3.0, 0.0)),),
                                            rotor_efficiency=RotorEfficiency(follower=(1.0, 1.0, 1.0, 0.8))))
    text = sc.to_toml()
    assert "gusts = [{ start = 15.0, duration = 2.0, speed = [0.0, 3.0, 0.0] }]" in text
    assert Scenario.from_dict(tomllib.loads(text)) == sc
    partial = Scenario.from_dict({"disturbances": {"rotor_efficiency": {"follower": [1, 1, 1, 0.8]}}})
    assert partial.disturbances.rotor_efficiency.leader == (1.0, 1.0, 1.0, 1.0)
    bad = {"disturbances": {"plan_loss": 1.5, "gusts": [{"start": -1.0, "duration": 1.0, "speed": [0, 1, 0]},
                                                        {"start": 1.0}],
                            "rotor_efficiency": {"follower": [1, 1, 1, 2]}, "motor_time_constant": -0.1}}
    with pytest.raises(ValueError) as err:
        Scenario.from_dict(bad)
    message = str(err.value)
    for part in ("disturbances.plan_loss = 1.5", "disturbances.gusts[0].start = -1.0",
                 "missing key 'disturbances.gusts[1].duration'", "disturbances.rotor_efficiency.follower",
                 "disturbances.motor_time_constant = -0.1"):
        assert part in message, part
    with pytest.raises(ValueError, match=re.escape("unknown key 'disturbances.wnd'")):
        Scenario.from_dict({"disturbances": {"wnd": [1, 0, 0]}})


def _flight(disturbances: Disturbances, policies, seed: int = 0, steps: int = 1500):
    env = env_with(disturbances, max_cycles=steps)
    pol = {a: policies(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=seed)
    rec = FlightRecorder()
    rec.record(infos)
    while env.agents:
        obs, _, term, _, infos = env.step({a: pol[a].act(obs[a], infos[a]) for a in env.agents})
        rec.record(infos)
    crashed = any(term.values())
    return crashed, formation_metrics(rec.arrays()), pol


def robust_mpc(env, agent):
    return MPCPolicy(env, agent, config=MPCConfig.for_disturbances())


def test_offset_free_mpc_holds_the_formation_in_side_wind_and_turbulence():
    """The issue's wind target (3 m/s from the side, turbulence 1 m/s) on 15 s of the paper's flight."""
    crashed, m, pol = _flight(Disturbances(wind=(0.0, 3.0, 0.0), turbulence=1.0), robust_mpc)
    assert not crashed and m["time_to_formation"] is not None
    assert m["baseline_rmse"] <= 0.05
    assert max(m["roll_mad"], m["pitch_mad"], m["yaw_mad"]) <= 0.02
    # the leader's estimate holds the drag the wind exerts: toward +y, 0.067 N per m/s on 0.51 kg
    d = np.asarray(pol["leader"].last_info["disturbance"])
    assert 0.2 < d[1] < 0.8 and abs(d[0]) < 0.3


def test_offset_free_mpc_flies_a_follower_with_a_weak_rotor_and_a_lossy_link():
    crashed, m, _ = _flight(Disturbances(rotor_efficiency=RotorEfficiency(follower=(1.0, 1.0, 1.0, 0.8))),
                            robust_mpc)
    assert not crashed and m["baseline_rmse"] is not None and m["baseline_rmse"] <= 0.10
    crashed, m, _ = _flight(Disturbances(plan_delay=0.1, plan_loss=0.2), robust_mpc)
    assert not crashed and m["time_to_formation"] is not None


def test_the_observer_is_what_holds_the_weak_rotor():
    """Without the observer and the floor term, the weak rotor tips the follower into the floor
    at take-off (the default MPC's figures are still-air ones)."""
    crashed, _, _ = _flight(Disturbances(rotor_efficiency=RotorEfficiency(follower=(1.0, 1.0, 1.0, 0.8))),
                            MPCPolicy, steps=200)
    assert crashed


def test_the_lagged_model_relaxes_the_thrust_from_the_rotors_toward_the_command():
    from flexrig_env.controllers.dynamics import lag_substeps, rk4_lagged_step, rk4_step

    params = Scenario().quadrotor
    x = np.array([0.0, 0.0, 1.0, 0.3, -0.2, 0.1, 0.99, 0.05, -0.05, 0.1, 0.2, -0.1, 0.3])
    x[6:10] /= np.linalg.norm(x[6:10])
    u, u0 = np.array([6.0, 0.01, -0.02, 0.005]), np.array([4.0, 0.0, 0.01, 0.0])
    plain = np.asarray(rk4_step(params, 0.07)(x, u)).ravel()
    # rotors already at the command: no lag to follow
    np.testing.assert_allclose(np.asarray(rk4_lagged_step(params, 0.07, 0.02)(x, u, u)).ravel(), plain, atol=1e-12)
    # a lag far slower than the step: the thrust stays where the rotors were
    slow = np.asarray(rk4_lagged_step(params, 0.07, 1e6)(x, u, u0)).ravel()
    np.testing.assert_allclose(slow, np.asarray(rk4_step(params, 0.07)(x, u0)).ravel(), atol=1e-6)
    # between: the velocity gained lies between the two (a thrust between u0 and u)
    mid = np.asarray(rk4_lagged_step(params, 0.07, 0.02)(x, u, u0)).ravel()
    assert slow[5] < mid[5] < plain[5]
    with pytest.raises(ValueError, match="time_constant"):
        rk4_lagged_step(params, 0.07, 0.0)
    # lags shorter than the step: substeps keep the thrust's impulse (against a fine integration)
    for tau in (0.02, 0.005, 0.001):
        fine = np.asarray(rk4_lagged_step(params, 0.07, tau, 256)(x, u, u0)).ravel()
        coarse = np.asarray(rk4_lagged_step(params, 0.07, tau, lag_substeps(0.07, tau))(x, u, u0)).ravel()
        gained = fine[5] - slow[5]  # the velocity the command adds over a thrust that stayed at u0
        assert abs(coarse[5] - fine[5]) < 0.03 * gained, tau


def _rotors_follow_the_actuators(lag: float, steps: int) -> None:
    """The MPC's estimate of its rotors' thrust equals the env's actuator state at every step."""
    env = env_with(Disturbances(motor_time_constant=lag), max_cycles=steps)
    told = MPCConfig.for_disturbances(motor_time_constant=lag)
    mpc = {a: MPCPolicy(env, a, config=told) for a in env.possible_agents}
    obs, infos = env.reset(seed=0)
    for _ in range(steps):
        obs, _, _, _, infos = env.step({a: mpc[a].act(obs[a], infos[a]) for a in env.agents})
        for a in env.agents:
            act = env.data.act[env.model.actuator_actadr[env.sim.handles[a].actuators]]
            np.testing.assert_allclose(mpc[a]._rotors, act, rtol=1e-5, atol=1e-6)


def test_the_mpc_that_knows_the_motor_lag_flies_it_level():
    """A 20 ms lag: the offset-free MPC whose model has instant thrust oscillates in attitude
    (its plan's thrust arrives late); told the lag, it flies the paper's still-air figures, and its
    estimate of the rotors' thrust is the env's actuator state."""
    lag = Disturbances(motor_time_constant=0.02)
    _, blind, _ = _flight(lag, robust_mpc)
    told = MPCConfig.for_disturbances(motor_time_constant=0.02)
    crashed, m, pol = _flight(lag, lambda env, a: MPCPolicy(env, a, config=told))
    assert not crashed and m["time_to_formation"] is not None and m["baseline_rmse"] <= 0.05
    assert max(m["roll_mad"], m["pitch_mad"], m["yaw_mad"]) <= 0.02 < max(blind["roll_mad"], blind["pitch_mad"])
    _rotors_follow_the_actuators(0.02, steps=50)
    _rotors_follow_the_actuators(1e-6, steps=5)  # randomization's zero: the decay underflows, still a lag
    with pytest.raises(ValueError, match="thrust_rates"):
        MPCPolicy(env_with(lag, action_type="thrust_rates"), "leader", config=MPCConfig(motor_time_constant=0.02))
    with pytest.raises(ValueError, match="motor_time_constant"):
        MPCConfig(motor_time_constant=-0.01)


def test_integral_action_removes_the_reference_controllers_wind_offset():
    wind = Disturbances(wind=(0.0, 3.0, 0.0))
    _, plain, _ = _flight(wind, ReferenceController)
    _, integral, _ = _flight(wind, lambda env, a: ReferenceController(env, a, integral_gain=DISTURBANCE_INTEGRAL_GAIN))
    # without it the wind holds the follower outside the formation's tolerance; the leader off its path
    assert plain["time_to_formation"] is None and integral["time_to_formation"] is not None
    assert integral["leader_path_rmse_after_formation"] < 0.5 * plain["leader_path_rmse"]
    with pytest.raises(ValueError, match="integral_gain"):
        ReferenceController(env_with(Disturbances()), "leader", integral_gain=-1.0)


def test_randomization_draws_each_episodes_conditions_from_the_seed():
    from flexrig_env.disturbances.randomize import Randomization

    env = flexrig_env.parallel_env(randomize="default", perception=None, max_cycles=50)
    drawn, states = [], []
    for seed in (0, 1, 0):
        env.reset(seed=seed)
        drawn.append(env.conditions.episode_scenario)
        hover = hover_action(env)
        for _ in range(50):
            env.step({"leader": hover, "follower": hover})
        states.append(env.data.qpos.copy())
    assert drawn[0] == drawn[2] and drawn[0] != drawn[1]
    np.testing.assert_array_equal(states[0], states[2])
    d = drawn[2].disturbances  # the episode flown last
    gains = env.model.actuator_gainprm[env.sim.ctrl_index, 0]
    np.testing.assert_array_equal(gains, d.rotor_efficiency.leader + d.rotor_efficiency.follower)
    assert env.model.actuator_dynprm[env.sim.ctrl_index[0], 0] == pytest.approx(d.motor_time_constant)
    assert env.scenario.disturbances == Disturbances()  # the scenario itself is untouched

    r = Randomization()
    rng = np.random.default_rng(3)
    draws = [r.draw(rng) for _ in range(300)]
    speeds = np.array([np.hypot(*d.wind[:2]) for d, _ in draws])
    assert speeds.min() >= 0 and speeds.max() <= 3.0 and speeds.std() > 0.5
    effs = np.array([d.rotor_efficiency.leader + d.rotor_efficiency.follower for d, _ in draws])
    assert effs.min() >= 0.8 and 0.1 < np.mean(effs.min(axis=1) < 0.95) < 0.3  # a damaged rotor in a fifth
    assert all(s.odometry == "vio" and 0 <= s.frame_drop <= 0.05 for _, s in draws)
    still = Randomization(wind=(0.0, 0.0), turbulence=(0.0, 0.0), motor_time_constant=(0.0, 0.0))
    assert flexrig_env.parallel_env(randomize=still, perception=None).model.na == 0  # no lag: no act states
    with pytest.raises(ValueError, match="randomize"):
        flexrig_env.parallel_env(randomize="stormy")
    with pytest.raises(ValueError, match=re.escape("randomize.wind = (3.0, 1.0)")):
        Randomization(wind=(3.0, 1.0))


def test_a_randomized_env_passes_the_official_checkers():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(flexrig_env.parallel_env(randomize="default", perception=None, max_cycles=30), num_cycles=30)


def test_the_command_line_flies_the_disturbance_controllers():
    from flexrig_env.cli import _policy

    env = env_with(Disturbances(wind=(0.0, 3.0, 0.0)))
    assert _policy(env, "leader", "mpc_offset_free").config == MPCConfig.for_disturbances()
    lagged = env_with(Disturbances(motor_time_constant=0.03))  # the motors' time constant, from the scenario
    assert _policy(lagged, "leader", "mpc_offset_free").config.motor_time_constant == 0.03
    assert _policy(env, "leader", "mpc").config == MPCConfig()
    assert _policy(env, "follower", "reference_integral").ki == DISTURBANCE_INTEGRAL_GAIN
    assert _policy(env, "follower", "reference").ki == 0.0
