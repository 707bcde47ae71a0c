"""The env's map terms predicted without rendering (``perception="predicted"``): :class:`PredictedTask`.

Like :class:`~flexrig_env.envs.sfm_task.SfMTask`, but no image is rendered and no pipeline runs:
at each camera tick with the gate open (the follower in formation, :func:`formation_gate`, the
SfM's own gate) the true camera poses go to :class:`~flexrig_env.perception.predicted.PredictedMap`,
which emulates the pipeline's keyframes and predicts, per 25 cm surface cell, the chance that the
SfM puts a point within 5 cm there. Deterministic: no randomness at all.
"""

from __future__ import annotations

import math
from typing import Any


from flexrig_env.formation import formation_gate  # noqa: F401 (the gate the env opens the map with)
from flexrig_env.perception.predicted import TOLERANCE, PredictedMap

# Newly covered cells in one tick that earn the full predicted_coverage term: on the paper's flight
# a keyframe covers about 100 expected cells (the first one several hundred).
COVERAGE_CELLS = 100.0
# Mean predicted |error| of a keyframe's points (m) at which predicted_error reaches 1 (its cap):
# the completeness tolerance.
ERROR_SCALE = TOLERANCE
PREDICTED_TERMS = ("predicted_coverage", "predicted_error")


class PredictedTask:
    """The predicted map of one env (``map``, cleared at every :meth:`reset`), its reward terms
    (``terms``) and its summary for ``infos[agent]["map"]`` (``info``).

    Terms, each in [0, 1], nonzero only at an emulated keyframe:

    - ``predicted_coverage``: expected newly covered cells / ``COVERAGE_CELLS``, at most 1;
    - ``predicted_error``: the mean predicted |error| (sigma sqrt(2/pi)) of the keyframe's points,
      weighted by their chance of being placed, / ``ERROR_SCALE``, at most 1 (a penalty: weight it
      negatively); 0 when nothing is seen.
    """

    def __init__(self, sim) -> None:
        self.map = PredictedMap(sim.model, sim.camera_model, sim.world)
        self.terms = dict.fromkeys(PREDICTED_TERMS, 0.0)
        self.info: dict[str, Any] = {}
        self.reset()

    def reset(self) -> None:
        self.map.reset()
        self.terms = dict.fromkeys(PREDICTED_TERMS, 0.0)
        self.info = self._info(keyframe=False, reason="waiting for formation")

    def camera_tick(self, sim, gate_open: bool, leader=None) -> None:
        """One camera tick; ``gate_open``: the env's gate (:func:`formation_gate`) now; ``leader``: the
        leader camera's pose now when the caller has it."""
        if not gate_open:
            self.terms = dict.fromkeys(PREDICTED_TERMS, 0.0)
            self.info = {**self.info, "keyframe": False, "last_reason": "waiting for formation"}
            return
        if leader is None:
            leader = sim.camera_pose("leader")
        if len(sim.agents) == 2:
            obs = self.map.tick(sim.data, leader, lambda: sim.camera_pose("follower"))
        else:  # a rig: every leader-follower pair at a keyframe, one after the other
            obs = self.map.tick(sim.data, leader, lambda: [sim.camera_pose(a) for a in sim.agents[1:]])
        if obs is None:  # between keyframes: the summary stands (recomputing it would cost more than the tick)
            self.terms = dict.fromkeys(PREDICTED_TERMS, 0.0)
            if self.info["keyframe"] or self.info["last_reason"] is not None:  # the env copies it out: shared
                self.info = {**self.info, "keyframe": False, "last_reason": None}
            return
        gained = self.map.last_gain
        pairs = obs if isinstance(obs, list) else [obs]
        weight = sum(float(o.p_point.sum()) for o in pairs if o.ok)
        error = sum(float((o.p_point * o.sigma).sum()) for o in pairs if o.ok) * math.sqrt(2.0 / math.pi) / weight \
            if weight > 0 else 0.0
        obs = next((o for o in pairs if o.ok), pairs[0])  # the keyframe maps when any pair does
        self.terms = {"predicted_coverage": min(1.0, max(0.0, gained) / COVERAGE_CELLS),
                      "predicted_error": min(1.0, error / ERROR_SCALE)}
        self.info = self._info(keyframe=obs.ok, reason=None if obs.ok else "too few shared cells")

    def _info(self, keyframe: bool, reason: str | None) -> dict[str, Any]:
        m = self.map
        return {"predicted_completeness": m.completeness(), "predicted_median_error": m.median_error(),
                "predicted_cells_covered": int(m.covered.sum()), "predicted_cells_seen": int(m.seen.sum()),
                "keyframes": m.keyframes, "keyframe": keyframe, "last_reason": reason}

    def summary(self) -> dict[str, Any]:
        """For a run's ``metrics.json`` under ``map.predicted`` (the README's SfM table's measure)."""
        m = self.map
        return {"cell_size": m.cell_size, "tolerance": TOLERANCE, "cells_stereo_seen": int(m.seen.sum()),
                "cells_covered": int(m.covered.sum()), "expected_cells_covered": float((1 - m.uncovered[m.seen]).sum()),
                "of_stereo_seen_cells": m.completeness(), "median_error": m.median_error(),
                "keyframes": m.keyframes, "failed_keyframes": m.failed_keyframes}
