"""Compiling C into shared libraries at run time, cached on disk (the MPC's generated solver and the
env's step kernel). A missing compiler is not an error: callers fall back to interpreted code and
say why.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path


def cache_dir(kind: str) -> Path:
    """``$FLEXRIG_CACHE/kind`` (default ``~/.cache/flexrig_env/kind``)."""
    root = os.environ.get("FLEXRIG_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "flexrig_env")
    return Path(root) / kind


def find_compiler() -> str | None:
    """The C compiler: ``$CC``, else ``gcc``, else ``cc``; None when there is none."""
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def compile_shared(compiler: str, source: Path, lib: Path, flags: list[str], libs: list[str] = ()) -> str | None:
    """Compile ``source`` into the shared library ``lib`` (``flags`` before the source, ``libs``
    after it, as linkers want); None on success, else the reason.

    The library is written next to ``source`` and moved into place atomically, so that a process
    never loads a half-written file (several may build the same library at once)."""
    out = source.with_suffix(".so")
    proc = subprocess.run([compiler, "-fPIC", "-shared", *flags, str(source), "-o", str(out), *libs, "-lm"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        return f"compiling failed ({proc.stderr.strip()[:200]})"
    lib.parent.mkdir(parents=True, exist_ok=True)
    os.replace(out, lib)
    return None
