"""Code generation for the NMPC: the whole CasADi solver as C, compiled and cached on disk (codegen=True).

The library is keyed by a hash of the drone's parameters, the configuration, the CasADi version
and the NLP's layout, and kept under ``$FLEXRIG_CACHE/mpc`` (default ``~/.cache/flexrig_env/mpc``).
Without a compiler, or when compiling or loading fails, the interpreted solver is kept and the
status says why (failures are values, as everywhere in the controllers).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import casadi as ca

from flexrig_env.native import cache_dir, compile_shared, find_compiler

LAYOUT_VERSION = 3  # bump when the NLP's variables, parameters or constraints change order


def signature(params: Any, config: Any) -> str:
    """The cache key of the solver built for ``params`` (QuadrotorParams) and ``config`` (MPCConfig)."""
    payload = json.dumps({"params": asdict(params), "config": asdict(config), "casadi": ca.__version__,
                          "layout": LAYOUT_VERSION}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def compiled(solver: ca.Function, key: str) -> tuple[ca.Function, str]:
    """Generate C for ``solver``, compile it (cached by ``key``), load it back: ``(solver, status)``.

    Returns the interpreted solver and a status starting ``"unavailable: "`` with the reason when
    that is not possible; ``"compiled (path)"`` otherwise."""
    compiler = find_compiler()
    if compiler is None:
        return solver, "unavailable: no C compiler found (set CC); using the interpreted solver"
    folder = cache_dir("mpc")
    lib = folder / f"mpc_{key}.so"
    if not lib.exists():
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            src = Path(tmp) / "mpc.c"
            cwd = os.getcwd()
            try:
                os.chdir(tmp)
                solver.generate("mpc.c", {})
            finally:
                os.chdir(cwd)
            # CasADi's wheel ships HPIPM/BLASFEO headers and libraries; generated HPIPM code needs them.
            home = os.path.dirname(ca.__file__)
            hpipm = "hpipm" in src.read_text()
            flags = ["-O1", f"-I{home}/include"] if hpipm else ["-O1"]
            libs = [f"-L{home}", f"-Wl,-rpath,{home}", "-lhpipm", "-lblasfeo"] if hpipm else []
            failure = compile_shared(compiler, src, lib, flags, libs)
            if failure is not None:
                return solver, f"unavailable: {failure}"
    try:
        return ca.external("mpc", str(lib)), f"compiled ({lib})"
    except RuntimeError as exc:  # CasADi's way of saying the library could not be loaded
        return solver, f"unavailable: loading {lib} failed ({exc})"
