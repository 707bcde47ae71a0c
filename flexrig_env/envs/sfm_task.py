"""The env's map terms: the SfM pipeline run on the onboard images, gated by the formation, turned into rewards.

With ``perception="sfm"`` the env hands every camera tick to :meth:`SfMTask.camera_tick`. The
pipeline runs once the drones fly in formation (the paper activates the sensor then) with odometry
as the paper's external scale source, made explicit: the camera poses and the baseline length
between them from the scenario's ``[sensors]`` odometry (exact: the truth; ``"vio"``: each
drone's drifting estimate, :class:`~flexrig_env.sensors.VioOdometry`), the length perturbed by
``odometry_noise``; its frames through the cameras' sensor model (lost frames, noise, blur:
:class:`~flexrig_env.sensors.CameraSensor`). It yields the ``coverage`` and ``match_overlap`` reward terms and
the ``infos[agent]["map"]`` summary.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

import mujoco

from flexrig_env.assets.world import AGENTS, WORLD_GROUP
from flexrig_env.perception.bundle import rotation_vector
from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.multibaseline import RigViews
from flexrig_env.perception.pipeline import SfMPipeline
from flexrig_env.perception.options import SfMOptions
from flexrig_env.sensors import CameraSensor, Sensors, VioOdometry

WORLD_ONLY = np.array([int(g == WORLD_GROUP) for g in range(6)], dtype=np.uint8)  # mj_ray's geom groups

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
    (``terms``) and its map summary (``info``), fed through the scenario's ``sensors``.

    A rig of more than two drones (``agents``): one pipeline per leader-follower pair
    (``pipelines``; ``pipeline`` is the first), every one tracking the leader's images (so they
    keyframe together) and merging into one map, the first pipeline's; with ``multiview`` (the
    default) each pair's points are also looked for in the other followers' images and
    triangulated from every camera that found them (:mod:`~flexrig_env.perception.multibaseline`,
    ``views``)."""

    def __init__(self, K: np.ndarray, dist: np.ndarray, sensors: Sensors | None = None,
                 agents: tuple[str, ...] = AGENTS, multiview: bool = True, options: SfMOptions | None = None) -> None:
        self.K, self.dist = K, dist
        self.options = options or SfMOptions()  # the scenario's [sfm] table
        self.agents = tuple(agents)
        self.multiview = bool(multiview)
        self.views: RigViews | None = None
        self.set_sensors(sensors or Sensors())
        self.pipeline: SfMPipeline | None = None
        self.pipelines: list[SfMPipeline] = []
        self.terms = dict.fromkeys(MAP_TERMS, 0.0)
        self.info: dict[str, Any] = {}
        self.keyframe_poses: list[tuple[CameraPose, CameraPose]] = []
        self.keyframe_baselines: list[tuple[float, float]] = []
        self._last_tick: float | None = None

    def set_sensors(self, sensors: Sensors) -> None:
        """The sensors from the next :meth:`reset` on."""
        self.sensors = sensors
        self.vio = VioOdometry(sensors, self.agents) if sensors.odometry == "vio" else None
        self.camera = CameraSensor(sensors, float(self.K[0, 0])) if sensors.active else None

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """A new map. With sensors that draw (a drift, lost frames, noise), one draw from ``rng`` (the
        env's generator) seeds their own generator; exact sensors leave ``rng`` untouched."""
        options = self.options.pipeline_kwargs()
        self.pipeline = SfMPipeline(self.K, self.dist, **options)
        self.pipelines = [self.pipeline]
        for _ in self.agents[2:]:  # a rig: a pipeline per further follower, merging into the first one's map
            other = SfMPipeline(self.K, self.dist, **options)
            other.map = self.pipeline.map
            self.pipelines.append(other)
        self.views = RigViews(self.K, self.dist, self.pipelines) if self.multiview and len(self.agents) > 2 else None
        self.terms = dict.fromkeys(MAP_TERMS, 0.0)
        self.info = {"points": 0, "keyframes": 0, "last_reason": None, "match_overlap": 0.0}
        self.keyframe_poses = []  # (true, estimated) left camera pose of each keyframe
        self.keyframe_baselines: list[tuple[float, float]] = []  # (true, given to SfM) baseline length (m)
        self._last_tick = None
        if self.sensors.active:
            own = np.random.default_rng(int((rng or np.random.default_rng()).integers(2**63)))
            if self.vio is not None:
                self.vio.reset(own)
            self.camera.reset(own)

    def camera_tick(self, sim, gate_open: bool, images: dict[str, np.ndarray], rng: np.random.Generator,
                    odometry_noise: float) -> None:
        """One camera tick: ``gate_open``: the follower in formation now
        (:func:`~flexrig_env.formation.formation_gate`); ``rng`` draws the baseline's noise (the env's
        generator, so that an episode repeats from its seed)."""
        if self.vio is not None:  # the odometry drifts from the start, flying in formation or not
            now = sim.time
            self.vio.step(0.0 if self._last_tick is None else now - self._last_tick)
            self._last_tick = now
        if not gate_open:
            for p in self.pipelines:
                p.times.end_frame()  # the frame's rendering, spent waiting for the formation
            self.terms = {"coverage": 0.0, "match_overlap": self.info["match_overlap"]}
            self.info.update({"last_reason": "waiting for formation", "keyframe": False, "new_voxels": 0})
            return
        if len(self.agents) > 2:
            self._rig_tick(sim, images, rng, odometry_noise)
            return
        sfm = self.pipeline
        true_l, true_f = sim.camera_pose("leader"), sim.camera_pose("follower")
        if self.camera is not None and (self.camera.dropped() | self.camera.dropped()):  # both drawn, always
            res = sfm.skip("frame dropped")
            self._summarise(res)
            return
        left, right = images["leader"], images["follower"]
        if self.camera is not None and self.sensors.images:
            left, right = (self.camera.deliver(images[a], *camera_motion(sim, a, pose))
                           for a, pose in (("leader", true_l), ("follower", true_f)))
        pl, pf = true_l, true_f
        if self.vio is not None:  # the poses and the scale the rig believes in
            pl, pf = self.vio.estimate("leader", true_l), self.vio.estimate("follower", true_f)
        baseline = float(np.linalg.norm(pf.position - pl.position))
        if odometry_noise > 0:
            baseline = max(1e-3, baseline + float(rng.normal(0.0, odometry_noise)))
        res = sfm.process(left, right, pl, baseline, right_pose=pf)
        if res.keyframe:
            self.keyframe_poses.append((true_l, pl))
            self.keyframe_baselines.append((float(np.linalg.norm(true_f.position - true_l.position)), baseline))
        self._summarise(res)

    def _rig_tick(self, sim, images: dict[str, np.ndarray], rng: np.random.Generator, odometry_noise: float) -> None:
        """A rig's tick: the leader's frame paired with each follower's, each pair through its own
        pipeline into the one map; a lost frame of the leader skips every pair, a follower's its own."""
        true = {a: sim.camera_pose(a) for a in self.agents}
        dropped = {a: self.camera.dropped() for a in self.agents} if self.camera is not None else {}
        frames = dict(images)
        if self.camera is not None and self.sensors.images:
            frames = {a: self.camera.deliver(images[a], *camera_motion(sim, a, true[a])) for a in self.agents}
        est = {a: self.vio.estimate(a, true[a]) for a in self.agents} if self.vio is not None else true
        baselines = {}
        for follower in self.agents[1:]:  # drawn for every follower in turn, as the pairs had them
            if dropped.get("leader") or dropped.get(follower):
                continue
            baseline = float(np.linalg.norm(est[follower].position - est["leader"].position))
            if odometry_noise > 0:
                baseline = max(1e-3, baseline + float(rng.normal(0.0, odometry_noise)))
            baselines[follower] = baseline
        frame = self.pipeline.frames
        if self.views is not None and not dropped.get("leader"):
            seen = [a for a in self.agents if not dropped.get(a)]
            self.views.record(frame, {self.agents.index(a): frames[a] for a in seen},
                              {self.agents.index(a): est[a] for a in seen},
                              {self.agents.index(a): b for a, b in baselines.items()})
        results = []
        for follower, pipeline in zip(self.agents[1:], self.pipelines):
            if follower not in baselines:
                results.append(pipeline.skip("frame dropped"))
                continue
            baseline = baselines[follower]
            results.append(pipeline.process(frames["leader"], frames[follower], est["leader"], baseline,
                                            right_pose=est[follower]))
            if results[-1].keyframe and pipeline is self.pipeline:  # the rig's keyframes: its first pair's
                self.keyframe_poses.append((true["leader"], est["leader"]))
                self.keyframe_baselines.append((float(np.linalg.norm(true[follower].position
                                                                     - true["leader"].position)), baseline))
        if self.views is not None:
            self.views.finish(frame)
        # the rig's tick as one result (a copy: each pipeline's own result stays what it did)
        first = dataclasses.replace(results[0], new_voxels=sum(r.new_voxels for r in results),
                                    map_points=len(self.pipeline.map), keyframe=any(r.keyframe for r in results))
        self._summarise(first)

    def _summarise(self, res) -> None:
        sfm = self.pipeline
        coverage = min(1.0, res.new_voxels / COVERAGE_VOXELS) if res.keyframe else 0.0
        if res.reconstruction is not None:
            self.info["match_overlap"] = min(1.0, res.inliers / max(1, sfm.n_features))
        self.terms = {"coverage": coverage, "match_overlap": self.info["match_overlap"]}
        self.info.update({"points": res.map_points, "keyframes": sfm.keyframes, "last_reason": res.reason,
                          "keyframe": res.keyframe, "new_voxels": res.new_voxels})

    def report(self, world) -> dict[str, Any]:
        """The map against the truth two ways: as built (``world_frame``: what the rig believes, the
        odometry's drift included) and after one rigid alignment of the keyframes' estimated camera
        poses to the true ones (``aligned``, ETH3D and Tanks-and-Temples style); the odometry's
        drift and the frames skipped, by reason."""
        from flexrig_env.perception.evaluation import map_report, rigid_alignment

        voxels = self.pipeline.map
        out: dict[str, Any] = {"world_frame": map_report(voxels, world)}
        rotation, shift = rigid_alignment([e for _, e in self.keyframe_poses], [t for t, _ in self.keyframe_poses])
        out["aligned"] = map_report(voxels, world, transform=(rotation, shift))
        centre = np.mean([e.position for _, e in self.keyframe_poses], axis=0) if self.keyframe_poses else np.zeros(3)
        out["alignment"] = {"rotation_deg": float(np.degrees(np.linalg.norm(rotation_vector(rotation)))),
                            # how far the alignment moves the keyframes' centroid (not the world origin)
                            "translation_m": float(np.linalg.norm(rotation @ centre + shift - centre)),
                            "keyframes": len(self.keyframe_poses)}
        scale = [abs(given / true - 1.0) for true, given in self.keyframe_baselines]
        out["odometry"] = {"mode": self.sensors.odometry, "drift": self.vio.drift() if self.vio is not None else None,
                           # the scale error the map inherits: each keyframe's given baseline against the true one
                           "baseline_error_median": float(np.median(scale)) if scale else None,
                           "baseline_error_max": float(np.max(scale)) if scale else None}
        out["skipped_frames"] = dict(self.pipeline.skipped)
        out["frames"] = self.pipeline.frames
        return out


def camera_motion(sim, agent: str, pose: CameraPose) -> tuple[np.ndarray, np.ndarray, float]:
    """``agent``'s camera velocity (m/s) and rates (rad/s) in its own (OpenCV) frame, and the depth
    of the surface on its optical axis (m; 100 m when it sees none)."""
    h = sim.handles[agent]
    qvel = sim.data.qvel[h.qvel]
    body = sim.data.xmat[h.body].reshape(3, 3)
    velocity = pose.rotation.T @ qvel[:3]  # the body's: the camera sits 11 cm off its centre
    rates = pose.rotation.T @ (body @ qvel[3:])
    geomid = np.zeros(1, np.int32)
    depth = mujoco.mj_ray(sim.model, sim.data, pose.position, pose.rotation[:, 2], WORLD_ONLY, 1, -1, geomid)
    return velocity, rates, (depth if depth > 0 else 100.0)
