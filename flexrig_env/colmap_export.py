"""A flight's images and poses in COLMAP's text format (``flexrig fly --export colmap``).

:class:`ColmapExport` watches an env with ``perception="sfm"`` step by step and, at each SfM
keyframe (or at ``rate`` Hz of camera ticks), keeps every onboard image as PNG with three poses
per image; :meth:`ColmapExport.write` then writes ``colmap/``::

    images/000123_leader.png, 000123_follower.png   every camera at camera tick 123 (the tick first:
                                                    in name order the cameras interleave, as
                                                    COLMAP's sequential matcher pairs them; a rig's
                                                    followers are follower_1 .. follower_k)
    sparse/truth/{cameras,images,points3D}.txt      the simulator's true camera poses
    sparse/odometry/...                             what the rig's odometry told the pipeline
    sparse/sfm/...                                  the keyframes' poses as the pipeline solved them

- **truth**: ``env.camera_pose`` at the image's tick.
- **odometry**: the leader camera's pose and the follower's direction and attitude as odometry gave
  them, at the baseline length it measured (today the true poses and the true length perturbed
  by ``odometry_noise``; they part from the truth as sensor models are added).
- **sfm** (keyframes only): what the pipeline believed: the leader's odometry pose, the follower's
  from the keyframe pair's fused relative pose (the one its points were triangulated with), and
  the pipeline's intrinsics (``env.intrinsics``, half a pixel off the renderer's). A rig has a
  pipeline per leader-follower pair: each follower's pose is its pair's (a follower whose pair
  made no keyframe at that tick is left out of this model).

``points3D.txt`` holds every voxel of the map (the point ``map.ply`` holds) in all three, with
its track: the keyframe features that the pipeline triangulated and merged into that voxel, seen
in the leader's and the follower's image of their keyframe (a block-matched point has no track;
a rig's point triangulated from more than two cameras is seen in every one of them).
Its ``ERROR`` is the RMS reprojection error (px) of the voxel's point in its track in that model's
poses (-1, COLMAP's "not computed", without a track). The camera of ``truth`` and ``odometry`` is
the renderer's true pinhole (with the scenario's distortion), see
:func:`~flexrig_env.perception.camera.rendered_intrinsics`.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flexrig_env.perception.camera import CameraPose, rendered_intrinsics
from flexrig_env.perception.colmap_model import (ColmapCamera, ColmapImage, ColmapPoint, to_colmap_pixels,
                                                  write_model)
from flexrig_env.runs import save_png, write_json

POSE_SETS = ("truth", "odometry", "sfm")


@dataclass
class _Shot:
    """One exported tick: every camera's true and odometry poses (the leader's first), and the
    pipeline frame if a keyframe."""

    tick: int
    frame: int | None  # the pipelines' frame index of a keyframe, else None
    truth: tuple[CameraPose, ...]
    odometry: tuple[CameraPose, ...]


@dataclass
class _Keyframe:
    """What the export keeps of a keyframe's merge: its relative pose ``x_right = R x_left + t`` and,
    for each feature point merged into the map, its normalised observations and voxel code (a
    :class:`~flexrig_env.perception.stereo.PairReconstruction` also holds its dense cloud: too
    much to keep for every keyframe of a long flight)."""

    R: np.ndarray
    t: np.ndarray
    observations: tuple[np.ndarray, np.ndarray] | None
    codes: np.ndarray | None
    others: dict[int, np.ndarray]  # a rig's further cameras that saw the points (NaN: not that one)

    @classmethod
    def of(cls, rec, left: CameraPose, max_depth: float) -> _Keyframe:
        if rec.observations is None or rec.merged_codes is None:
            return cls(rec.R, rec.t, None, None, {})
        # the pipeline merges the feature points within max_depth first, then the dense ones
        near = (rec.points - left.position) @ left.rotation[:, 2] <= max_depth
        others = {c: x[near] for c, x in (rec.other_views or {}).items()}
        return cls(rec.R.copy(), rec.t.copy(), (rec.observations[0][near], rec.observations[1][near]),
                   rec.merged_codes[:int(near.sum())].copy(), others)


class ColmapExport:
    """Collects a flight's export as it is flown; ``folder`` is written by :meth:`write` (images as
    they come, in ``folder/images``). ``rate``: images per simulated second at camera ticks, or None
    for the SfM keyframes."""

    def __init__(self, env, folder: str | Path, rate: float | None = None) -> None:
        if env.config.perception != "sfm":
            raise ValueError("the COLMAP export needs perception='sfm' (the map's points and keyframes)")
        if rate is not None:
            if not (isinstance(rate, (int, float)) and 0 < rate <= env.scenario.camera.rate):
                raise ValueError(f"export rate {rate!r}: expected images per second in (0, "
                                 f"{env.scenario.camera.rate:g}] (the camera's rate)")
        self.env, self.folder, self.rate = env, Path(folder), rate
        self.agents = tuple(env.possible_agents)  # the leader, then follower j with pipeline j - 1
        self._period = None if rate is None else max(1, round(env.scenario.camera.rate / rate))
        self._shots: list[_Shot] = []
        self._frames_seen = 0  # the pipelines' frame count at the last look
        self._merged: dict[tuple[int, int], _Keyframe] = {}  # (pair, frame) -> its latest merge
        self._left: dict[int, CameraPose] = {}  # pipeline frame -> the left pose it was given

    def observe(self) -> None:
        """After the reset and after each env step: keep this tick's images when it is an export
        frame (the reset is a camera tick too: a flight that starts in formation keyframes there)."""
        env, pipelines = self.env, self.env.sfm_pipelines
        if not pipelines or env.step_count % env.camera_period:  # between camera ticks: nothing new
            return
        tick = env.step_count // env.camera_period
        new_frame = pipelines[0].frames > self._frames_seen
        results = [p.last_result for p in pipelines] if new_frame else []
        keyframe = any(r is not None and r.keyframe for r in results)
        self._frames_seen = pipelines[0].frames
        export = (keyframe if self._period is None else tick % self._period == 0) and not (
            self._shots and self._shots[-1].tick == tick)
        frame = pipelines[0].frames - 1 if keyframe and export else None
        if frame is not None:  # the leader's pose as a pipeline that made this keyframe was given it
            self._left[frame] = next(p.last_odometry[0] for p, r in zip(pipelines, results) if r.keyframe)
        for pair, result in enumerate(results):
            for rec in result.merged if result is not None else ():  # this keyframe, and refits
                if rec.frame in self._left:
                    self._merged[pair, rec.frame] = _Keyframe.of(rec, self._left[rec.frame], pipelines[pair].max_depth)
        if not export:
            return
        truth = tuple(env.camera_pose(a) for a in self.agents)
        odometry = self._odometry(truth, results) if new_frame else truth
        for agent in self.agents:
            save_png(self.folder / "images" / self.image_name(agent, tick), env.camera_image(agent))
        self._shots.append(_Shot(tick, frame, truth, odometry))  # after its images: no entry without them

    def _odometry(self, truth: tuple[CameraPose, ...], results: list) -> tuple[CameraPose, ...]:
        """Each camera's pose as odometry gave its pair's pipeline this tick (a pipeline that skipped
        the tick, a lost frame, was given none: the truth): the follower on its pair's direction at
        the measured baseline."""
        out = [None]
        for j, (pipeline, result) in enumerate(zip(self.env.sfm_pipelines, results), start=1):
            if pipeline.last_odometry is None or (result.reason or "").startswith("frame skipped"):
                out.append(truth[j])
                continue
            left, baseline, right = pipeline.last_odometry
            out[0] = left
            right = truth[j] if right is None else right
            direction = right.position - left.position
            direction = direction / max(float(np.linalg.norm(direction)), 1e-12)
            out.append(CameraPose(right.rotation, left.position + baseline * direction))
        out[0] = truth[0] if out[0] is None else out[0]
        return tuple(out)

    @staticmethod
    def image_name(agent: str, tick: int) -> str:
        return f"{tick:06d}_{agent}.png"

    def __len__(self) -> int:
        return len(self._shots)

    # -- writing ------------------------------------------------------------------------------
    def write(self) -> dict[str, Any]:
        """Write the three models (the images are already there) and ``export.json``, the summary
        it returns (also for metrics.json)."""
        env = self.env
        cam = env.scenario.camera
        cameras = {"truth": rendered_intrinsics(cam), "odometry": rendered_intrinsics(cam),
                   "sfm": env.intrinsics}  # the pipeline's belief: its own calibration, too
        vmap = env.sfm.map
        xyz, rgb = vmap.points, vmap.colors
        tracks = self._tracks()
        summary: dict[str, Any] = {"images": len(self.agents) * len(self._shots),
                                   "keyframes": sum(s.frame is not None for s in self._shots),
                                   "points": len(xyz), "track_error_median_px": {},
                                   "rate": None if self._period is None else cam.rate / self._period}
        merged_frames = {frame for _, frame in self._merged}
        sets = [n for n in POSE_SETS if n != "sfm" or any(s.frame in merged_frames for s in self._shots)]
        for name in sets:
            K = cameras[name]
            camera = ColmapCamera.from_opencv(1, K, env.distortion, cam.width, cam.height)
            shots = [s for s in self._shots if name != "sfm" or s.frame in merged_frames]
            images, observed = self._images(shots, name, tracks, camera)
            errors = self._errors(xyz, observed, images, K)
            points = [ColmapPoint(row + 1, xyz[row], rgb[row], errors[row],
                                  [(i, j) for i, j, _ in observed.get(row, [])]) for row in range(len(xyz))]
            summary["points_with_track"] = len(observed)
            summary["track_error_median_px"][name] = float(np.median(errors[errors >= 0])) if observed else None
            write_model(self.folder / "sparse" / name, [camera], images, points)
        if "sfm" not in sets and (self.folder / "sparse" / "sfm").exists():
            shutil.rmtree(self.folder / "sparse" / "sfm")
        summary["pose_sets"] = sets
        write_json(self.folder / "export.json", summary)
        return summary

    def _tracks(self) -> dict[int, dict[int, tuple[np.ndarray, np.ndarray]]]:
        """Per exported keyframe tick and camera (0 the leader), from each pair's latest merge of
        that keyframe: the map row each feature point joined (-1: the voxel is gone) and its COLMAP
        pixel in that camera's image (the leader's holds every pair's points, in pair order; a
        follower's its pair's and those of other pairs triangulated with it too, in pair order)."""
        env = self.env
        model = env.sim.camera_model
        out: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
        for shot in self._shots:
            if shot.frame is None:
                continue
            per_camera: dict[int, list] = {}
            for pair, pipeline in enumerate(env.sfm_pipelines):
                kf = self._merged.get((pair, shot.frame))
                if kf is None or kf.codes is None:
                    continue
                rows = pipeline.map.rows(kf.codes)
                views = [(0, kf.observations[0], rows), (pair + 1, kf.observations[1], rows)]
                views += [(c, y[np.isfinite(y[:, 0])], rows[np.isfinite(y[:, 0])]) for c, y in kf.others.items()]
                for camera, y, r in views:
                    uv, _ = model.project(np.column_stack([y, np.ones(len(y))]))
                    per_camera.setdefault(camera, []).append((r, to_colmap_pixels(uv)))
            if per_camera:
                out[shot.tick] = {c: (np.concatenate([r for r, _ in parts]), np.vstack([p for _, p in parts]))
                                  for c, parts in per_camera.items()}
        return out

    def _images(self, shots: list[_Shot], name: str, tracks: dict, camera: ColmapCamera):
        images: list[ColmapImage] = []
        observed: dict[int, list[tuple[int, int, np.ndarray]]] = {}  # row -> (image id, point2d idx, pixel)
        index = {shot.tick: k for k, shot in enumerate(self._shots)}  # one id per image in every model
        n = len(self.agents)
        for shot in shots:
            k = index[shot.tick]
            poses: tuple = shot.truth if name == "truth" else shot.odometry
            if name == "sfm":
                left = self._left[shot.frame]
                poses = (left,)
                for pair in range(n - 1):
                    rec = self._merged.get((pair, shot.frame))
                    right_rot = None if rec is None else left.rotation @ rec.R.T
                    poses += (None if rec is None else CameraPose(right_rot, left.position - right_rot @ rec.t),)
            for side, agent in enumerate(self.agents):
                if poses[side] is None:  # this follower's pair made no keyframe here
                    continue
                image_id = n * k + side + 1
                pts2d, ids = np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
                if side in tracks.get(shot.tick, {}):
                    rows, pixels = tracks[shot.tick][side]
                    keep = rows >= 0
                    pts2d, ids = pixels[keep], rows[keep] + 1
                    for idx, (row, px) in enumerate(zip(rows[keep], pts2d)):
                        observed.setdefault(int(row), []).append((image_id, idx, px))
                images.append(ColmapImage(image_id, camera.camera_id, self.image_name(agent, shot.tick),
                                          poses[side], pts2d, ids))
        return images, observed

    def _errors(self, xyz: np.ndarray, observed: dict, images: list[ColmapImage], K: np.ndarray) -> np.ndarray:
        """Per map row, the RMS distance (px) between the point's projections with ``K`` (and the
        scenario's distortion) in these images and its track's pixels; -1 (COLMAP's "not computed")
        for a row without a track."""
        model = self.env.sim.camera_model
        by_id = {im.image_id: im.pose for im in images}
        sq = np.zeros(len(xyz))
        n = np.zeros(len(xyz))
        per_image: dict[int, list] = {}
        for row, track in observed.items():
            for image_id, _, px in track:
                per_image.setdefault(image_id, []).append((row, px))
        for image_id, items in per_image.items():
            rows = np.array([r for r, _ in items])
            px = np.array([p for _, p in items])
            uv, _ = model.project(by_id[image_id].world_to_camera(xyz[rows]))
            uv = to_colmap_pixels(uv - model.K[:2, 2] + K[:2, 2])  # the model's principal point
            np.add.at(sq, rows, np.sum((uv - px) ** 2, axis=1))
            np.add.at(n, rows, 1)
        return np.where(n > 0, np.sqrt(sq / np.maximum(n, 1)), -1.0)
