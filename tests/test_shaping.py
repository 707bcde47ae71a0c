"""The take-off follower's potential-based shaping (flexrig_env.envs.shaping)."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest

import flexrig_env  # noqa: F401  (registers the ids)
from flexrig_env.envs.shaping import FormationShaping, attitude_angle
from flexrig_env.rotations import yaw_quat

KWARGS = dict(scenario="paper_sinusoid", action_type="thrust_rates", perception=None, max_cycles=300)


def _flown(shaping: FormationShaping, seed: int, steps: int):
    _, info = shaping.reset(seed=seed)
    infos, rewards, bonus = [info], [], []
    rng = np.random.default_rng(seed)
    hover = np.array([0.2, 0.0, 0.0, 0.0], np.float32)  # a little above hover thrust: the follower lifts off
    for _ in range(steps):
        action = np.clip(hover + rng.normal(0.0, 0.05, 4), -1, 1).astype(np.float32)
        _, reward, terminated, truncated, info = shaping.step(action)
        infos.append(info)
        rewards.append(reward)
        bonus.append(info["shaping"])
        if terminated or truncated:
            break
    return infos, np.array(rewards), np.array(bonus)


def test_potential_is_the_weighted_distance_and_attitude_difference_from_the_true_state():
    shaping = FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), position=2.0, attitude=0.5)
    _, info = shaping.reset(seed=3)
    distance = np.linalg.norm(info["position"] - info["reference"]["position"])
    assert distance > 4.0  # the paper's start: on the floor, 4 m behind and 1 m beside its slot
    # the follower starts turned by about pi/2 against the leader: the angle between their attitudes
    angle = attitude_angle(info["quaternion"], info["partner"]["quaternion"])
    assert angle == pytest.approx(abs(info["euler"][2] - info["leader_info"]["euler"][2]), abs=1e-6)
    assert angle == pytest.approx(math.pi / 2, abs=0.1)
    assert shaping.potential(info) == pytest.approx(-(2.0 * distance + 0.5 * angle))
    far = FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), position=1.0, attitude=0.0,
                           max_distance=1.0)
    far.reset(seed=3)
    assert far.potential(info) == pytest.approx(-1.0)  # flat beyond max_distance


def test_shaping_telescopes_and_leaves_the_env_reward_untouched():
    """With gamma = 1 the shaping terms of an episode sum to Phi(last) - Phi(first), and the shaped
    reward minus its term is the env's own reward, step for step (same seed, same actions)."""
    shaped = FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), gamma=1.0)
    infos, rewards, bonus = _flown(shaped, seed=5, steps=200)
    assert len(bonus) > 50
    assert bonus.sum() == pytest.approx(shaped.potential(infos[-1]) - shaped.potential(infos[0]), abs=1e-9)
    plain = gymnasium.make("FlexRig/Follower-v0", **KWARGS)
    plain.reset(seed=5)
    rng = np.random.default_rng(5)
    hover = np.array([0.2, 0.0, 0.0, 0.0], np.float32)
    for k in range(len(rewards)):
        action = np.clip(hover + rng.normal(0.0, 0.05, 4), -1, 1).astype(np.float32)
        _, reward, *_ = plain.step(action)
        assert rewards[k] - bonus[k] == pytest.approx(reward, abs=1e-12)


def test_discounted_shaping_pays_for_closing_on_the_slot():
    """Standing still earns (gamma - 1) * Phi, a small fraction of the distance (Phi < 0); moving
    towards the slot earns more."""
    shaped = FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), gamma=0.99)
    _, start = shaped.reset(seed=0)
    _, _, _, _, info = shaped.step(np.array([-1.0, 0.0, 0.0, 0.0], np.float32))  # no thrust: stays on the floor
    assert shaped.potential(info) == pytest.approx(shaped.potential(start), abs=1e-3)
    still = (0.99 - 1.0) * shaped.potential(info)
    assert 0 < info["shaping"] == pytest.approx(still, rel=0.05)
    closing = FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), gamma=0.99)
    infos, _, bonus = _flown(closing, seed=0, steps=100)
    distances = [np.linalg.norm(i["position"] - i["reference"]["position"]) for i in infos]
    closer = np.diff(distances) < -1e-3  # steps on which the climbing follower got nearer its slot (above it)
    assert closer.sum() > 10
    assert np.all(bonus[closer] > 0.01 * np.abs([closing.potential(i) for i in infos[1:]])[closer])


def test_the_precision_term_pays_for_being_at_the_slot_on_top_of_the_potential():
    """With ``precision`` the step's term is the potential's difference plus precision * exp(-(d/s)^2)."""
    plain = FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), gamma=0.99)
    sharp = FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), gamma=0.99, precision=2.0,
                             precision_scale=4.0)  # wide enough to pay 4.5 m away, at the start
    infos, _, bonus = _flown(plain, seed=7, steps=60)
    sharp_infos, _, sharp_bonus = _flown(sharp, seed=7, steps=60)
    extra = sharp_bonus - bonus
    expected = [2.0 * math.exp(-((sharp.distance(i) / 4.0) ** 2)) for i in sharp_infos[1:]]
    assert extra == pytest.approx(expected, abs=1e-12)
    assert 0.5 < extra[0] < 2.0  # about 2 exp(-(4.5 / 4)^2)


def test_a_crash_keeps_its_potential_a_penalty_growing_with_the_distance():
    """The step that ends in a crash earns gamma * Phi(crash state) - Phi(before): the potential is
    not zeroed, so crashing far from the slot costs more than the env's own crash penalty alone."""
    shaped = FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), gamma=0.99)
    _, info = shaped.reset(seed=2)
    before = shaped.potential(info)
    terminated, steps = False, 0
    while not terminated and steps < 300:  # full thrust with a roll rate: it flips and hits the floor
        _, reward, terminated, truncated, info = shaped.step(np.array([1.0, 1.0, 0.0, 0.0], np.float32))
        if not terminated:
            before = shaped.potential(info)
        steps += 1
    assert terminated and info["termination_reason"] is not None
    crash = shaped.potential(info)
    assert crash < -1.0  # far from the slot: a large negative potential
    assert info["shaping"] == pytest.approx(0.99 * crash - before, abs=1e-12)
    assert reward - info["shaping"] <= 0  # what is left is the env's own reward, its safety term included


@pytest.mark.parametrize("kwargs, word", [
    ({"position": -1.0}, "position"), ({"attitude": math.nan}, "attitude"), ({"gamma": 0.0}, "gamma"),
    ({"max_distance": math.inf}, "max_distance"), ({"precision": -0.1}, "precision"),
    ({"precision_scale": 0.0}, "precision_scale")])
def test_bad_weights_are_refused_by_name(kwargs, word):
    with pytest.raises(ValueError, match=word):
        FormationShaping(gymnasium.make("FlexRig/Follower-v0", **KWARGS), **kwargs)


def test_attitude_angle_is_the_rotation_between_two_attitudes():
    q = yaw_quat(0.3)
    p = yaw_quat(-0.4)
    assert attitude_angle(q, p) == pytest.approx(0.7)
    assert attitude_angle(q, -q) == pytest.approx(0.0, abs=1e-7)  # q and -q: the same attitude
