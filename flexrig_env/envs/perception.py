"""What the env perceives at each camera tick, by ``perception`` mode: one object for the env to tick.

- ``"geometric"``: the cameras' field-of-view overlap by ray casting (the ``overlap`` term);
- ``"sfm"``: the overlap, the SfM pipeline on the rendered images (:class:`.sfm_task.SfMTask`), the
  predicted map beside it;
- ``"predicted"``: the predicted map (:class:`.predicted_task.PredictedTask`), nothing rendered and
  no overlap;
- None: nothing.

With either map and ``scene_depth`` (the env's ``baseline_control``: where the baseline is a
decision, the depth it is decided on) also the scene depth ahead of the leader's camera.

The map tasks run behind one gate, the follower in formation (:func:`flexrig_env.formation.formation_gate`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flexrig_env.envs.predicted_task import PredictedTask
from flexrig_env.envs.sfm_task import SfMTask, map_returns
from flexrig_env.formation import formation_gate
from flexrig_env.perception.overlap import GeometricOverlap
from flexrig_env.perception.scene_depth import SceneDepth


class Perception:
    """The perception of one env (``sim``, a :class:`~flexrig_env.envs.core.FlexRigSim`) in ``mode``,
    with the overlap cast through ``overlap_grid``, and the scene depth with a map when ``scene_depth``."""

    def __init__(self, sim, mode: str | None, overlap_grid: tuple[int, int], scene_depth: bool = False) -> None:
        camera = sim.camera_model
        self.overlap = GeometricOverlap(sim.model, camera, overlap_grid) if mode in ("geometric", "sfm") else None
        self.sfm = (SfMTask(camera.K, camera.dist, sim.scenario.sensors, sim.agents, options=sim.scenario.sfm)
                    if mode == "sfm" else None)
        # (a rig's SfM and predicted map: every leader-follower pair at each keyframe, into one map)
        self.predicted = PredictedTask(sim) if mode in ("sfm", "predicted") else None
        # 24 rays a tick, a fifth of the predicted map's cost: only where a baseline is decided on it
        self.scene_depth = SceneDepth(sim.model, camera) if self.predicted is not None and scene_depth else None
        self.overlap_value = 0.0
        self.depth: dict[str, float] = {}
        # a rig of more than two drones: each follower's overlap is with the leader's camera, the
        # leader's the largest of them
        self.rig_overlaps = [0.0] * len(sim.agents) if len(sim.agents) > 2 else None

    @property
    def overlaps(self) -> float | list[float]:
        """The overlap term: one for two drones, each drone's for a larger rig."""
        return self.overlap_value if self.rig_overlaps is None else self.rig_overlaps

    @property
    def needs_images(self) -> bool:
        return self.sfm is not None

    def set_sensors(self, sensors) -> None:
        """The SfM's sensors from the next reset on (an episode's draw of domain randomization)."""
        if self.sfm is not None:
            self.sfm.set_sensors(sensors)

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """A new episode; ``rng`` (the env's generator) seeds the sensors' own generator when they draw."""
        if self.sfm is not None:
            self.sfm.reset(rng)
        if self.predicted is not None:
            self.predicted.reset()

    def camera_tick(self, sim, kernel, offset: np.ndarray, images: dict[str, np.ndarray], rng: np.random.Generator,
                    odometry_noise: float) -> None:
        """One camera tick: ``kernel`` casts the overlap when compiled (else the Python overlap does);
        ``offset``: the follower's slot from the leader now; ``images``: the frames just rendered
        (with SfM); ``rng``: the env's generator (the odometry noise)."""
        if self.overlap is not None and self.rig_overlaps is not None:
            leader = sim.camera_pose("leader")
            each = [self.overlap.fraction(sim.data, leader, sim.camera_pose(a)) for a in sim.agents[1:]]
            self.rig_overlaps = [max(each), *each]
            self.overlap_value = max(each)
        elif self.overlap is not None:
            self.overlap_value = kernel.overlap_fraction() if kernel is not None else self.overlap.fraction(
                sim.data, sim.camera_pose("leader"), sim.camera_pose("follower"))
        if self.predicted is None:
            if self.sfm is not None:
                self.sfm.camera_tick(sim, formation_gate(sim, offset), images, rng, odometry_noise)
            return
        leader = sim.camera_pose("leader")  # once for both (a pose costs as much as the gate)
        if self.scene_depth is not None:
            self.depth = self.scene_depth.measure(sim.data, leader)
        gate = formation_gate(sim, offset)
        if self.sfm is not None:
            self.sfm.camera_tick(sim, gate, images, rng, odometry_noise)
        self.predicted.camera_tick(sim, gate, leader)

    def returns(self) -> tuple[dict[str, float] | None, dict[str, Any] | None]:
        """The map's reward terms and ``infos[agent]["map"]`` (None without a map)."""
        return map_returns(self.sfm, self.predicted)

    def add_infos(self, infos: dict[str, dict[str, Any]]) -> None:
        """``scene_depth`` into every agent's info (with a map and baseline control)."""
        if self.scene_depth is not None:
            for info in infos.values():
                info["scene_depth"] = dict(self.depth)
