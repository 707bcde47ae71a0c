"""Shared plumbing for the benchmark scripts: core pinning, machine description, atomic JSON output."""

from __future__ import annotations

import os
import platform

from flexrig_env.runs import write_json

__all__ = ["machine", "pin_to_one_core", "write_json"]


def pin_to_one_core() -> int | None:
    """Run on a single CPU core (the targets are per core); returns the core or None."""
    if hasattr(os, "sched_setaffinity"):
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
        return core
    return None


def machine() -> dict:
    import mujoco
    import numpy

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "mujoco": mujoco.__version__, "numpy": numpy.__version__, "platform": platform.platform(),
            "mujoco_gl": os.environ.get("MUJOCO_GL")}
