"""Block-matched disparities refined on surfaces slanted along the image's columns (the floor).

A camera at height ``h`` above the floor on a horizontal baseline ``b`` sees the floor with a
disparity that grows by ``b / h`` per image row (0.4-0.5 px per row on the paper's flight). The
block matcher's square window assumes one disparity over all its rows, a spread of several pixels
on the floor, and its match there is off by a fraction of a pixel that a voxel's many points do
not average away (they share it). Each match is refined by Gauss-Newton on the window's
zero-mean intensities with two parameters, the disparity at the centre and its slope along the
columns: the window's pixel ``(u + du, v + dv)`` is matched at ``x_right = u + du - (d + s dv)``
(a Lucas-Kanade fit, Lucas and Kanade 1981, of the affine disparity window of Birchfield and
Tomasi 1999, restricted to the slope the floor has). It is kept only where the fit found a slope
(``MIN_SLOPE``), moved the disparity less than ``MAX_MOVE`` and lowered the window's squared
residual below ``COST_RATIO`` of the matcher's: elsewhere the block matcher's own sub-pixel
disparity stays, which is as good on surfaces facing the camera.

The fit runs in ``slant.c`` (compiled on first use, as the feature matcher); this module's NumPy
version is its reference, which the tests hold it to, and its fallback without a C compiler.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import cv2
import numpy as np

from flexrig_env.native import load_c_library

ITERATIONS = 3  # Gauss-Newton steps (from the block matcher's disparity and no slope)
MIN_SLOPE = 0.25  # px per row: a fitted slope below this keeps the block matcher's disparity
MAX_MOVE = 1.0  # px: a fit that moved the disparity further is a different match
COST_RATIO = 0.7  # a refined window's squared residual is below this fraction of the matcher's

_LIBRARY: tuple[ctypes.PyDLL | None, str] | None = None


def slant_library() -> tuple[ctypes.PyDLL | None, str]:
    """The compiled fit (``slant.c``, built and cached on first use) and a status line; (None,
    reason) without a C compiler. Once per process."""
    global _LIBRARY
    if _LIBRARY is None:
        lib, status = load_c_library(Path(__file__).with_name("slant.c"), "perception",
                                     ["-O3", "-fno-fast-math", "-ffp-contract=off"])
        if lib is not None:
            vp, i, f = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
            lib.fr_refine_slanted.argtypes = [vp, vp, vp, i, i, vp, vp, vp, i, i, i, f, f, f, vp, vp]
            lib.fr_refine_slanted.restype = None
        _LIBRARY = (lib, status)
    return _LIBRARY


def refine_slanted(left: np.ndarray, right: np.ndarray, u: np.ndarray, v: np.ndarray, disparity: np.ndarray,
                   block_size: int, compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The disparities (N,) of the rectified pair's pixels ``(u, v)`` (N,) refined where a slope
    along the columns explains the ``block_size`` window better, and the mask (N,) of those
    refined. ``left``/``right``: the rectified grey images (H, W); ``disparity``: the block
    matcher's (px; a non-finite one stays as it is); ``compiled``: by ``slant.c`` where it builds
    (else the NumPy reference)."""
    left, right = np.asarray(left), np.asarray(right)
    disparity = np.asarray(disparity, dtype=np.float64).reshape(-1)
    if left.ndim != 2 or left.shape != right.shape:
        raise ValueError(f"left and right must be grey images of one shape, got {left.shape} and {right.shape}")
    if not (isinstance(block_size, int) and block_size >= 3 and block_size % 2 == 1):
        raise ValueError(f"block_size must be an odd int >= 3, got {block_size!r}")
    h, w = left.shape
    u, v = np.asarray(u).reshape(-1), np.asarray(v).reshape(-1)
    if not (len(u) == len(v) == len(disparity)):
        raise ValueError(f"u, v and disparity must be of one length, got {len(u)}, {len(v)}, {len(disparity)}")
    if len(u) and not (np.issubdtype(u.dtype, np.integer) and np.issubdtype(v.dtype, np.integer)
                       and 0 <= u.min() and u.max() < w and 0 <= v.min() and v.max() < h):
        raise ValueError(f"u and v must be integer pixels of the {w}x{h} image")
    out, refined = disparity.copy(), np.zeros(len(disparity), dtype=bool)
    fit = np.flatnonzero(np.isfinite(disparity))
    if not len(fit):
        return out, refined
    left, right = np.ascontiguousarray(left, dtype=np.float32), np.ascontiguousarray(right, dtype=np.float32)
    gradient = np.ascontiguousarray(cv2.Sobel(right, cv2.CV_32F, 1, 0, ksize=3) / 8.0)  # d right / d x
    us, vs = np.ascontiguousarray(u[fit], dtype=np.int32), np.ascontiguousarray(v[fit], dtype=np.int32)
    start = np.ascontiguousarray(disparity[fit])
    lib = slant_library()[0] if compiled else None
    if lib is None:
        out[fit], refined[fit] = _refine_numpy(left, right, gradient, us, vs, start, block_size // 2)
        return out, refined
    result, done = np.empty(len(fit)), np.zeros(len(fit), dtype=np.uint8)
    lib.fr_refine_slanted(left.ctypes.data, right.ctypes.data, gradient.ctypes.data, w, h, us.ctypes.data,
                          vs.ctypes.data, start.ctypes.data, len(fit), block_size // 2, ITERATIONS,
                          MIN_SLOPE, MAX_MOVE, COST_RATIO, result.ctypes.data, done.ctypes.data)
    out[fit], refined[fit] = result, done.astype(bool)
    return out, refined


def _refine_numpy(left: np.ndarray, right: np.ndarray, gradient: np.ndarray, u: np.ndarray, v: np.ndarray,
                  disparity: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """``slant.c``'s fit in arrays of every window (the reference and the fallback)."""
    h, w = left.shape
    dv, du = np.mgrid[-half:half + 1, -half:half + 1]
    du, dv = du.reshape(1, -1), dv.reshape(1, -1)
    rows = np.clip(v[:, None] + dv, 0, h - 1)
    cols = (u[:, None] + du).astype(np.float64)
    window = left[rows, np.clip(cols.astype(np.int64), 0, w - 1)].astype(np.float64)
    window -= window.mean(axis=1, keepdims=True)

    def sample(image: np.ndarray, x: np.ndarray) -> np.ndarray:  # along the rows, the border replicated
        i = np.floor(x)
        t = x - i
        i = i.astype(np.int64)
        return (1.0 - t) * image[rows, np.clip(i, 0, w - 1)] + t * image[rows, np.clip(i + 1, 0, w - 1)]

    d, slope = disparity.copy(), np.zeros(len(disparity))
    failed = np.zeros(len(disparity), dtype=bool)
    start = cost = None
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # a flat window: no step, not kept
        for step in range(ITERATIONS + 1):
            x = cols - (d[:, None] + slope[:, None] * dv)
            residual = sample(right, x)
            residual -= residual.mean(axis=1, keepdims=True) + window
            cost = (residual * residual).sum(axis=1)
            start = cost if start is None else start
            if step == ITERATIONS:
                break
            g = sample(gradient, x)  # the zero-mean residual's derivative: -(g - mean), by the slope times dv
            a = g - g.mean(axis=1, keepdims=True)
            c = g * dv - (g * dv).mean(axis=1, keepdims=True)
            h00, h01, h11 = (a * a).sum(axis=1), (a * c).sum(axis=1), (c * c).sum(axis=1)
            gr = g * residual  # the residual sums to zero: the means drop out of these
            b0, b1 = gr.sum(axis=1), (gr * dv).sum(axis=1)
            det = h00 * h11 - h01 * h01
            d, slope = d + (h11 * b0 - h01 * b1) / det, slope + (h00 * b1 - h01 * b0) / det
            failed |= ~((np.abs(d - disparity) <= MAX_MOVE + half) & (np.abs(slope) <= half))  # NaN included
            d[failed], slope[failed] = disparity[failed], 0.0  # stopped, as the C loop breaks
    refined = (~failed & (np.abs(d - disparity) < MAX_MOVE) & (np.abs(slope) > MIN_SLOPE)
               & (cost < COST_RATIO * start))
    return np.where(refined, d, disparity), refined
