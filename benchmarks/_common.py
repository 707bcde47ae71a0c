"""Shared plumbing for the benchmark scripts: machine description, atomic JSON output."""

from __future__ import annotations

import json
import os
import platform
import tempfile
from pathlib import Path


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


def write_json(path: str | Path, payload: dict) -> Path:
    """Write JSON atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)
    return path
