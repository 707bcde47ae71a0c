"""The per-agent observation, reward and info dicts of a step, packed from one step's arrays.

The info dicts hold views of the step's info vector (:func:`.layout.info_fields`; fresh every step,
so safe to keep); every slice is taken from the layout once per rig (:class:`InfoViews`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flexrig_env.assets.world import AGENTS
from flexrig_env.envs.layout import STATE_LAYOUT, _slices, info_fields



class InfoViews:
    """Where each agent's entries lie in the info vector of the rig ``agents`` (:func:`.layout.info_fields`),
    taken from the layout once: its own state, its partner's (the other drone; for a larger rig the
    leader, and the leader's nearest follower for the leader), its angles, its reference position
    and velocity; and the scalars that close the vector, in order."""

    def __init__(self, agents: tuple[str, ...]) -> None:
        fields = info_fields(agents)
        layout = _slices(fields)
        self.agents, self.n = agents, len(agents)
        self.first = layout[f"{agents[0]}_formation"].start
        closing = fields[-(6 * self.n - 1):]  # the terms, rewards, distances, yaw and slot distances
        if closing[0][0] != f"{agents[0]}_formation" or any(size != 1 for _, size in closing):
            raise ValueError("the info layout's scalars must close it, in the order returns.py reads them")
        self.states = [self._state_views(layout, a) for a in agents]
        self.euler = [layout[f"{a}_euler"] for a in agents]
        self.reference = [layout[f"{a}_reference_position"] for a in agents]
        self.reference_velocity = [layout["path_velocity"]] + [layout["leader_velocity"]] * (self.n - 1)
        self.acceleration = layout["path_acceleration"]
        self.positions = slice(layout[f"{agents[0]}_state"].start, layout[f"{agents[-1]}_state"].stop)
        # per agent, in one tuple for the loop: name, own state, angles, reference position and velocity
        self.rows = tuple(zip(agents, self.states, self.euler, self.reference, self.reference_velocity))

    @staticmethod
    def _state_views(layout: dict[str, slice], agent: str) -> dict[str, slice]:
        at = layout[f"{agent}_state"].start
        return {name: slice(at + s.start, at + s.stop) for name, s in STATE_LAYOUT.items()}

    def scalars(self, info: np.ndarray) -> tuple[list[tuple[float, ...]], float, list[float], list[float]]:
        """Each agent's (formation, attitude, proximity, reward), the leader's yaw, and each agent's
        distance and slot distance (the leader's: its farthest follower's)."""
        n = self.n
        v = info[self.first:].tolist()
        terms = [(*v[3 * k:3 * k + 3], v[3 * n + k]) for k in range(n)]
        distances, yaw, slots = v[4 * n:5 * n - 1], v[5 * n - 1], v[5 * n:]
        return terms, yaw, [max(distances), *distances], [max(slots), *slots]

    def partners(self, distances: list[float]) -> list[int]:
        """Each agent's partner from :meth:`scalars`' distances: the other of two drones; in a larger
        rig the leader, the leader's the nearest follower (the first of equally near ones)."""
        if self.n == 2:
            return [1, 0]
        own = distances[1:]
        return [1 + own.index(min(own))] + [0] * (self.n - 1)


_PAIR = InfoViews(AGENTS)
_PAIR_PARTNERS = (1, 0)


def package(state_obs: np.ndarray, info: np.ndarray, reasons: dict[str, str | None],
            failures: dict[str, str | None], *, obs_type: str, images: dict[str, np.ndarray], heading: float,
            overlap: float | list[float], weights, map_terms: dict[str, float] | None,
            map_info: dict[str, Any] | None, time: float, views: InfoViews | None = None) -> tuple[dict, dict, dict]:
    """``(observations, rewards, infos)`` of every agent. ``reasons``: each agent's termination
    reason (None while flying); ``failures``: each drone's own failure; ``overlap``: the term, or
    each agent's; ``map_terms``/``map_info``: the SfM task's (None without it); ``views``: the
    rig's (:class:`InfoViews`; default two drones)."""
    views = views or _PAIR
    rig = views.n > 2
    if rig:
        base, leader_yaw, distances, slots = views.scalars(info)
        partners, overlaps = views.partners(distances), overlap
    else:  # the pair's hot path: one unpacking (InfoViews.scalars' order)
        f0, a0, s0, f1, a1, s1, r0, r1, distance, leader_yaw, dy = info[views.first:].tolist()
        base, distances, slots = ((f0, a0, s0, r0), (f1, a1, s1, r1)), (distance, distance), (dy, dy)
        partners, overlaps = _PAIR_PARTNERS, (overlap, overlap)
    accel = info[views.acceleration]
    obs, rewards, infos = {}, {}, {}
    states = views.states
    for k, (agent, own, euler, ref, ref_vel) in enumerate(views.rows):
        if obs_type == "state":
            obs[agent] = state_obs[k]
        elif obs_type == "rgb":  # a copy: callers keep what they are given
            obs[agent] = images[agent].copy()
        else:
            obs[agent] = {"state": state_obs[k], "rgb": images[agent].copy()}
        reason = reasons[agent]
        formation, attitude, safety, reward = base[k]
        terms = {"formation": formation, "attitude": attitude, "overlap": overlaps[k], "safety": safety}
        if reason is not None and reason != "partner_terminated":
            terms["safety"] = safety - 1.0  # safety_term(True, ...)
            reward = None
        if map_terms is not None:
            terms.update(map_terms)
            if any(map_terms.values()):  # zero map terms add exactly nothing to the kernel's sum
                reward = None
        rewards[agent] = weights.total(terms) if reward is None else reward
        other = states[partners[k]]
        infos[agent] = {
            "position": info[own["position"]], "quaternion": info[own["quaternion"]],
            "velocity": info[own["velocity"]], "angular_velocity": info[own["angular_velocity"]],
            "euler": info[euler],
            "reference": {"position": info[ref], "velocity": info[ref_vel],
                          "acceleration": accel, "yaw": heading if k == 0 else leader_yaw},
            "partner": {"position": info[other["position"]], "quaternion": info[other["quaternion"]],
                        "velocity": info[other["velocity"]], "angular_velocity": info[other["angular_velocity"]]},
            "reward_terms": terms, "termination_reason": reason, "failures": dict(failures),
            "overlap": overlaps[k], "baseline": distances[k], "baseline_reference": slots[k], "time": time,
        }
        if rig:
            infos[agent]["partner"]["agent"] = views.agents[partners[k]]
            if k == 0:  # the leader of a rig also sees every follower (what a centralized planner needs)
                infos[agent]["followers"] = {
                    f: {name: info[states[j][name]] for name in ("position", "quaternion", "velocity",
                                                                  "angular_velocity")}
                    for j, f in enumerate(views.agents[1:], start=1)}
        if map_info is not None:
            infos[agent]["map"] = dict(map_info)
    return obs, rewards, infos
