"""The env's map terms: the SfM pipeline run on the onboard images, gated by the formation, turned into rewards.

With ``perception="sfm"`` the env hands every camera tick to :meth:`SfMTask.camera_tick`. The
pipeline runs once the drones fly in formation (the paper activates the sensor then) with odometry
as the paper's external scale source, made explicit: the true camera poses, the baseline length
perturbed by ``odometry_noise``. It yields the ``coverage`` and ``match_overlap`` reward terms and
the ``infos[agent]["map"]`` summary.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flexrig_env.perception.pipeline import SfMPipeline

# New map voxels in one keyframe that earn the full coverage term: on the paper's flight a keyframe
# adds about 480 on average (features and block matching, merged along rays), the first ones
# several thousand.
COVERAGE_VOXELS = 1000
MAP_TERMS = ("coverage", "match_overlap")


def map_returns(sfm: SfMTask | None, predicted) -> tuple[dict[str, float] | None, dict[str, Any] | None]:
    """The map's reward terms and ``infos[agent]["map"]``: the SfM's with ``perception="sfm"`` (the
    prediction beside it under ``"predicted"``), the prediction's with ``"predicted"``, None without."""
    if sfm is not None:
        info = sfm.info if predicted is None else {**sfm.info, "predicted": predicted.info}
        return sfm.terms, info
    if predicted is not None:
        return predicted.terms, predicted.info
    return None, None


class SfMTask:
    """The SfM pipeline of one env (``pipeline``, new at every :meth:`reset`), its reward terms
    (``terms``) and its map summary (``info``)."""

    def __init__(self, K: np.ndarray, dist: np.ndarray) -> None:
        self.K, self.dist = K, dist
        self.pipeline: SfMPipeline | None = None
        self.terms = dict.fromkeys(MAP_TERMS, 0.0)
        self.info: dict[str, Any] = {}

    def reset(self) -> None:
        self.pipeline = SfMPipeline(self.K, self.dist)
        self.terms = dict.fromkeys(MAP_TERMS, 0.0)
        self.info = {"points": 0, "keyframes": 0, "last_reason": None, "match_overlap": 0.0}

    def camera_tick(self, sim, gate_open: bool, images: dict[str, np.ndarray], rng: np.random.Generator,
                    odometry_noise: float) -> None:
        """One camera tick: ``gate_open``: the follower in formation now
        (:func:`~flexrig_env.formation.formation_gate`); ``rng`` draws the odometry noise (the env's
        generator, so that an episode repeats from its seed)."""
        if not gate_open:
            self.terms = {"coverage": 0.0, "match_overlap": self.info["match_overlap"]}
            self.info.update({"last_reason": "waiting for formation", "keyframe": False, "new_voxels": 0})
            return
        pl, pf = sim.camera_pose("leader"), sim.camera_pose("follower")
        baseline = float(np.linalg.norm(pf.position - pl.position))
        if odometry_noise > 0:
            baseline = max(1e-3, baseline + float(rng.normal(0.0, odometry_noise)))
        sfm = self.pipeline
        res = sfm.process(images["leader"], images["follower"], pl, baseline, right_pose=pf)
        coverage = min(1.0, res.new_voxels / COVERAGE_VOXELS) if res.keyframe else 0.0
        if res.reconstruction is not None:
            self.info["match_overlap"] = min(1.0, res.inliers / max(1, sfm.n_features))
        self.terms = {"coverage": coverage, "match_overlap": self.info["match_overlap"]}
        self.info.update({"points": res.map_points, "keyframes": sfm.keyframes, "last_reason": res.reason,
                          "keyframe": res.keyframe, "new_voxels": res.new_voxels})
