"""One flight of a benchmark: a scenario table, a controller pairing, a seed; the figures from the true states.

Shared by ``disturbance_targets.py`` and ``robustness.py``. Controllers:

- ``mpc``: both drones on the NMPC with :meth:`MPCConfig.for_disturbances` (offset-free), told the
  scenario's motor lag (``motor_time_constant``: the motors' identified time constant);
- ``mpc_still_air``: both on the default NMPC (the still-air figures' configuration);
- ``reference``: both on the reference controller with its integral action;
- ``ppo_follower``: the shipped PPO follower (``baselines/checkpoints/ppo_follower.zip``,
  ``thrust_rates``) beside the offset-free NMPC leader.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any


ROOT = Path(__file__).resolve().parent.parent
PPO_FOLLOWER = ROOT / "baselines" / "checkpoints" / "ppo_follower.zip"


def policies_for(controller: str, env) -> dict[str, Any]:
    from flexrig_env.controllers import MPCPolicy, ReferenceController
    from flexrig_env.controllers.mpc import MPCConfig
    from flexrig_env.controllers.reference import DISTURBANCE_INTEGRAL_GAIN

    if controller == "reference":
        return {a: ReferenceController(env, a, integral_gain=DISTURBANCE_INTEGRAL_GAIN) for a in env.possible_agents}
    if controller == "ppo_follower":
        from flexrig_env.policies import SB3Policy

        lag = env.scenario.disturbances.motor_time_constant
        return {"leader": MPCPolicy(env, "leader", config=MPCConfig.for_disturbances(motor_time_constant=lag)),
                "follower": SB3Policy.load(PPO_FOLLOWER, env=env, agent="follower")}
    lag = env.scenario.disturbances.motor_time_constant
    config = {"mpc": MPCConfig.for_disturbances(motor_time_constant=lag), "mpc_still_air": MPCConfig()}[controller]
    return {a: MPCPolicy(env, a, config=config) for a in env.possible_agents}


def fly(controller: str, scenario: dict, seed: int, steps: int, perception: str | None = None,
        base: str = "paper_sinusoid") -> dict[str, Any]:
    """Fly ``base`` changed by the tables of ``scenario`` (``{"disturbances": {...}, "sensors": {...}}``)
    for ``steps`` control steps; the outcome, the formation figures and, with SfM, the map's."""
    import flexrig_env
    from flexrig_env.metrics import FlightRecorder, formation_metrics
    from flexrig_env.policies import episode
    from flexrig_env.scenario import Scenario, builtin_scenario

    sc = Scenario.from_dict({**builtin_scenario(base).to_dict(), **scenario})
    action_type = "thrust_rates" if controller == "ppo_follower" else "thrust_torque"
    env = flexrig_env.parallel_env(scenario=sc, perception=perception, max_cycles=steps, action_type=action_type)
    policies = policies_for(controller, env)
    start = time.perf_counter()
    recorder = FlightRecorder()
    reason = None
    for step in episode(env, policies, seed):
        recorder.record(step.infos)
        if step.terminations and any(step.terminations.values()):
            reason = {a: step.infos[a]["termination_reason"] for a in step.infos}
    m = formation_metrics(recorder.arrays())
    out = {"controller": controller, "seed": seed, "crashed": reason is not None, "failure": reason,
           "steps": env.step_count, "wall_s": time.perf_counter() - start,
           **{k: m[k] for k in ("time_to_formation", "baseline_rmse", "roll_mad", "pitch_mad", "yaw_mad",
                                "follower_position_rmse")}}
    if perception == "sfm":
        report = env.map_report()
        out["map"] = {frame: {k: report[frame][k] for k in ("points", "median", "precision_5cm")}
                      for frame in ("world_frame", "aligned")}
        out["map"]["drift"] = report["odometry"]["drift"]
        out["map"]["skipped_frames"] = report["skipped_frames"]
    env.close()
    return out
