"""Exact determinism over a seeded multi-step rollout, and a pickle round trip."""

import pickle

import numpy as np
import pytest

import flexrig_env
from helpers import hover_action


def _rollout(seed, steps=200, images=False, env=None, kernel="auto"):
    env = env or flexrig_env.parallel_env(step_kernel=kernel)
    obs, _ = env.reset(seed=seed)
    for a in env.possible_agents:
        env.action_space(a).seed(seed)
    states, frames = [env.state()], []
    # Small random actions around hover: a 200-step flight that does not end early.
    for k in range(steps):
        if not env.agents:
            break
        act = {a: hover_action(env) + 0.05 * env.action_space(a).sample() for a in env.agents}
        env.step(act)
        states.append(env.state())
        if images and k % 50 == 49:
            frames.append(env.camera_images())
    return np.array(states), frames, env


@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["c", "python"])
def test_same_seed_bitwise_identical_states_and_images(kernel):
    s1, f1, e1 = _rollout(11, images=True, kernel=kernel)
    s2, f2, e2 = _rollout(11, images=True, kernel=kernel)
    assert s1.shape[0] == 201
    assert np.array_equal(s1, s2)
    assert len(f1) == len(f2) == 4
    for a, b in zip(f1, f2):
        for agent in a:
            assert np.array_equal(a[agent], b[agent])
    e1.close()
    e2.close()


def test_different_seed_differs():
    s1, _, _ = _rollout(11, steps=20)
    s2, _, _ = _rollout(12, steps=20)
    assert not np.array_equal(s1, s2)
    assert not np.array_equal(s1[0], s2[0])  # the start state itself is seeded


def test_reset_without_seed_continues_the_stream():
    env = flexrig_env.parallel_env()
    env.reset(seed=5)
    a = env.state()
    env.reset()
    b = env.state()
    env.reset(seed=5)
    assert np.array_equal(env.state(), a)
    assert not np.array_equal(a, b)


@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["c", "python"])
def test_pickle_round_trip_continues_identically(kernel):
    env = flexrig_env.parallel_env(step_kernel=kernel)
    env.reset(seed=3)
    act = {a: np.array([0.0, 0.01, -0.01, 0.0], np.float32) for a in env.agents}
    for _ in range(30):
        env.step(act)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.step_kernel == kernel
    for _ in range(30):
        o1, r1, *_ = env.step(act)
        o2, r2, *_ = clone.step(act)
        assert r1 == r2
        for a in o1:
            assert np.array_equal(o1[a], o2[a])
    assert np.array_equal(env.state(), clone.state())
    # The clone renders with its own GL context.
    assert clone.camera_image("leader").shape == (480, 640, 3)
    clone.close()
