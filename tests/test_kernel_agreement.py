"""How closely the compiled and the Python step kernels agree over a flight: closely, not exactly.

The thrusts may differ in the last bit (the C code sums in another order), so two flights from the
same seed under the same controller drift apart by rounding: measured here, both drones on the
reference controller for 500 steps (5 s, take-off and join), at most 3e-13 m in qpos (thrust_torque;
4e-14 thrust_rates; rotor_speeds bit for bit). The README and the env's docstring quote this bound.
"""

import dataclasses

import numpy as np
import pytest

import flexrig_env
from flexrig_env.policies import ReferenceController
from flexrig_env.scenario import Scenario

STEPS = 500
BOUND = 1e-11  # m: what the docs promise, well above the measured 3e-13


def _flight(kernel: str, action_type: str) -> np.ndarray:
    sc = Scenario()  # the paper's: the follower takes off from the floor and joins
    sc = dataclasses.replace(sc, world=dataclasses.replace(sc.world, texture_size=16))  # textures play no part
    env = flexrig_env.parallel_env(scenario=sc, action_type=action_type, step_kernel=kernel, perception=None)
    assert env.step_kernel == kernel, env.step_kernel_status
    policies = {a: ReferenceController(env, a) for a in env.possible_agents}
    obs, infos = env.reset(seed=7)
    for p in policies.values():
        p.reset(7)
    qpos = []
    for _ in range(STEPS):
        obs, _, _, _, infos = env.step({a: policies[a].act(obs[a], infos[a]) for a in env.agents})
        qpos.append(env.data.qpos.copy())
        assert env.agents, "the flight ended early"
    env.close()
    return np.array(qpos)


@pytest.mark.slow  # 2-6 s each; tests/test_step_kernel.py compares the kernels state by state quickly
@pytest.mark.parametrize("action_type", ["thrust_torque", "rotor_speeds", "thrust_rates"])
def test_kernels_agree_to_rounding_over_500_steps(action_type):
    c, python = _flight("c", action_type), _flight("python", action_type)
    difference = np.abs(c - python).max()
    assert difference < BOUND, f"qpos differs by {difference:.2e} m after {STEPS} steps"
    assert np.abs(c[-1] - c[0]).max() > 0.5  # the drones flew (the comparison is not of two hovers)
