"""Compiling C into shared libraries at run time, cached on disk (the MPC's generated solver and the
env's step kernel). A missing compiler is not an error: callers fall back to interpreted code and
say why.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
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


def load_c_library(source: Path, kind: str, flags: list[str]) -> tuple[ctypes.PyDLL | None, str]:
    """The package's C file ``source`` compiled with ``flags`` (cached under ``cache_dir(kind)`` by
    a hash of the source and flags) and loaded, with a status line; (None, reason) when there is no
    compiler or the build or the load fails.

    Loaded as ``ctypes.PyDLL``: the calls are short and keep the GIL (no release and re-acquire per
    call); the C code must not call back into Python."""
    text = source.read_bytes()
    signature = hashlib.sha256(text + " ".join(flags).encode()).hexdigest()[:16]
    folder = cache_dir(kind)
    lib_path = folder / f"{source.stem}_{signature}.so"
    if not lib_path.exists():
        compiler = find_compiler()
        if compiler is None:
            return None, "unavailable: no C compiler found (set CC)"
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            src = Path(tmp) / source.name
            src.write_bytes(text)
            failure = compile_shared(compiler, src, lib_path, flags)
            if failure is not None:
                return None, f"unavailable: {failure}"
    try:
        return ctypes.PyDLL(str(lib_path)), f"compiled ({lib_path})"
    except OSError as exc:
        return None, f"unavailable: loading {lib_path} failed ({exc})"
