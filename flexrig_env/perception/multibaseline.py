"""A rig's keyframe points seen by every camera: the multi-baseline step of N-camera SfM (issue 20).

A rig of a leader and k followers runs one pipeline per leader-follower pair (:mod:`.pipeline`),
all keyframing on the leader's images. Each pair's points are triangulated over its own baseline
only: over the short one a far point's depth is imprecise, over the long one matching is harder.
Multi-baseline stereo (Okutomi and Kanade, 1993) uses them together. Here every feature point a
pair is about to merge is looked for in the other followers' images of the same instant: it is
projected there (the pair's point and that follower's relative pose, odometry's corrected by
its own pipeline's bias estimate) and the leader's patch is followed from the leader image to the
prediction by Lucas-Kanade (as the pairs' own sub-pixel step, :func:`.features.refine_subpixel`),
with a forward-backward check. The short baseline makes the prediction good to a fraction of a
pixel; the long one then fixes the depth. The point is triangulated from every view that found it
and refined by Gauss-Newton on its summed reprojection error (:func:`.multiview.triangulate_views`,
the cameras held), and replaces the pair's point when it fits every view.

Views are chosen by their angle to the leader's ray (at most ``max_angle_deg``, as MVS view
selection does, Goesele et al. 2007): a patch seen 20 degrees apart or more is foreshortened
enough to bias the following. A point that a chosen view should see (inside its image) but where
it is not found, or found where it does not fit, is occluded there or mismatched in its pair: it
is left out (multi-view consistency). On the paper's path (20 s, seed 0) those points' median
error at 8-10 m was 3.1 cm, the three-view points' 0.9 cm.

The pairs share the leader's keypoints (one detector on one image), so a point two pairs both
matched is one leader keypoint: the first pair to merge it owns it, and the others leave it out
(a pair that left the point out, unconfirmed, does not own it: another pair's match of it may be
the right one).

Views are used only from pipelines whose bias estimate has settled (a young estimate is off by up
to a tenth of a degree: 7 cm at 9 m over 2 m). Each pipeline's provisional keyframes, merged
before its estimate settled, wait until every pipeline's has (:attr:`RigViews.settled`): they are
merged again then and go through this step with every view.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import cv2
import numpy as np

from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.dense import DenseCloud
from flexrig_env.perception.features import SUBPIXEL_LK
from flexrig_env.perception.multiview import triangulate_views
from flexrig_env.perception.stereo import PairReconstruction
from flexrig_env.perception.twoview import undistort


# The pairs' own sub-pixel step, with a wider window and no pyramid (the prediction is within a
# pixel or two): on the paper's path (20 s, seed 0) the rig's three-view points at 8-10 m had a
# median error of 1.08 cm with the pairs' 11 px window over two levels, 0.90 cm with this one.
FOLLOW_LK = dict(SUBPIXEL_LK, winSize=(15, 15), maxLevel=0)


@dataclass
class _Frame:
    """One camera tick of the rig: each camera's grey image (0 the leader, j follower j) and each
    follower's relative pose from odometry with the baseline its pipeline was given."""

    grays: dict[int, np.ndarray]
    odometry: dict[int, tuple[np.ndarray, np.ndarray, float]]
    owner: dict[bytes, int] = field(default_factory=dict)  # leader keypoint -> the pipeline that merged it


class RigViews:
    """The multi-baseline step of a rig's pipelines (``pipelines[j - 1]`` pairs the leader with
    follower j): installed as each pipeline's ``views`` hook, it is called with every keyframe
    cloud about to be merged and returns the cloud to merge instead.

    Args:
        K, dist: the cameras' intrinsics and distortion (one model for all).
        pipelines: the rig's pipelines, in follower order.
        max_rms_px: a multi-view point is kept when its RMS reprojection error over its views is
            at most this, and ...
        max_residual_px: ... its error in each view at most this (px).
        max_shift_px: how far (px) the followed point may end from its prediction.
        fb_px: forward-backward tolerance of the following (px).
        max_angle_deg: a further camera is looked in for a point it sees at most this far from the
            leader's ray to it.
        drop_unconfirmed: leave out a point a chosen camera should have found and did not (False:
            keep the pair's point).
        dense_step: the block-matched points too (:meth:`dense`), not only the features. Off by
            default: on the paper's path (20 s, seed 0) it took the points merged at 6-8 m from
            1.11 to 0.91 cm, but the map's completeness from 0.70 to 0.63 (the points it left out)
            or, keeping those, the map's median from 1.22 to 1.27 cm (the matcher's grid pixels
            are poorer to follow than corners).
    """

    def __init__(self, K: np.ndarray, dist: np.ndarray | None, pipelines: list, max_rms_px: float = 1.0,
                 max_residual_px: float = 2.0, max_shift_px: float = 3.0, fb_px: float = 0.5,
                 max_angle_deg: float = 20.0, drop_unconfirmed: bool = True, dense_step: bool = False) -> None:
        for name, value in (("max_rms_px", max_rms_px), ("max_residual_px", max_residual_px),
                            ("max_shift_px", max_shift_px), ("fb_px", fb_px), ("max_angle_deg", max_angle_deg)):
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        self.K = np.asarray(K, dtype=float)
        self.dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=float)
        self.pipelines = list(pipelines)
        self.max_rms_px, self.max_residual_px = float(max_rms_px), float(max_residual_px)
        self.max_shift_px, self.fb_px = float(max_shift_px), float(fb_px)
        self.max_angle_deg, self.drop_unconfirmed = float(max_angle_deg), bool(drop_unconfirmed)
        self.dense_step = bool(dense_step)
        self.unconfirmed = 0  # points left out: another camera should have found them and did not
        self._frames: dict[int, _Frame] = {}
        # points merged through this step, by how many cameras triangulated them (features, block-matched)
        self.points_seen: dict[int, int] = {}
        self.dense_points_seen: dict[int, int] = {}
        for p in self.pipelines:
            p.views = self

    @property
    def settled(self) -> bool:
        """Every pipeline's bias estimate has settled: each pair's provisional keyframes wait for it
        (up to ``rotation_window`` of them) so that they are merged again with every view."""
        return all(p.settled for p in self.pipelines)

    def record(self, frame: int, images: dict[int, np.ndarray], poses: dict[int, CameraPose],
               baselines: dict[int, float]) -> None:
        """This tick's frame (its index in every pipeline's sequence): RGB ``images`` and odometry's
        camera ``poses`` by camera (0 the leader), the ``baselines`` given to each follower's pair.
        A camera whose frame was lost is left out; so is one whose pose is unusable."""
        grays = {c: cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) for c, img in images.items()}
        lead = poses[0]
        odometry = {}
        for c, pose in poses.items():
            # x_c = R x_leader + t: R = R_c^T R_l, t = R_c^T (c_l - c_c)
            if c and c in baselines and pose.reason() is None and lead.reason() is None:
                odometry[c] = (pose.rotation.T @ lead.rotation, pose.rotation.T @ (lead.position - pose.position),
                               float(baselines[c]))
        self._frames[frame] = _Frame(grays, odometry)

    def finish(self, frame: int) -> None:
        """The tick of ``frame`` is over: its images are kept only while a keyframe of it may still
        be merged again (a provisional one)."""
        needed = {f for p in self.pipelines for f in p.provisional_frames}
        for f in [f for f in self._frames if f not in needed]:
            del self._frames[f]

    def __call__(self, pipeline, rec: PairReconstruction, left_pose: CameraPose) -> PairReconstruction:
        """A pair's feature cloud about to be merged: the cloud to merge instead."""
        data = self._frames.get(rec.frame)
        if data is None or rec.observations is None or not len(rec.points):
            return rec
        index = self.pipelines.index(pipeline)
        y1, y2 = rec.observations
        keys = [row.tobytes() for row in np.ascontiguousarray(y1, dtype=np.float64)]
        keep = np.array([data.owner.get(k, index) == index for k in keys], dtype=bool)
        y1, y2 = y1[keep], y2[keep]
        points, views, confirmed, others = self._all_views(data, index, y1, y2, rec.R, rec.t, rec.points[keep],
                                                           left_pose)
        for k in np.flatnonzero(keep)[confirmed]:  # merged by this pair: another pair's match is left out
            data.owner[keys[k]] = index
        self._count(views, confirmed)
        return dataclasses.replace(rec, points=points[confirmed], colors=rec.colors[keep][confirmed],
                                   observations=(y1[confirmed], y2[confirmed]), views=views[confirmed],
                                   other_views={c: x[confirmed] for c, x in others.items()})

    def dense(self, pipeline, rec: PairReconstruction, cloud: DenseCloud, left_pose: CameraPose) -> DenseCloud:
        """A pair's block-matched cloud (made with ``rec``'s pose) about to be merged: the cloud to
        merge instead. Its points come from the pair's rectified grid, not the leader's keypoints, so
        two pairs' dense points are not the same points and each pair merges its own."""
        data = self._frames.get(rec.frame)
        if data is None or cloud.rays is None or not len(cloud):
            return cloud
        index = self.pipelines.index(pipeline)
        r1, r2 = cloud.rays
        points, views, confirmed, _ = self._all_views(data, index, r1[:, :2] / r1[:, 2:3], r2[:, :2] / r2[:, 2:3],
                                                      rec.R, rec.t, cloud.points, left_pose)
        self._count(views, confirmed, dense=True)
        return dataclasses.replace(cloud, points=points[confirmed], colors=cloud.colors[confirmed],
                                   rays=(r1[confirmed], r2[confirmed]))

    def _count(self, views: np.ndarray, confirmed: np.ndarray, dense: bool = False) -> None:
        tally = self.dense_points_seen if dense else self.points_seen
        for k, count in zip(*np.unique(views[confirmed], return_counts=True)):
            tally[int(k)] = tally.get(int(k), 0) + int(count)
        self.unconfirmed += int((~confirmed).sum())

    def _all_views(self, data: _Frame, index: int, y1: np.ndarray, y2: np.ndarray, R_pair: np.ndarray,
                   t_pair: np.ndarray, points: np.ndarray, left_pose: CameraPose) -> tuple[np.ndarray, ...]:
        """Pair ``index``'s points (world, N x 3) with their normalised coordinates in the leader's
        and its follower's image, looked for in every other settled follower's: the points (each
        triangulated from every view that found it, where that fits), how many views made each,
        which are kept (all, or with ``drop_unconfirmed`` those no chosen view missed), and per
        further camera the normalised coordinates each point was triangulated with there (NaN:
        not with that camera)."""
        n = len(y1)
        projections = [np.hstack([np.eye(3), np.zeros((3, 1))]), np.hstack([R_pair, t_pair.reshape(3, 1)])]
        observations, seen, cameras = [y1, y2], [np.ones(n, bool), np.ones(n, bool)], []
        expected = np.zeros(n, dtype=bool)  # a further camera should have found the point
        missed = np.zeros(n, dtype=bool)  # ... and one of them did not
        cam = left_pose.world_to_camera(points)
        start = self._pixels(y1)
        for c, (R_odo, t_odo, baseline) in sorted(data.odometry.items()):
            other = self.pipelines[c - 1]
            if c == index + 1 or c not in data.grays or not other.settled:
                continue
            R, t = other.corrected_odometry((R_odo, t_odo), baseline)
            if not (np.isfinite(R).all() and np.isfinite(t).all()):
                continue
            usable, found, x = self._follow(data.grays[0], data.grays[c], start, cam, R, t)
            projections.append(np.hstack([R, t.reshape(3, 1)]))
            observations.append(x)
            seen.append(found)
            cameras.append(c)
            expected |= usable
            missed |= usable & ~found
        views = np.full(n, 2)
        fits = np.zeros(n, dtype=bool)
        mask = np.array(seen)
        more = mask[2:].any(axis=0) if len(mask) > 2 else np.zeros(n, dtype=bool)
        if more.any():
            obs = np.array(observations)[:, more]
            tri = triangulate_views(projections, obs, mask[:, more])
            good = tri.valid & (tri.rms <= self.max_rms_px / self.K[0, 0])
            good &= self._worst_residual(projections, obs, mask[:, more], tri.points) <= (
                self.max_residual_px / self.K[0, 0])
            rows = np.flatnonzero(more)[good]
            points = points.copy()
            points[rows] = tri.points[good] @ left_pose.rotation.T + left_pose.position
            views[rows] = tri.views[good]
            fits[rows] = True
        # A point another camera should see but that is not found there, or found where it does not fit,
        # is occluded there or mismatched in its pair: left out (multi-view consistency).
        confirmed = ~missed & (fits | ~expected) if self.drop_unconfirmed else np.ones(n, dtype=bool)
        others = {c: np.where((fits & mask[2 + k])[:, None], observations[2 + k], np.nan)
                  for k, c in enumerate(cameras)}
        return points, views, confirmed, others

    def _pixels(self, x: np.ndarray) -> np.ndarray:
        """Normalised coordinates (N, 2) to the image's (distorted) pixels (N, 2)."""
        if not len(x):
            return np.zeros((0, 2))
        rays = np.hstack([x, np.ones((len(x), 1))])
        uv, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def _follow(self, gray0: np.ndarray, gray1: np.ndarray, start: np.ndarray, cam: np.ndarray, R: np.ndarray,
                t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The leader's pixels ``start`` of the points ``cam`` (the leader camera's frame) followed into
        another camera's image (``x_other = R x_leader + t``) from their predicted positions: which
        points it should see (in front, inside its image, seen at most ``max_angle_deg`` apart from
        the leader's ray), which it found, and their normalised coordinates there (NaN where not)."""
        n = len(start)
        other = cam @ R.T + t
        centre = -R.T @ t  # the other camera's centre in the leader's frame
        with np.errstate(invalid="ignore", divide="ignore"):
            cosine = np.einsum("ij,ij->i", cam, cam - centre) / (
                np.linalg.norm(cam, axis=1) * np.linalg.norm(cam - centre, axis=1))
        front = (other[:, 2] > 1e-6) & (cosine >= np.cos(np.radians(self.max_angle_deg)))
        predicted = np.full((n, 2), -1e6)
        if front.any():
            uv, _ = cv2.projectPoints(other[front], np.zeros(3), np.zeros(3), self.K, self.dist)
            predicted[front] = uv.reshape(-1, 2)
        h, w = gray1.shape
        margin = FOLLOW_LK["winSize"][0]
        usable = front & (predicted[:, 0] >= margin) & (predicted[:, 0] < w - margin) & (
            predicted[:, 1] >= margin) & (predicted[:, 1] < h - margin)
        found = np.zeros(n, dtype=bool)
        x = np.full((n, 2), np.nan)
        if not usable.any():
            return usable, found, x
        p0 = np.ascontiguousarray(start[usable], dtype=np.float32).reshape(-1, 1, 2)
        guess = np.ascontiguousarray(predicted[usable], dtype=np.float32).reshape(-1, 1, 2)
        moved, status, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, p0, guess.copy(), **FOLLOW_LK)
        back, status_b, _ = cv2.calcOpticalFlowPyrLK(gray1, gray0, moved, p0.copy(), **FOLLOW_LK)
        moved, back = moved.reshape(-1, 2).astype(float), back.reshape(-1, 2).astype(float)
        ok = (status.ravel() == 1) & (status_b.ravel() == 1)
        ok &= np.linalg.norm(back - p0.reshape(-1, 2), axis=1) < self.fb_px
        ok &= np.linalg.norm(moved - guess.reshape(-1, 2), axis=1) < self.max_shift_px
        rows = np.flatnonzero(usable)[ok]
        found[rows] = True
        x[rows] = undistort(moved[ok], self.K, self.dist)
        return usable, found, x

    @staticmethod
    def _worst_residual(projections: list[np.ndarray], x: np.ndarray, seen: np.ndarray,
                        points: np.ndarray) -> np.ndarray:
        """Each point's largest reprojection error (normalised) over the views that saw it (inf where NaN)."""
        P = np.asarray(projections)
        h = np.einsum("vij,nj->vni", P[:, :, :3], np.nan_to_num(points)) + P[:, None, :, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.linalg.norm(h[..., :2] / h[..., 2:3] - np.where(seen[..., None], x, 0.0), axis=2)
        r = np.where(seen, r, 0.0)
        worst = r.max(axis=0)
        return np.where(np.isfinite(worst) & np.isfinite(points).all(axis=1), worst, np.inf)
