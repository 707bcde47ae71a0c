"""The shared-policy vector env: both drones of each parallel env as SB3 sub-environments."""

import numpy as np
import pytest

import flexrig_env

pytest.importorskip("stable_baselines3", reason="the shared-policy VecEnv needs the [rl] extra")
from flexrig_env.envs.shared_vec import SharedPolicyVecEnv

KW = {"scenario": "paper_in_formation", "action_type": "thrust_rates", "perception": None}


def test_sub_environments_are_the_drones_of_each_parallel_env():
    venv = SharedPolicyVecEnv(2, **KW)
    assert venv.num_envs == 4
    venv.seed(5)
    obs = venv.reset()
    ref = flexrig_env.parallel_env(**KW)
    ref_obs, _ = ref.reset(seed=5)
    np.testing.assert_array_equal(obs[0], ref_obs["leader"])
    np.testing.assert_array_equal(obs[1], ref_obs["follower"])
    ref2, _ = flexrig_env.parallel_env(**KW).reset(seed=7)  # sub-env i has seed 5 + i; env 1 takes its leader's
    np.testing.assert_array_equal(obs[2], ref2["leader"])
    # Actions reach the right drone: the same actions stepped in the reference env give the same result.
    rng = np.random.default_rng(0)
    for _ in range(5):
        acts = rng.uniform(-0.2, 0.2, (4, 4)).astype(np.float32)
        obs, rewards, dones, infos = venv.step(acts)
        ref_obs, ref_rew, *_ = ref.step({"leader": acts[0], "follower": acts[1]})
        np.testing.assert_array_equal(obs[0], ref_obs["leader"])
        np.testing.assert_array_equal(obs[1], ref_obs["follower"])
        assert rewards[1] == pytest.approx(ref_rew["follower"], rel=1e-6)
        assert not dones.any()


def test_episode_end_resets_that_env_and_reports_like_monitor():
    venv = SharedPolicyVecEnv(1, max_cycles=3, **KW)
    venv.seed(0)
    venv.reset()
    hover = np.zeros((2, 4), dtype=np.float32)
    returns = np.zeros(2)
    for _ in range(3):
        obs, rewards, dones, infos = venv.step(hover)
        returns += rewards
    assert dones.all()
    for i in range(2):
        assert infos[i]["TimeLimit.truncated"] is True
        assert infos[i]["episode"]["l"] == 3
        assert infos[i]["episode"]["r"] == pytest.approx(returns[i], rel=1e-5)
        assert infos[i]["terminal_observation"].shape == (34,)
        assert not np.array_equal(infos[i]["terminal_observation"], obs[i])  # obs is the new episode's first


def test_bad_configuration_and_actions():
    with pytest.raises(ValueError, match="n_envs"):
        SharedPolicyVecEnv(0, **KW)
    with pytest.raises(ValueError, match="state observations"):
        SharedPolicyVecEnv(1, obs_type="rgb", **KW)
    venv = SharedPolicyVecEnv(1, **KW)
    venv.reset()
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 4)))


def test_same_seed_same_training_data():
    def run():
        venv = SharedPolicyVecEnv(1, **KW)
        venv.seed(3)
        out = [venv.reset()]
        for k in range(20):
            out.append(venv.step(np.full((2, 4), 0.01 * k, dtype=np.float32))[0])
        return np.array(out)

    np.testing.assert_array_equal(run(), run())


def test_attribute_access_and_methods_reach_each_parallel_env_once():
    venv = SharedPolicyVecEnv(2, **KW)
    venv.seed(1)
    venv.reset()
    assert venv.get_attr("control_rate") == [100.0] * 4
    venv.set_attr("safe_distance", 0.7, indices=[2, 3])  # the second parallel env's drones
    assert venv.get_attr("safe_distance") == [0.4, 0.4, 0.7, 0.7]
    calls = []
    for env in venv.envs:
        env.count_call = lambda env=env: calls.append(env) or len(calls)
    assert venv.env_method("count_call") == [1, 1, 2, 2]  # once per parallel env, its result for both drones
    assert calls == venv.envs
    assert venv.env_method("count_call", indices=[3]) == [3]
    assert venv.env_is_wrapped(object) == [False] * 4
