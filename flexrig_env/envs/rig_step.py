"""The env step's arithmetic for a rig of more than two drones, in Python (NumPy over the drones).

What :class:`~flexrig_env.envs.python_step.PythonStep` computes for two drones, for a leader and k
followers: every follower's reference is its own slot (:meth:`Formation.offsets`), every drone's
observation holds the leader's relative pose and its nearest neighbour's (:data:`.layout.RIG_OBS_FIELDS`),
the info vector follows :func:`.layout.info_fields`, and each drone's safety term reads its nearest
neighbour's distance.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flexrig_env.envs.actions import validate_actions
from flexrig_env.envs.layout import REFERENCE_HORIZONS, info_fields, observation_layout
from flexrig_env.envs.rewards import RewardWeights, attitude_term, formation_term, safety_term
from flexrig_env.rotations import euler_from_quat, quat_conj_mul, yaw_quat

_IDENTITY = (1.0, 0.0, 0.0, 0.0)


class RigStep:
    """One simulation's step for a rig of ``len(sim.agents)`` drones (at least three). Arguments as
    :class:`~flexrig_env.envs.python_step.PythonStep`; ``obs_low``/``obs_high`` are one drone's bounds."""

    def __init__(self, sim, actuation, path, formation, obs_low: np.ndarray, obs_high: np.ndarray,
                 substeps: int) -> None:
        self.sim, self.actuation, self.path, self.formation, self.substeps = sim, actuation, path, formation, substeps
        self.n = len(sim.agents)
        self.heading_quat = yaw_quat(path.heading)
        self.obs_low, self.obs_high = np.tile(obs_low, (self.n, 1)), np.tile(obs_high, (self.n, 1))
        self.layout = observation_layout(False, self.n)
        self.info_size = sum(size for _, size in info_fields(sim.agents))
        self.kernel = None

    def advance(self, actions: Any, agents: list[str]) -> None:
        """Check the actions (raising before anything changes), write the thrusts, step the physics."""
        sim, actuation = self.sim, self.actuation
        actions_array = validate_actions(actions, agents)
        if actuation.needs_rate_loop:  # the rate loop reads the body rates every substep
            for k in range(self.substeps):
                sim.set_all_rotor_thrusts(actuation.rotor_thrusts(actions_array, sim.data.qvel[sim.qvel_index[:, 3:]]))
                if k == 0:
                    sim.apply_air()
                sim.step(1)
        else:
            sim.set_all_rotor_thrusts(actuation.rotor_thrusts(actions_array, None))
            sim.apply_air()
            sim.step(self.substeps)

    def neighbours(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each drone, the index of the nearest other drone and the distance to it."""
        gaps = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=2)
        np.fill_diagonal(gaps, np.inf)
        nearest = np.argmin(gaps, axis=1)
        return nearest, gaps[np.arange(self.n), nearest]

    def observe(self, overlaps: list[float], weights: RewardWeights,
                safe_distance: float) -> tuple[np.ndarray, np.ndarray, int]:
        """The state observations (n, 41) float32, the info vector (:func:`.layout.info_fields`) and
        the failure flags of :meth:`FlexRigSim.failure_flags`, all fresh; ``overlaps``: each drone's
        overlap term."""
        sim, formation, n = self.sim, self.formation, self.n
        qpos, qvel = sim.states()
        flags = sim.failure_flags(qpos, qvel)
        t = sim.time
        pos, quat, vel, rates = qpos[:, :3], qpos[:, 3:], qvel[:, :3], qvel[:, 3:]
        quats = quat.tolist()
        euler = [euler_from_quat(q) for q in quats]
        leader_yaw = euler[0][2]
        heading = self.path.heading

        path, path_vel, path_acc = self.path.sample(t, REFERENCE_HORIZONS)
        path = np.asarray(path, dtype=float)  # (H, 3)
        slots = np.array([formation.offsets(t + h) for h in REFERENCE_HORIZONS])  # (H, k, 3)
        ahead = path - path[0]  # the path's motion over each horizon
        refs = np.empty((len(REFERENCE_HORIZONS), n, 3))
        refs[:, 0] = path
        refs[:, 1:] = pos[0] + ahead[:, None, :] + slots
        nearest, gap = self.neighbours(pos)

        L = self.layout
        rows = np.empty((n, self.obs_low.shape[1]))
        rows[:, L["position"]], rows[:, L["velocity"]] = pos, vel
        rows[:, L["quaternion"]], rows[:, L["angular_velocity"]] = quat, rates
        rows[:, L["leader_relative_position"]] = pos[0] - pos
        rows[:, L["leader_relative_quaternion"]] = [_IDENTITY] + [quat_conj_mul(q, quats[0]) for q in quats[1:]]
        rows[:, L["neighbour_relative_position"]] = pos[nearest] - pos
        rows[:, L["neighbour_relative_quaternion"]] = [quat_conj_mul(quats[i], quats[j])
                                                       for i, j in enumerate(nearest.tolist())]
        rows[:, L["reference_relative_position"]] = (refs - pos[None, :, :]).transpose(1, 0, 2).reshape(n, -1)
        rows[0, L["reference_velocity"]] = path_vel
        rows[1:, L["reference_velocity"]] = vel[0]
        rows[0, L["reference_yaw"]] = (math.cos(heading), math.sin(heading))
        rows[1:, L["reference_yaw"]] = (math.cos(leader_yaw), math.sin(leader_yaw))
        state_obs = rows.astype(np.float32)
        np.maximum(state_obs, self.obs_low, out=state_obs)
        np.minimum(state_obs, self.obs_high, out=state_obs)

        hq, ql = self.heading_quat, quats[0]
        cos_half = [abs(sum(a * b for a, b in zip(ql, hq)))] + [abs(sum(a * b for a, b in zip(q, ql)))
                                                              for q in quats[1:]]
        errors = np.linalg.norm(pos - refs[0], axis=1).tolist()
        safety = [safety_term(False, d, safe_distance) for d in gap.tolist()]
        form = [formation_term(e) for e in errors]
        att = [attitude_term(2.0 * math.acos(min(1.0, c))) for c in cos_half]
        rewards = [weights.total({"formation": form[k], "attitude": att[k], "overlap": overlaps[k],
                                  "safety": safety[k]}) for k in range(n)]
        distances = np.linalg.norm(pos[1:] - pos[0], axis=1).tolist()
        slot_lengths = np.linalg.norm(slots[0], axis=1).tolist()
        info = np.concatenate([
            np.hstack([qpos, qvel]).ravel(), np.asarray(euler).ravel(), path[0], path_vel, refs[0, 1:].ravel(),
            vel[0], path_acc, np.array([form, att, safety]).T.ravel(), rewards, distances, [leader_yaw], slot_lengths,
        ])
        return state_obs, info, flags
