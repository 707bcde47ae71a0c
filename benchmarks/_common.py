"""Shared plumbing for the benchmark scripts: core pinning, machine description, atomic JSON output."""

from __future__ import annotations

import os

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
    """The machine a benchmark ran on (the run folders' provenance) and the versions that set its speed."""
    import mujoco
    import numpy

    from flexrig_env.provenance import machine as run_machine

    return {**run_machine(), "mujoco": mujoco.__version__, "numpy": numpy.__version__}
