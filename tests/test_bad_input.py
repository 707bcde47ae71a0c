"""Bad input gets a clear exception at the API boundary and leaves the simulation untouched."""

import numpy as np
import pytest

import flexrig_env
from flexrig_env.scenario import Scenario


@pytest.fixture
def env(env_each_kernel):
    """Every test here runs with the compiled step kernel and with the pure-Python step."""
    return env_each_kernel


def _snapshot(env):
    return env.data.qpos.copy(), env.data.qvel.copy(), env.data.time, env.data.ctrl.copy()


def _unchanged(env, snap):
    now = _snapshot(env)
    return all(np.array_equal(a, b) for a, b in zip(now, snap))


@pytest.mark.parametrize(
    "make_actions, match",
    [
        (lambda ok: {"leader": ok, "follower": np.zeros(3, np.float32)}, r"'follower'.*shape \(3,\)"),
        (lambda ok: {"leader": ok, "follower": np.zeros((2, 4), np.float32)}, r"'follower'.*shape \(2, 4\)"),
        (lambda ok: {"leader": np.array([0, np.nan, 0, 0], np.float32), "follower": ok}, r"'leader'.*NaN or Inf"),
        (lambda ok: {"leader": np.array([0, 0, np.inf, 0]), "follower": ok}, r"'leader'.*NaN or Inf"),
        (lambda ok: {"leader": np.array(["a", "b", "c", "d"]), "follower": ok}, r"'leader'.*dtype"),
        (lambda ok: {"leader": ok}, r"no action for agent\(s\) \['follower'\]"),
        (lambda ok: {"leader": ok, "follower": ok, "third": ok}, r"unknown or finished agent\(s\) \['third'\]"),
        (lambda ok: [ok, ok], r"must be a dict"),
    ],
)
def test_bad_actions_raise_and_change_nothing(env, make_actions, match):
    env.reset(seed=0)
    ok = np.zeros(4, np.float32)
    env.step({"leader": ok, "follower": ok})
    snap = _snapshot(env)
    with pytest.raises(ValueError, match=match):
        env.step(make_actions(ok))
    assert _unchanged(env, snap)


def test_out_of_range_actions_are_clipped(env):
    env.reset(seed=0)
    big = {"leader": np.full(4, 5.0), "follower": np.full(4, -7.0)}
    env.step(big)
    ctrl_big = env.data.ctrl.copy()
    env.reset(seed=0)
    env.step({"leader": np.ones(4), "follower": -np.ones(4)})
    assert np.array_equal(ctrl_big, env.data.ctrl)


def test_step_before_reset_and_after_end():
    env = flexrig_env.parallel_env(max_cycles=2)
    ok = {a: np.zeros(4, np.float32) for a in env.possible_agents}
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(ok)
    env.reset(seed=0)
    env.step(ok)
    _, _, _, trunc, _ = env.step(ok)
    assert all(trunc.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(ok)


def test_unknown_agent_space():
    env = flexrig_env.parallel_env()
    with pytest.raises(ValueError, match="unknown agent 'wingman'"):
        env.observation_space("wingman")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(obs_type="depth"), "obs_type = 'depth': expected one of"),
        (dict(action_type="velocity"), "action_type = 'velocity': expected one of"),
        (dict(render_mode="human"), "render_mode = 'human': expected None or one of"),
        (dict(control_rate=-5), "control_rate"),
        (dict(control_rate=50.0, physics_dt=0.004), "multiple of the camera rate"),
        (dict(physics_dt=0.003), "physics_dt = 0.003: expected a time step that divides the control period"),
        (dict(max_cycles=0), "max_cycles = 0: expected None or an integer >= 1"),
        (dict(reward_weights={"formaton": 1.0}), r"unknown key 'reward_weights.formaton'"),
        (dict(perception="lidar"), "perception = 'lidar': expected one of"),
        (dict(scenario="moon_base"), "'moon_base' is neither a built-in name"),
        (dict(scenario=Scenario().replace(baseline=1.0)), None),
    ],
)
def test_invalid_configuration_fails_at_construction(kwargs, match):
    if match is None:
        flexrig_env.parallel_env(**kwargs).close()
        return
    with pytest.raises(ValueError, match=match):
        flexrig_env.parallel_env(**kwargs)


def test_negative_baseline_and_unknown_scenario_key():
    with pytest.raises(ValueError, match=r"baseline = -1.0: expected a finite number > 0"):
        Scenario.from_dict({"baseline": -1.0})
    with pytest.raises(ValueError, match=r"unknown key 'path.sped'"):
        Scenario.from_dict({"path": {"sped": 1.0}})
