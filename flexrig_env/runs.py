"""Run folders: every file written atomically (temporary file in the same folder, then rename).

JSON is written strictly (no ``NaN`` or ``Infinity``, which are not JSON): a value that is not
finite is written as ``null`` and named, with what it was, in the document's ``"non_finite"``
table (``{"roll_mad": "nan"}``); anything else that JSON cannot hold raises.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | Path, payload: bytes) -> Path:
    """Write ``payload`` to ``path`` so that a reader sees the old file or the whole new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def _jsonable(value: Any, where: str, non_finite: dict[str, str], before: dict[str, str]) -> Any:
    """``value`` as plain JSON types; non-finite floats become None and are noted in ``non_finite``
    (as is a None that ``before``, the table read back from an earlier file, names)."""
    if isinstance(value, dict):
        return {k: _jsonable(v, f"{where}.{k}" if where else str(k), non_finite, before) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]", non_finite, before) for i, v in enumerate(value)]
    if value is None and where in before:
        non_finite[where] = before[where]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        non_finite[where] = repr(value)
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def strict_json(payload: dict[str, Any]) -> str:
    """``payload`` as strict JSON text (see the module docstring)."""
    non_finite: dict[str, str] = {}
    before = payload.get("non_finite")
    before = before if isinstance(before, dict) else {}
    data = _jsonable({k: v for k, v in payload.items() if k != "non_finite"}, "", non_finite, before)
    if non_finite:
        data["non_finite"] = non_finite
    return json.dumps(data, indent=2, allow_nan=False) + "\n"  # allow_nan=False: a value missed here raises


def write_json(path: str | Path, payload: dict[str, Any]) -> Path:
    return atomic_write_text(path, strict_json(payload))


def write_csv(path: str | Path, columns: dict[str, np.ndarray]) -> Path:
    """Columns of equal length; vector columns (N, k) become ``name_0 .. name_{k-1}``."""
    names, data = [], []
    for key, col in columns.items():
        col = np.asarray(col)
        if col.ndim == 1:
            names.append(key)
            data.append(col)
        else:
            for j in range(col.shape[1]):
                names.append(f"{key}_{j}")
                data.append(col[:, j])
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(names)
    for row in zip(*data):
        writer.writerow([repr(float(v)) for v in row])
    return atomic_write_text(path, buf.getvalue())


def save_figure(fig: Any, path: str | Path, dpi: int = 110) -> Path:
    """Save a matplotlib figure atomically as PNG."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())


def save_png(path: str | Path, image: np.ndarray) -> Path:
    import cv2

    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError(f"could not encode an image of shape {image.shape} as PNG")
    return atomic_write_bytes(path, encoded.tobytes())
