"""The built-in reference controller hovers precisely and flies the paper's sinusoid in formation."""

import numpy as np
import pytest

import flexrig_env
from flexrig_env.controllers.reference import ReferenceController
from helpers import fly


def _errors(log, agent):
    return np.array([np.linalg.norm(i[agent]["position"] - i[agent]["reference"]["position"]) for i in log])


@pytest.mark.slow
def test_hover_within_5cm_for_10s():
    env = flexrig_env.parallel_env(scenario="hover", perception=None)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    log = fly(env, pol, steps=1000)
    assert len(log) == 1000 and log[-1]["leader"]["termination_reason"] is None
    for agent in env.possible_agents:
        start = log[0][agent]["reference"]["position"]
        drift = np.array([np.linalg.norm(i[agent]["position"] - start) for i in log])
        assert drift.max() < 0.05, (agent, drift.max())


@pytest.mark.slow
@pytest.mark.parametrize("action_type", ["thrust_torque", "rotor_speeds", "thrust_rates"])
def test_tracks_the_paper_sinusoid_in_formation(action_type):
    env = flexrig_env.parallel_env(action_type=action_type, perception=None, max_cycles=1500)
    pol = {a: ReferenceController(env, a) for a in env.possible_agents}
    log = fly(env, pol, steps=1500)
    assert len(log) == 1500 and log[-1]["leader"]["termination_reason"] is None
    joined = log[800:]  # the follower took off 4 m behind and has joined by t = 8 s
    assert _errors(joined, "leader").max() < 0.05
    assert _errors(joined, "follower").max() < 0.05
    baseline = np.array([i["leader"]["baseline"] for i in joined])
    assert np.abs(baseline - 1.0).max() < 0.05
    yaw_diff = np.array([abs(i["leader"]["euler"][2] - i["follower"]["euler"][2]) for i in joined])
    assert yaw_diff.max() < 0.02
    # The leader really moved along the path (not a hover that trivially matches).
    assert log[-1]["leader"]["position"][0] > 2.0


def test_unknown_agent():
    env = flexrig_env.parallel_env()
    with pytest.raises(ValueError, match="unknown agent"):
        ReferenceController(env, "wingman")
