"""The shipped take-off follower (baselines/checkpoints/ppo_follower_takeoff.zip) flies the paper's
whole experiment: from the floor 4 m behind the leader, yaw pi/2, beside the NMPC leader."""

from __future__ import annotations

from pathlib import Path

import pytest

import flexrig_env
from flexrig_env import checkpoint
from flexrig_env.policies import MPCPolicy, SB3Policy, rollout

pytest.importorskip("stable_baselines3", reason="the learned follower needs the [rl] extra")
ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "baselines" / "checkpoints" / "ppo_follower_takeoff.zip"


@pytest.mark.slow
def test_takeoff_follower_takes_off_joins_and_holds_on_a_held_out_seed():
    """On a seed neither trained, chosen nor evaluated on: no crash, the formation reached (within
    5 cm and 0.05 rad for 1 s) within twice the NMPC follower's time on the same seed, then the
    paper's figures (baseline RMSE <= 5 cm, attitude MADs <= 0.02 rad), over a 20 s flight. (On the
    benchmark's seeds 5000-5009 it takes 1.9x the NMPC's time at most.)"""
    sc = flexrig_env.builtin_scenario("paper_sinusoid").replace(duration=20.0)
    env = flexrig_env.parallel_env(scenario=sc, action_type="thrust_rates", perception=None)
    description = checkpoint.read(CKPT)
    assert description["scenario_name"] == "paper_sinusoid" and description["action_type"] == "thrust_rates"
    learned, = rollout(env, {"leader": MPCPolicy(env, "leader"),
                             "follower": SB3Policy.load(CKPT, env=env, agent="follower")}, seeds=[2000])
    mpc, = rollout(env, {a: MPCPolicy(env, a) for a in env.possible_agents}, seeds=[2000])
    assert learned["outcome"] == "completed" and learned["steps"] == 2000
    assert learned["time_to_formation"] is not None
    assert learned["time_to_formation"] <= 2 * mpc["time_to_formation"]
    assert learned["baseline_rmse"] <= 0.05
    assert max(learned["roll_mad"], learned["pitch_mad"], learned["yaw_mad"]) <= 0.02


@pytest.mark.slow
def test_takeoff_follower_from_the_command_line(tmp_path):
    """``flexrig fly --follower ckpt.zip`` flies it with the action type its checkpoint names."""
    from flexrig_env.cli import main

    out = tmp_path / "run"
    assert main(["fly", "--follower", str(CKPT), "--duration", "8", "--perception", "none", "--out", str(out)]) == 0
    import json

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["outcome"] == "completed"
    assert metrics["time_to_formation"] is not None
