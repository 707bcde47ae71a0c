"""What produced a run, for ``metrics.json``: versions, the checkout's commit, the machine, the step
kernel, the MPC's settings and solve times, and the map's completeness against the true surfaces."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

# Distribution names whose versions every run records; SB3 and torch are added when a policy uses them.
DISTRIBUTIONS = ("mujoco", "casadi", "opencv-python-headless", "opencv-python", "numpy", "kiss-icp")
RL_DISTRIBUTIONS = ("stable-baselines3", "torch")


def versions(rl: bool = False) -> dict[str, str | None]:
    """Installed versions of the libraries a run depends on (None: not installed)."""
    out: dict[str, str | None] = {}
    for name in DISTRIBUTIONS + (RL_DISTRIBUTIONS if rl else ()):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if not name.startswith("opencv"):  # one of the two OpenCV wheels is enough
                out[name] = None
    try:
        import cv2

        out["opencv"] = cv2.__version__  # the module imported, whichever wheel provides it
    except ImportError:  # pragma: no cover - a hard dependency
        out["opencv"] = None
    return out


def git_commit(root: str | Path | None = None) -> dict[str, Any] | None:
    """``{"commit": sha, "dirty": bool}`` when the package runs from a git checkout, else None."""
    root = Path(root) if root is not None else Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None  # an installed wheel, or a copy without history
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None  # no git, or not a repository git can read
    return {"commit": sha, "dirty": bool(status.strip())}


def machine() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu, "cores": os.cpu_count(), "cores_usable": usable, "python": platform.python_version(),
            "platform": platform.platform(), "mujoco_gl": os.environ.get("MUJOCO_GL")}


def provenance(env: Any, policies: dict[str, Any]) -> dict[str, Any]:
    """Everything in the run that does not come from the scenario or the command line."""
    import flexrig_env
    from flexrig_env.policies import SB3Policy

    rl = any(isinstance(p, SB3Policy) for p in policies.values())
    return {"flexrig_env": flexrig_env.__version__, "git": git_commit(), "versions": versions(rl=rl),
            "machine": machine(), "step_kernel": env.step_kernel, "step_kernel_status": env.step_kernel_status,
            "policies": {a: type(p).__name__ for a, p in policies.items()}}


class SolveTimes:
    """Solve times and failures of the MPC policies of a flight, read from ``policy.last_info``
    after each ``act`` (a new solve shows as a new ``last_info["solve"]`` count)."""

    def __init__(self) -> None:
        self.seconds: dict[str, list[float]] = {}
        self.failures: dict[str, int] = {}
        self._seen: dict[str, int] = {}

    def observe(self, agent: str, policy: Any) -> None:
        info = getattr(policy, "last_info", None)
        if not isinstance(info, dict) or "solve" not in info:
            return
        if info["solve"] != self._seen.get(agent, 0):
            self._seen[agent] = info["solve"]
            self.seconds.setdefault(agent, []).append(float(info.get("solve_time", float("nan"))))
            self.failures[agent] = self.failures.get(agent, 0) + (not info.get("success", False))

    def report(self, policies: dict[str, Any]) -> dict[str, Any]:
        """Per MPC-flown agent: solver, horizon, stage length, code generation, and the solve times (ms)."""
        from flexrig_env.controllers import MPCPolicy

        out = {}
        for agent, policy in policies.items():
            if not isinstance(policy, MPCPolicy):
                continue
            c = policy.config
            ms = 1e3 * np.asarray(self.seconds.get(agent, []), dtype=float)
            times = ({"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}
                     if len(ms) else {"median": None, "p99": None, "max": None})
            out[agent] = {"solver": c.solver, "qp_solver": c.qp_solver, "horizon": c.horizon, "stage_s": c.dt,
                          "codegen": getattr(policy.problem, "codegen_status", None), "solves": len(ms),
                          "failures": self.failures.get(agent, 0), "solve_ms": times}
        return out


def map_completeness(env: Any, keyframe_poses: list[tuple[Any, Any]]) -> dict[str, Any]:
    """Completeness of ``env.sfm.map`` as the reconstruction benchmark measures it: the fraction of
    the 25 cm surface cells seen by both cameras of some keyframe (and by either camera) that hold a
    map point within 5 cm of the true surface, over every voxel and over the confirmed map.
    ``keyframe_poses``: the true (leader, follower) camera poses at each keyframe (a rig's: the
    leader's and every follower's; a cell is stereo-seen when the leader and any follower see it)."""
    from flexrig_env.perception.evaluation import completeness, seen_cells, stereo_seen_cells, surface_cells

    voxel_map, world = env.sfm.map, env.world
    cells = surface_cells(world)
    cam = env.scenario.camera
    view = (env.intrinsics, cam.width, cam.height)
    pairs = [(k[0], other) for k in keyframe_poses for other in k[1:]]
    stereo = stereo_seen_cells(env.model, env.data, cells, pairs, *view)
    either = seen_cells(env.model, env.data, cells, [p for pair in keyframe_poses for p in pair], *view)
    points = voxel_map.points
    confirmed = points[voxel_map.confirmed(2)]
    return {"cell_size": 0.25, "tolerance": 0.05,
            "cells_stereo_seen": int(stereo.sum()), "of_stereo_seen_cells": completeness(points, world, cells, stereo),
            "of_stereo_seen_cells_confirmed": completeness(confirmed, world, cells, stereo),
            "cells_seen": int(either.sum()), "of_seen_cells": completeness(points, world, cells, either),
            "of_seen_cells_confirmed": completeness(confirmed, world, cells, either)}
