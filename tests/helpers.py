"""Shared helpers for the tests (the tests folder is on sys.path under pytest)."""

import numpy as np


def hover_action(env) -> np.ndarray:
    """The thrust_torque action that balances gravity with zero torque."""
    return env.actuation.action_from_inputs([env.scenario.quadrotor.hover_thrust, 0.0, 0.0, 0.0]).astype(np.float32)


def fly(env, policies, steps, seed=0, recorder=None):
    """Run ``policies`` (agent -> object with act) for up to ``steps`` steps; return the infos per
    step. A ``FlightRecorder`` given as ``recorder`` records the start and every step too."""
    obs, infos = env.reset(seed=seed)
    for p in policies.values():
        p.reset(seed)
    if recorder is not None:
        recorder.record(infos)
    log = []
    for _ in range(steps):
        if not env.agents:
            break
        act = {a: policies[a].act(obs[a], infos[a]) for a in env.agents}
        obs, rewards, _, _, infos = env.step(act)
        if recorder is not None:
            recorder.record(infos, rewards)
        log.append({**infos, "policies": {a: dict(getattr(policies[a], "last_info", {})) for a in policies}})
    return log
