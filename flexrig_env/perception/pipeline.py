"""The flexible-stereo SfM loop (the paper's Algorithm 2): track, keyframe, reconstruct, register.

Frames arrive synchronised from the two cameras with odometry (the left camera's pose and the
baseline length). Features of the last keyframe's left image are tracked through the following
left frames with pyramidal Lucas-Kanade optical flow; when fewer than ``keyframe_ratio`` of them
survive, the pair becomes a new keyframe: features are detected and matched across the pair, the
relative pose, triangulation and bundle adjustment give a cloud (:mod:`.stereo`), which is aligned
to the global map with ICP and merged (:mod:`.map`). Perception consumes frames, intrinsics and
odometry only, so it runs on recorded images as well as inside the env.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.features import check_image
from flexrig_env.perception.map import VoxelMap
from flexrig_env.perception.stereo import PairReconstruction, reconstruct_pair

FB_TOLERANCE = 0.5  # px
LK_PARAMS = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


@dataclass
class FrameResult:
    """What one frame pair did: tracked features, whether it became a keyframe, and why not."""

    keyframe: bool
    reason: str | None
    tracked: int
    new_voxels: int = 0
    map_points: int = 0
    matches: int = 0
    inliers: int = 0
    seconds: float = 0.0
    reconstruction: PairReconstruction | None = None


class SfMPipeline:
    """Holds the map and the keyframe state; :meth:`process` takes one synchronised pair.

    Args:
        K, dist: intrinsics and distortion of both cameras.
        voxel_size: map resolution (m).
        keyframe_ratio: a new keyframe when fewer than this fraction of tracked features survive
            (the paper's criterion; tracks must pass a forward-backward check).
        max_interval: a new keyframe after this many frames at the latest (20: 1 s at 20 Hz), so
            that a slow, smooth flight still adds to the map.
        max_depth: points farther from the left camera are not mapped (m): over a ~1 m baseline
            their depth error grows as z^2.
        icp: align each keyframe cloud to the map before merging.
    """

    def __init__(self, K: np.ndarray, dist: np.ndarray | None = None, voxel_size: float = 0.05,
                 keyframe_ratio: float = 0.6, max_interval: int = 20, max_depth: float = 12.0, n_features: int = 2000,
                 icp: bool = True) -> None:
        self.K = np.asarray(K, dtype=float)
        self.dist = None if dist is None else np.asarray(dist, dtype=float)
        self.map = VoxelMap(voxel_size)
        self.keyframe_ratio = keyframe_ratio
        self.max_interval = max_interval
        self.max_depth = max_depth
        self.n_features = n_features
        self.icp = icp
        self.keyframes = 0
        self._gray: np.ndarray | None = None
        self._track: np.ndarray | None = None
        self._track_start = 0
        self._since = 0

    def process(self, left: np.ndarray, right: np.ndarray, left_pose: CameraPose, baseline: float,
                right_pose: CameraPose | None = None) -> FrameResult:
        """One synchronised pair with odometry: the left camera's pose, the baseline length, and
        optionally the right camera's pose (then used to reject degenerate two-view solutions)."""
        start = time.perf_counter()
        reason = check_image(left) or check_image(right)
        if reason is not None:
            return FrameResult(False, f"frame skipped: {reason}", 0, map_points=len(self.map))
        gray = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
        tracked = self._track_features(gray)
        self._since += 1
        if (self._track is not None and tracked >= self.keyframe_ratio * self._track_start
                and self._since < self.max_interval):
            return FrameResult(False, None, tracked, map_points=len(self.map), seconds=time.perf_counter() - start)
        expected = None
        if right_pose is not None:  # x_right = R x_left + t: t = R_r^T (c_l - c_r), a unit vector
            d = right_pose.rotation.T @ (left_pose.position - right_pose.position)
            expected = d / max(np.linalg.norm(d), 1e-12)
        rec = reconstruct_pair(left, right, self.K, self.dist, baseline, left_pose, n_features=self.n_features,
                               expected_direction=expected)
        self._start_tracking(gray)
        self._since = 0
        if not rec.ok:
            return FrameResult(False, rec.reason, tracked, map_points=len(self.map), matches=rec.matches,
                               inliers=rec.inliers, seconds=time.perf_counter() - start, reconstruction=rec)
        depth = (rec.points - left_pose.position) @ left_pose.rotation[:, 2]
        near = depth <= self.max_depth
        stats = self.map.integrate(rec.points[near], rec.colors[near], icp=self.icp)
        self.keyframes += 1
        return FrameResult(True, None, tracked, stats.voxels_added, len(self.map), rec.matches, rec.inliers,
                           time.perf_counter() - start, rec)

    def _start_tracking(self, gray: np.ndarray) -> None:
        corners = cv2.goodFeaturesToTrack(gray, maxCorners=500, qualityLevel=0.01, minDistance=8)
        self._track = None if corners is None else corners.astype(np.float32)
        self._track_start = 0 if corners is None else len(corners)
        self._gray = gray

    def _track_features(self, gray: np.ndarray) -> int:
        if self._track is None or self._gray is None or len(self._track) == 0 or self._gray.shape != gray.shape:
            return 0
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(self._gray, gray, self._track, None, **LK_PARAMS)
        back, status_b, _ = cv2.calcOpticalFlowPyrLK(gray, self._gray, nxt, None, **LK_PARAMS)
        # Forward-backward check: a track that does not lead back to where it started is lost.
        fb = np.linalg.norm((back - self._track).reshape(-1, 2), axis=1)
        h, w = gray.shape
        p = nxt.reshape(-1, 2)
        inside = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        ok = (status.ravel() == 1) & (status_b.ravel() == 1) & (fb < FB_TOLERANCE) & inside
        self._track = nxt[ok].reshape(-1, 1, 2)
        self._gray = gray
        return int(ok.sum())
