"""``map.ply``: the map's binary PLY layout, written by :meth:`~.map.VoxelMap.write_ply` and read
back here (a minimal reader for tests and tools; ``flexrig evaluate`` checks a run's file strictly
first, in :mod:`flexrig_env.run_evaluation`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# What write_ply writes per vertex, in order: (PLY type, name, numpy type). The uncertainty is NaN
# where some point of the voxel came without one (VoxelMap.add without sigma).
PLY_PROPERTIES = (("float", "x", "<f4"), ("float", "y", "<f4"), ("float", "z", "<f4"), ("uchar", "red", "u1"),
                  ("uchar", "green", "u1"), ("uchar", "blue", "u1"), ("uint", "count", "<u4"),
                  ("float", "uncertainty", "<f4"), ("uint", "observations", "<u4"))
LEGACY_PLY_PROPERTIES = PLY_PROPERTIES[:7]  # what flexrig_env wrote before the last two (still read)


def encode_ply(values: dict[str, np.ndarray], layout: tuple = PLY_PROPERTIES) -> bytes:
    """The bytes of a binary little-endian PLY of one vertex per row of ``values`` (one array per
    property of ``layout``, by name)."""
    n = len(values[layout[0][1]])
    header = ("ply\nformat binary_little_endian 1.0\ncomment flexrig_env sparse map, world frame, metres\n"
              f"element vertex {n}\n" + "".join(f"property {kind} {name}\n" for kind, name, _ in layout)
              + "end_header\n")
    body = np.empty(n, dtype=[(name, dtype) for _, name, dtype in layout])
    for _, name, _ in layout:
        body[name] = values[name]
    return header.encode("ascii") + body.tobytes()


def read_ply_vertices(path: str | Path) -> dict[str, np.ndarray]:
    """Every vertex property of a PLY written by :meth:`VoxelMap.write_ply`, by name (this
    version's :data:`PLY_PROPERTIES`, or the earlier :data:`LEGACY_PLY_PROPERTIES`); ``ValueError``
    for any other layout (see the module's docstring)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").splitlines()
    n = int(next(line.split()[2] for line in lines if line.startswith("element vertex")))
    props = [tuple(line.split()[1:]) for line in lines if line.startswith("property ")]
    layout = next((lay for lay in (PLY_PROPERTIES, LEGACY_PLY_PROPERTIES) if props == [(k, m) for k, m, _ in lay]),
                  None)
    if layout is None:
        raise ValueError(f"{path}: vertex properties {props} are not a flexrig_env map's")
    record = np.dtype([(name, dtype) for _, name, dtype in layout])
    body = np.frombuffer(data[end:end + n * record.itemsize], dtype=record)
    return {name: body[name].copy() for name in record.names}


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) and colours (N, 3) of a PLY written by :meth:`VoxelMap.write_ply`."""
    v = read_ply_vertices(path)
    return np.column_stack([v["x"], v["y"], v["z"]]).astype(float), np.column_stack([v["red"], v["green"], v["blue"]])
