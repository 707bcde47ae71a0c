"""The simulator plumbing under the env (what Gymnasium's ``mujoco_env.py`` is to ``ant_v5.py``).

:class:`RigEnvBase` binds the step's arithmetic (compiled or Python), pickles without the compiled
kernel's pointers, and gives the simulation's public accessors (model, data, world, cameras,
rendering, the global state, the applied inputs, the description policies are built from). The
task, its spaces, ``reset`` and ``step`` are in ``formation_v0.py``.
"""

from __future__ import annotations

import time

import gymnasium
import numpy as np
from gymnasium.utils import seeding

from flexrig_env.envs.description import EnvDescription
from flexrig_env.envs.kernel import CompiledStep, ReferenceTable, StepKernel, load_library
from flexrig_env.envs.layout import REFERENCE_HORIZONS
from flexrig_env.envs.python_step import PythonStep
from flexrig_env.envs.rig_step import RigStep
from flexrig_env.envs.rewards import ATTITUDE_SCALE, FORMATION_SCALE


class RigEnvBase:
    """Set by the subclass before :meth:`_bind_step`: ``sim``, ``actuation``, ``overlap``, ``formation``,
    ``scenario``, ``substeps``, ``_path``, ``_obs_low``/``_obs_high``, ``_step_kernel_request``,
    ``_description``, ``_sfm``, ``_np_random``, ``render_mode``."""

    def _bind_step(self) -> None:
        """The step's arithmetic: compiled when asked for (``"c"``) or available (``"auto"``), else Python."""
        rig = len(self.sim.agents) > 2
        python = (RigStep if rig else PythonStep)(self.sim, self.actuation, self._path, self.formation, self._obs_low,
                                                  self._obs_high, self.substeps)
        self._stepper: CompiledStep | PythonStep | RigStep = python
        if self._step_kernel_request == "python":
            self.step_kernel, self.step_kernel_status = "python", "python (requested)"
            return
        lib, status = load_library(len(self.sim.agents))
        if lib is None:
            if self._step_kernel_request == "c":
                raise RuntimeError(f"step_kernel='c' but the compiled step kernel is {status}")
            self.step_kernel, self.step_kernel_status = "python", f"python (the compiled kernel is {status})"
            return
        kernel = StepKernel(lib, self.sim, self.actuation, self._obs_low, self._obs_high, self._path.heading,
                            self.formation.lateral, (FORMATION_SCALE, ATTITUDE_SCALE))
        table = ReferenceTable(self._path, self.formation, REFERENCE_HORIZONS, self.sim.physics_dt, self.substeps)
        if rig:
            kernel.slots[:-1] = self.formation.slots  # each follower's slot per metre of baseline
        elif self.overlap is not None:  # (a rig's overlaps are cast in Python, one follower at a time)
            kernel.bind_overlap(self.overlap, *(self.sim.handles[a].camera for a in self.sim.agents))
        self._stepper = CompiledStep(kernel, table, self.sim, self.actuation.needs_rate_loop, self.substeps)
        self.step_kernel, self.step_kernel_status = "c", status

    @property
    def _kernel(self) -> StepKernel | None:
        return self._stepper.kernel if isinstance(self._stepper, CompiledStep) else None

    @property
    def _reference_table(self) -> ReferenceTable | None:
        return self._stepper.table if isinstance(self._stepper, CompiledStep) else None

    # -- pickling: the compiled step holds pointers into this process's MjData --------------------
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_stepper"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if self.step_kernel == "c":
            self._step_kernel_request = "auto"  # a machine without a compiler falls back to Python
        self._bind_step()
        if self._started and isinstance(self._stepper, CompiledStep):
            self._stepper.reset(self.reward_weights, self.safe_distance)

    def _known(self, agent: str) -> str:
        if agent not in self.sim.agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {list(self.sim.agents)}")
        return agent

    @property
    def description(self) -> EnvDescription:
        """What policies are built from (:class:`~flexrig_env.envs.description.EnvDescription`): the agents,
        action type, control rate, the drone's parameters, the path, ``formation`` and the plan board."""
        return self._description

    def applied_inputs(self, agent: str) -> np.ndarray:
        """(u1, u2, u3, u4): the total thrust (N) and body torques (N m) the agent's rotors applied in the
        last physics step (after clipping and, for ``thrust_rates``, the rate loop)."""
        return self.scenario.quadrotor.mixer @ self.sim.data.ctrl[self.sim.handles[self._known(agent)].actuators]

    @property
    def model(self):
        """The ``mujoco.MjModel`` being simulated."""
        return self.sim.model

    @property
    def data(self):
        """The ``mujoco.MjData`` being simulated."""
        return self.sim.data

    @property
    def world(self):
        """Ground-truth geometry of the world (:class:`~flexrig_env.assets.world.WorldGeometry`)."""
        return self.sim.world

    @property
    def sfm(self):
        """The SfM pipeline of this episode (:class:`~flexrig_env.perception.pipeline.SfMPipeline`,
        its map in ``env.sfm.map``) with ``perception="sfm"`` after a reset; else None."""
        return None if self._sfm is None else self._sfm.pipeline

    @property
    def sfm_pipelines(self) -> tuple:
        """Every leader-follower pair's SfM pipeline, in follower order (one for two drones; all
        merge into ``env.sfm.map``); empty without ``perception="sfm"`` or before a reset."""
        return () if self._sfm is None or self._sfm.pipeline is None else tuple(self._sfm.pipelines)

    @property
    def _overlap_value(self) -> float:
        """The overlap term now (the tests set it to put both step kernels on one value)."""
        return self._perception.overlap_value

    @_overlap_value.setter
    def _overlap_value(self, value: float) -> None:
        self._perception.overlap_value = value

    def map_report(self) -> dict | None:
        """With ``perception="sfm"``: the map against the truth as built and after one rigid
        alignment of the keyframe poses, the odometry's drift and the skipped frames
        (:meth:`~flexrig_env.envs.sfm_task.SfMTask.report`); else (or before the first reset) None."""
        if self._sfm is None or self._sfm.pipeline is None:  # no SfM, or no episode yet
            return None
        return self._sfm.report(self.sim.world)

    @property
    def predicted(self):
        """The predicted map's task (:class:`~flexrig_env.envs.predicted_task.PredictedTask`: the map
        in ``env.predicted.map``, ``summary()``) with ``perception="predicted"`` or ``"sfm"``; else None."""
        return self._predicted

    @property
    def intrinsics(self) -> np.ndarray:
        """Intrinsic matrix K (3, 3) of both onboard cameras (OpenCV convention)."""
        return self.sim.camera_model.K.copy()

    @property
    def distortion(self) -> np.ndarray:
        """Distortion coefficients d (k1, k2, p1, p2, k3) of both onboard cameras."""
        return self.sim.camera_model.dist.copy()

    @property
    def np_random(self) -> np.random.Generator:
        if self._np_random is None:
            self._np_random, self._np_random_seed = seeding.np_random()
        return self._np_random

    @property
    def step_count(self) -> int:
        """Control steps since the last reset (camera ticks fall where it is a multiple of ``camera_period``)."""
        return self._steps

    def camera_pose(self, agent: str):
        """The agent's camera pose now (:class:`~flexrig_env.perception.camera.CameraPose`, OpenCV axes)."""
        return self.sim.camera_pose(self._known(agent))

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        return self.sim.render_chase()

    def close(self) -> None:
        self.sim.close()

    def state(self) -> np.ndarray:
        """Global state: for each drone position, velocity, quaternion, body rates (13 per drone: (26,) for two)."""
        parts = []
        for a in self.possible_agents:
            s = self.sim.state(a)
            parts += [s.position, s.velocity, s.quaternion, s.angular_velocity]
        return np.concatenate(parts).astype(np.float32)

    # -- onboard images (rendered at camera ticks, on demand in between) -------------------------
    def _render_images(self, tick: int) -> None:
        start = time.perf_counter()
        self._images = {a: self.sim.render_camera(a) for a in self.possible_agents}
        self._image_tick = tick
        if self._sfm is not None and self._sfm.pipeline is not None:  # the perception's processing time
            self._sfm.pipeline.times.add("render", time.perf_counter() - start)

    def camera_image(self, agent: str) -> np.ndarray:
        """The agent's onboard image (H, W, 3) uint8 at the latest camera tick (do not modify it)."""
        self._known(agent)
        if not self._started:
            raise RuntimeError("camera_image() called before reset()")
        tick = self._steps // self.camera_period
        if self._image_tick != tick:
            self._render_images(tick)
        return self._images[agent]

    def camera_images(self) -> dict[str, np.ndarray]:
        return {a: self.camera_image(a) for a in self.possible_agents}
