"""PettingZoo's official checks, plus what they miss (see PITFALLS: the parallel seed test stops
after one step and the parallel API test does not check observations against their spaces)."""

import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test
from pettingzoo.utils.conversions import parallel_to_aec

import flexrig_env
from helpers import hover_action


@pytest.mark.parametrize("obs_type", ["state", "state_rgb"])
def test_parallel_api(obs_type):
    parallel_api_test(flexrig_env.parallel_env(obs_type=obs_type), num_cycles=200)


@pytest.mark.parametrize("action_type", ["thrust_torque", "rotor_speeds", "thrust_rates"])
def test_aec_api_checks_observations_in_spaces(action_type):
    api_test(parallel_to_aec(flexrig_env.parallel_env(action_type=action_type)), num_cycles=200)


@pytest.mark.slow
def test_aec_api_rgb():
    api_test(flexrig_env.env(obs_type="rgb", max_cycles=30), num_cycles=30)


def test_parallel_seed():
    parallel_seed_test(lambda: flexrig_env.parallel_env(max_cycles=50))


def test_max_cycles():
    max_cycles_test(flexrig_env)


def test_spaces_are_the_same_objects(env):
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)


def test_observations_finite_within_spaces_and_not_constant(env):
    obs, _ = env.reset(seed=3)
    history = {a: [obs[a]] for a in env.agents}
    for _ in range(100):
        act = {a: hover_action(env) + env.np_random.normal(0, 0.02, 4).astype(np.float32) for a in env.agents}
        obs, *_ = env.step(act)
        for a in obs:
            assert np.isfinite(obs[a]).all()
            assert env.observation_space(a).contains(obs[a]), (a, obs[a])
            history[a].append(obs[a])
    for a, rows in history.items():
        rows = np.array(rows)
        varying = rows.std(axis=0) > 0
        # The drone's own state and the partner's position move; the reference yaw (the path heading)
        # is constant by construction in this scenario and is left out.
        layout = env.obs_layout
        dynamic = np.r_[layout["position"], layout["velocity"], slice(6, 7), layout["angular_velocity"],
                        layout["partner_relative_position"]]
        assert varying[dynamic].all(), (a, np.where(~varying)[0])
