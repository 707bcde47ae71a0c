"""The leader's reference path of a scenario, evaluated (the hot path of the env's Python step).

:class:`PathEvaluator` computes a :class:`~flexrig_env.scenario.PathSpec`'s position, velocity and
acceleration at any times, with its constants computed once; ``Scenario.reference`` and the
env's step both use it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from flexrig_env.scenario import Scenario


class PathEvaluator:
    """The leader's reference path of one scenario, with its constants computed once (hot path)."""

    def __init__(self, scenario: Scenario) -> None:
        p = scenario.path
        self.kind = p.kind
        self.heading = p.heading
        self.start = np.asarray(scenario.initial.leader.position, dtype=float)
        self.forward = np.array([math.cos(p.heading), math.sin(p.heading), 0.0])
        self.left = np.array([-math.sin(p.heading), math.cos(p.heading), 0.0])
        self.side = self.left if p.axis == "lateral" else np.array([0.0, 0.0, 1.0])
        self.speed, self.amplitude = p.speed, p.amplitude
        self.omega = 2.0 * math.pi / p.period
        self.radius = p.radius
        self._constants = (tuple(self.start.tolist()), tuple(self.forward.tolist()), tuple(self.side.tolist()))
        if p.kind in ("waypoints", "lawnmower"):
            if p.kind == "waypoints":
                offsets = [np.asarray(w, dtype=float) for w in p.waypoints]
            else:
                offsets, at = [], np.zeros(3)
                for lane in range(p.lanes):
                    at = at + (1 if lane % 2 == 0 else -1) * p.lane_length * self.forward
                    offsets.append(at.copy())
                    if lane < p.lanes - 1:
                        at = at - p.lane_spacing * self.left
                        offsets.append(at.copy())
            self._nodes = np.vstack([self.start] + [self.start + o for o in offsets])
            seg = np.diff(self._nodes, axis=0)
            self._seg_len = np.linalg.norm(seg, axis=1)
            self._seg_dir = seg / np.maximum(self._seg_len[:, None], 1e-12)
            self._seg_t = np.concatenate([[0.0], np.cumsum(self._seg_len / max(p.speed, 1e-12))])

    def __call__(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        tt = np.asarray(t, dtype=float)[..., None]
        if self.kind == "circle":
            w = self.speed / self.radius
            s, c = np.sin(w * tt), np.cos(w * tt)
            r, f, left = self.radius, self.forward, self.left
            pos = self.start + r * left + r * (f * s - left * c)
            vel = r * w * (f * c + left * s)
            acc = r * w * w * (-f * s + left * c)
            return pos, vel, acc, self.heading
        if self.kind in ("waypoints", "lawnmower"):
            flat = np.asarray(t, dtype=float).ravel()  # times of any shape, one per row
            k = np.clip(np.searchsorted(self._seg_t, flat, side="right") - 1, 0, len(self._seg_len) - 1)
            done = flat >= self._seg_t[-1]
            along = np.minimum(flat - self._seg_t[k], self._seg_len[k] / max(self.speed, 1e-12)) * self.speed
            pos = self._nodes[k] + self._seg_dir[k] * along[:, None]
            pos[done] = self._nodes[-1]
            vel = self._seg_dir[k] * self.speed
            vel[done] = 0.0
            acc = np.zeros_like(pos)
            shape = np.shape(t) + (3,)
            return pos.reshape(shape), vel.reshape(shape), acc.reshape(shape), self.heading
        s, c = np.sin(self.omega * tt), np.cos(self.omega * tt)
        a, w = self.amplitude, self.omega
        pos = self.start + self.forward * (self.speed * tt) + self.side * (a * s)
        vel = self.forward * self.speed + self.side * (a * w * c)
        acc = self.side * (-a * w * w * s)
        return pos, vel, acc, self.heading

    def sample(self, t: float, horizons: tuple[float, ...]) -> tuple[list[list[float]], list[float], list[float]]:
        """Pure-Python evaluation for the env's hot path: positions at ``t + h`` for each horizon,
        and the velocity and acceleration at ``t``, as lists."""
        if self.kind != "sinusoid":
            pos, vel, acc, _ = self(t + np.asarray(horizons))
            return pos.tolist(), vel[0].tolist(), acc[0].tolist()
        (sx, sy, sz), (fx, fy, fz), (ux, uy, uz) = self._constants
        v, a, w = self.speed, self.amplitude, self.omega
        positions = []
        for h in horizons:
            th = t + h
            d, o = v * th, a * math.sin(w * th)
            positions.append([sx + fx * d + ux * o, sy + fy * d + uy * o, sz + fz * d + uz * o])
        c, sn = a * w * math.cos(w * t), -a * w * w * math.sin(w * t)
        return positions, [fx * v + ux * c, fy * v + uy * c, fz * v + uz * c], [ux * sn, uy * sn, uz * sn]
