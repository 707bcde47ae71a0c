"""The env step's arithmetic in pure Python: the reference the compiled kernel (``kernel.py``) is tested against.

Same inputs, same outputs, same layouts (:mod:`.layout`): :meth:`PythonStep.advance` turns the
actions into rotor thrusts and steps the physics; :meth:`PythonStep.observe` turns the state into
the observations, the info vector and the failure flags. It also runs where no C compiler exists.
Small vectors are Python floats (cheaper than NumPy calls on 3-vectors).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from flexrig_env.envs.actions import validate_actions
from flexrig_env.envs.layout import AGENTS_N, INFO_FIELDS, OBS_FIELDS, REFERENCE_HORIZONS
from flexrig_env.envs.rewards import RewardWeights, attitude_term, formation_term, safety_term
from flexrig_env.rotations import euler_from_quat, quat_conj_mul, yaw_quat


class PythonStep:
    """One simulation's step in Python. ``sim``: the FlexRigSim; ``actuation``: its Actuation;
    ``path``: the scenario's PathEvaluator; ``formation``: the env's Formation (read at every step);
    ``obs_low``/``obs_high``: the state observation's bounds."""

    def __init__(self, sim, actuation, path, formation, obs_low: np.ndarray, obs_high: np.ndarray,
                 substeps: int) -> None:
        self.sim, self.actuation, self.path, self.formation, self.substeps = sim, actuation, path, formation, substeps
        self.heading_quat = yaw_quat(path.heading)
        self.obs_low = np.tile(obs_low, (AGENTS_N, 1))
        self.obs_high = np.tile(obs_high, (AGENTS_N, 1))

    def advance(self, actions: Any, agents: list[str]) -> None:
        """Check the actions (raising before anything changes), write the thrusts, step the physics."""
        sim, actuation = self.sim, self.actuation
        actions_array = validate_actions(actions, agents)
        if actuation.needs_rate_loop:  # the rate loop reads the body rates every substep
            for k in range(self.substeps):
                rates = sim.data.qvel[sim.qvel_index[:, 3:]]
                sim.set_all_rotor_thrusts(actuation.rotor_thrusts(actions_array, rates))
                if k == 0:
                    sim.apply_air()  # the air's drag, held over the control step
                sim.step(1)
        else:
            sim.set_all_rotor_thrusts(actuation.rotor_thrusts(actions_array, None))
            sim.apply_air()
            sim.step(self.substeps)

    def observe(self, overlap: float, weights: RewardWeights, safe_distance: float) -> tuple[np.ndarray, np.ndarray,
                                                                                              int]:
        """The state observations (2, OBS_SIZE) float32, the info vector and the failure flags of
        :meth:`FlexRigSim.failure_flags`, all fresh."""
        sim, formation = self.sim, self.formation
        qpos, qvel = sim.states()
        flags = sim.failure_flags(qpos, qvel)
        t = sim.time
        (lx, ly, lz, *ql), (fx, fy, fz, *qf) = qpos.tolist()
        (lvx, lvy, lvz, *lw), (fvx, fvy, fvz, *fw) = qvel.tolist()
        euler = (euler_from_quat(ql), euler_from_quat(qf))
        leader_yaw = euler[0][2]
        heading = self.path.heading

        path, path_vel, path_acc = self.path.sample(t, REFERENCE_HORIZONS)
        px0, py0, pz0 = path[0]
        lat = formation._lateral_list
        dys = [formation.baseline_at(t + h) for h in REFERENCE_HORIZONS] if formation.changes \
            else [formation.base] * len(REFERENCE_HORIZONS)
        ref_l = path
        ref_f = [[lx + x - px0 + dy * lat[0], ly + y - py0 + dy * lat[1], lz + z - pz0 + dy * lat[2]]
                 for (x, y, z), dy in zip(path, dys)]
        rows = []
        for (x, y, z), q, vel, w, (ox, oy, oz), qo, ref, rvel, ryaw in (
            ((lx, ly, lz), ql, (lvx, lvy, lvz), lw, (fx, fy, fz), qf, ref_l, path_vel, heading),
            ((fx, fy, fz), qf, (fvx, fvy, fvz), fw, (lx, ly, lz), ql, ref_f, (lvx, lvy, lvz), leader_yaw),
        ):
            parts = {
                "position": (x, y, z), "velocity": vel, "quaternion": q, "angular_velocity": w,
                "partner_relative_position": (ox - x, oy - y, oz - z),
                "partner_relative_quaternion": quat_conj_mul(q, qo),
                "reference_relative_position": [c for (rx, ry, rz) in ref for c in (rx - x, ry - y, rz - z)],
                "reference_velocity": rvel, "reference_yaw": (math.cos(ryaw), math.sin(ryaw)),
            }
            rows.append([v for name, _ in OBS_FIELDS for v in parts[name]])
        state_obs = np.array(rows, dtype=np.float32)
        np.maximum(state_obs, self.obs_low, out=state_obs)  # two ufuncs: cheaper than np.clip
        np.minimum(state_obs, self.obs_high, out=state_obs)

        hq = self.heading_quat
        cos_half = (abs(ql[0] * hq[0] + ql[1] * hq[1] + ql[2] * hq[2] + ql[3] * hq[3]),
                    abs(qf[0] * ql[0] + qf[1] * ql[1] + qf[2] * ql[2] + qf[3] * ql[3]))
        errors = (math.dist((lx, ly, lz), ref_l[0]), math.dist((fx, fy, fz), ref_f[0]))
        distance = math.dist((lx, ly, lz), (fx, fy, fz))
        safety = safety_term(False, distance, safe_distance)
        formation = [formation_term(e) for e in errors]
        attitude = [attitude_term(2.0 * math.acos(min(1.0, c))) for c in cos_half]
        rewards = [weights.total({"formation": formation[k], "attitude": attitude[k], "overlap": overlap,
                                  "safety": safety}) for k in range(AGENTS_N)]
        parts = {
            "leader_state": qpos[0].tolist() + qvel[0].tolist(), "follower_state": qpos[1].tolist() + qvel[1].tolist(),
            "leader_euler": euler[0], "follower_euler": euler[1],
            "leader_reference_position": ref_l[0], "path_velocity": path_vel,
            "follower_reference_position": ref_f[0], "leader_velocity": (lvx, lvy, lvz),
            "path_acceleration": path_acc,
            "leader_formation": (formation[0],), "leader_attitude": (attitude[0],), "leader_proximity": (safety,),
            "follower_formation": (formation[1],), "follower_attitude": (attitude[1],), "follower_proximity": (safety,),
            "leader_reward": (rewards[0],), "follower_reward": (rewards[1],),
            "distance": (distance,), "leader_yaw": (leader_yaw,), "baseline": (dys[0],),
        }
        info = np.array([v for name, _ in INFO_FIELDS for v in parts[name]])
        return state_obs, info, flags
