"""TOML in and out: reading a file with errors that name it, and writing nested dicts back.

``tomllib`` reads (``tomli`` on Python 3.10). :func:`dump_toml` writes what it reads back, one line
per key and vectors inline (``position = [0.0, 0.0, 2.0]``), so that a run folder's ``config.toml``
stays readable; ``tomli-w`` would spread every vector over one line per entry.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib


def read_toml(path: str | Path, what: str = "TOML file") -> dict[str, Any]:
    """The tables of a TOML file; ``ValueError`` naming the file when it is missing, a directory,
    unreadable, not UTF-8 or not TOML."""
    path = Path(path)
    name = str(path)
    if path.is_dir():
        raise ValueError(f"{what} {name!r} is a directory, not a file")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{what} {name!r} does not exist") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{what} {name!r} is not UTF-8 text: {exc}") from None
    except OSError as exc:
        raise ValueError(f"{what} {name!r} cannot be read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} {name!r} is not valid TOML: {exc}") from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):  # a table inside an array (a gust): inline
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """Write nested dicts of scalars and arrays as TOML (what :func:`tomllib.loads` reads back)."""
    scalars = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    chunks = ["\n".join(([f"[{prefix}]"] if prefix else []) + scalars)] if (prefix or scalars) else []
    for k, v in data.items():
        if isinstance(v, dict):
            chunks.append(dump_toml(v, f"{prefix}.{k}" if prefix else k).rstrip("\n"))
    return "\n\n".join(chunks) + "\n"
