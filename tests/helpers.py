"""Shared helpers for the tests (the tests folder is on sys.path under pytest)."""

import numpy as np


def hover_action(env) -> np.ndarray:
    """The thrust_torque action that balances gravity with zero torque."""
    return env.actuation.action_from_inputs([env.scenario.quadrotor.hover_thrust, 0.0, 0.0, 0.0]).astype(np.float32)


def fly(env, policies, steps, seed=0, recorder=None):
    """Run ``policies`` (agent -> object with act) for up to ``steps`` steps (the package's one episode
    loop, :func:`flexrig_env.policies.episode`); return the infos per step, each with the policies'
    ``last_info`` under ``"policies"``. A ``FlightRecorder`` given as ``recorder`` records the start and
    every step too."""
    from flexrig_env.policies import episode  # imported here: the other helpers need no CasADi

    log = []
    for step in episode(env, policies, seed, max_steps=steps):
        if recorder is not None:
            recorder.record(step.infos, step.rewards)
        if step.index:
            log.append({**step.infos, "policies": {a: dict(getattr(policies[a], "last_info", {})) for a in policies}})
    return log
