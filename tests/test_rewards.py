"""Every reward term is visible and the reward is exactly their weighted sum."""

import numpy as np
import pytest

import flexrig_env
from flexrig_env.envs.rewards import RewardWeights, attitude_term, formation_term, safety_term
from helpers import hover_action


@pytest.mark.parametrize("weights", [None, {"formation": 2.0, "attitude": 0.0, "overlap": 3.0, "safety": 1.0}])
def test_reward_equals_weighted_sum_of_terms(weights):
    env = flexrig_env.parallel_env(scenario="hover", reward_weights=weights)
    w = env.reward_weights
    obs, infos = env.reset(seed=2)
    rng = np.random.default_rng(0)
    seen_overlap = False
    for _ in range(60):
        act = {a: hover_action(env) + rng.normal(0, 0.05, 4).astype(np.float32) for a in env.agents}
        obs, rewards, term, trunc, infos = env.step(act)
        for a in env.possible_agents:
            terms = infos[a]["reward_terms"]
            assert set(terms) == {"formation", "attitude", "overlap", "safety"}
            expected = sum(getattr(w, k) * v for k, v in terms.items())
            assert rewards[a] == pytest.approx(expected, rel=1e-12, abs=1e-12)
            assert 0 < terms["formation"] <= 1 and 0 < terms["attitude"] <= 1 and 0 <= terms["overlap"] <= 1
            seen_overlap |= terms["overlap"] > 0
        if not env.agents:
            break
    assert seen_overlap


def test_term_shapes():
    assert formation_term(0.0) == 1.0 and formation_term(0.5) == pytest.approx(np.exp(-1))
    assert attitude_term(0.2) == pytest.approx(np.exp(-1))
    assert safety_term(True, 5.0, 0.4) == -1.0
    assert safety_term(False, 0.2, 0.4) == pytest.approx(-0.5)
    assert safety_term(False, 1.0, 0.4) == 0.0


def test_overlap_term_is_zero_without_perception():
    env = flexrig_env.parallel_env(scenario="hover", perception=None)
    _, infos = env.reset(seed=0)
    assert infos["leader"]["reward_terms"]["overlap"] == 0.0
    env2 = flexrig_env.parallel_env(scenario="hover")
    _, infos2 = env2.reset(seed=0)
    assert infos2["leader"]["reward_terms"]["overlap"] > 0.5  # side by side, same heading


def test_bad_weight_is_rejected():
    with pytest.raises(ValueError, match=r"reward_weights\.overlap = nan: expected a finite number"):
        RewardWeights(overlap=float("nan"))
