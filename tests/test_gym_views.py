"""Gymnasium's env checker (and SB3's, with the [rl] extra) on both registered views."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import flexrig_env  # noqa: F401  (registers the ids)
from flexrig_env.envs.gym_views import FollowerEnv, PairEnv

IDS = ["FlexRig/Follower-v0", "FlexRig/Pair-v0"]


@pytest.mark.slow
@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("obs_type", ["state", "state_rgb"])
def test_gymnasium_check_env(env_id, obs_type):
    env = gymnasium.make(env_id, obs_type=obs_type, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id):
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker",
                                          reason="SB3 is in the [rl] extra")
    env = gymnasium.make(env_id)
    sb3_env_checker.check_env(env.unwrapped, warn=True)
    env.close()


def test_registration_time_limit():
    env = gymnasium.make("FlexRig/Follower-v0", max_cycles=10**6)
    assert env.spec.max_episode_steps == 4000
    env.close()


def test_follower_view_leader_holds_the_path():
    env = FollowerEnv()
    obs, info = env.reset(seed=0)
    hover = env.parallel_env.actuation.action_from_inputs([env.parallel_env.scenario.quadrotor.hover_thrust, 0, 0, 0])
    for _ in range(150):
        obs, reward, terminated, truncated, info = env.step(hover.astype(np.float32))
        assert isinstance(reward, float) and isinstance(terminated, bool)
    lead = info["leader_info"]
    assert np.linalg.norm(lead["position"] - lead["reference"]["position"]) < 0.1
    assert info["termination_reason"] is None


def test_pair_view_joint_action_and_summed_reward():
    env = PairEnv()
    obs, infos = env.reset(seed=1)
    assert obs.shape == (68,)
    par = env.parallel_env
    hover = par.actuation.action_from_inputs([par.scenario.quadrotor.hover_thrust, 0, 0, 0])
    obs, reward, terminated, truncated, infos = env.step(np.concatenate([hover, hover]).astype(np.float32))
    expected = sum(par.reward_weights.total(infos[a]["reward_terms"]) for a in par.possible_agents)
    assert reward == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4, np.float32))
