"""A keyframe pair's relative pose from its images and odometry (:class:`~.pipeline.SfMPipeline`'s fusion).

Odometry's relative attitude between the two cameras is precise in its changes but carries a
slowly varying bias; each keyframe pair's images measure that bias (their two-view rotation
against odometry's) and so does the leader camera's own motion between keyframes
(:mod:`.motion_bias`, preferred: 0.01 degrees a measurement where the two-view rotation gives
0.1-0.15). :class:`BiasWindow` holds the recent measurements and their robust mean;
:func:`fuse` re-adjusts a keyframe with its rotation held near odometry's, corrected by it.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from flexrig_env.perception.bundle import rotation_matrix
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.stereo import PairReconstruction, structure

POSITION_WEIGHT = 100.0  # per metre, as rotation_weight per radian: odometry's relative position held


def robust_mean(vectors: np.ndarray, k: float = 3.0, floor: float = np.radians(0.05)) -> np.ndarray:
    """Mean of the rows (N, 3) within ``k`` median absolute deviations (at least ``floor``) of their
    component-wise median: a two-view solution that passed the odometry gate but sits a degree or
    two off (one of the 5-point problem's near-ambiguous minima) must not drag the estimate."""
    med = np.median(vectors, axis=0)
    dist = np.linalg.norm(vectors - med, axis=1)
    keep = dist <= max(k * 1.4826 * float(np.median(dist)), floor)
    return vectors[keep].mean(axis=0)


def scaled(t: np.ndarray, baseline: float) -> np.ndarray:
    """``t`` scaled to length ``baseline`` (the pair's metric scale comes from odometry's baseline)."""
    return t * (baseline / max(float(np.linalg.norm(t)), 1e-12))


class BiasWindow:
    """The last ``window`` measurements of odometry's relative-attitude bias (rotation vectors), from
    the images' two-view rotations (``two_view``) and from the leader's motion (``motion``), and
    their estimate: the robust mean of the motion measurements, else of the two-view ones."""

    def __init__(self, window: int, settle: int) -> None:
        self.two_view: deque[np.ndarray] = deque(maxlen=max(window, 1))
        self.motion: deque[np.ndarray] = deque(maxlen=max(window, 1))
        self.settle = min(settle, window)

    def estimate(self) -> np.ndarray | None:
        """The current estimate of the bias (rotation vector), or None before any measurement."""
        if self.motion:
            return robust_mean(np.array(self.motion))
        return robust_mean(np.array(self.two_view)) if self.two_view else None

    @property
    def settled(self) -> bool:
        """Enough measurements by either estimator for the estimate to settle."""
        return max(len(self.motion), len(self.two_view)) >= self.settle

    def corrected(self, odometry: tuple[np.ndarray, np.ndarray], baseline: float) -> tuple[np.ndarray, np.ndarray]:
        """Odometry's relative pose ``(R, t)`` corrected by the current estimate (none yet: odometry's
        own), ``t`` scaled to ``baseline``: the pose :func:`fuse` holds a keyframe near."""
        R_odo, t_odo = odometry
        correction = np.eye(3) if (bias := self.estimate()) is None else rotation_matrix(bias)
        return correction @ R_odo, scaled(correction @ t_odo, baseline)


def fuse(rec: PairReconstruction, odometry: tuple[np.ndarray, np.ndarray], baseline: float, left_pose: CameraPose,
         K: np.ndarray, relative_pose: str, corrected: tuple[np.ndarray, np.ndarray],
         rotation_weight: float) -> PairReconstruction:
    """Re-adjust keyframe ``rec`` with its rotation held near ``corrected`` (odometry's pose
    corrected by the bias estimate; its rotation held at ``rotation_weight`` per radian),
    starting from the images' translation or, when that fails (the images' solution can sit
    degrees off and then fits no held rotation), from the corrected one. ``fused`` False on the
    result when neither fits and the images' own adjustment is kept; with
    ``"odometry_position"`` only the corrected translation is tried, with the right camera's
    centre held at odometry's (``POSITION_WEIGHT`` per metre), and a failed result (``ok``
    False, its reason) comes back when it does not fit. With ``relative_pose="odometry"`` the
    points are triangulated with odometry's pose as given (a failed result, ``ok`` False, when
    too few fit it)."""
    y1, y2 = rec.observations
    if relative_pose == "odometry":  # odometry's pose as given: nothing estimated, nothing corrected
        R_odo, t_odo = odometry
        fused = structure(y1, y2, rec.colors, R_odo, scaled(t_odo, baseline), baseline, K, left_pose, adjust=False)
        if not fused.ok:  # no fallback to the images' pose: the map holds odometry's poses only
            fused.reason = f"odometry's relative pose: {fused.reason}"
        fused.two_view_R, fused.fused = rec.R, fused.ok
    else:
        R_fused, t_fused = corrected
        # From the images' translation, else from odometry's; with "odometry_position", from
        # odometry's and held at its relative position (the correction turns R and t together:
        # -R_fused^T t_fused is odometry's centre), the images' direction not tried.
        held = relative_pose == "odometry_position"
        centre = (-R_fused.T @ t_fused, POSITION_WEIGHT) if held else None
        for t_start in (t_fused,) if held else (rec.t, t_fused):
            fused = structure(y1, y2, rec.colors, R_fused, t_start, baseline, K, left_pose,
                              rotation_prior=(R_fused, rotation_weight), centre_prior=centre)
            if fused.ok:
                fused.two_view_R, fused.fused = rec.R, True
                break
        else:
            if held:  # no fallback to the images' direction: the map holds odometry's only
                fused.reason = f"odometry's relative position: {fused.reason}"
                return fused
            # keep the images' own adjustment
            fused = structure(y1, y2, rec.colors, rec.R, rec.t, baseline, K, left_pose)
            if not fused.ok:
                return rec
    fused.matches, fused.inliers, fused.from_odometry, fused.frame = (rec.matches, rec.inliers,
                                                                      rec.from_odometry, rec.frame)
    return fused
