"""Features and matching: ORB keypoints, Hamming nearest neighbours with Lowe's ratio test.

The first stages of the paper's Algorithm 1. Bad frames (wrong type, shape or dtype, uniform or
black images) are reported as a :class:`Features` with no keypoints and a ``reason``; nothing here
lets an OpenCV exception escape.
"""

from __future__ import annotations

import ctypes
import platform
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from flexrig_env.native import load_c_library

MIN_CONTRAST = 2.0  # grey-level standard deviation under which a frame counts as uniform
DESCRIPTOR_BYTES = 32  # ORB's 256 bits


@dataclass(frozen=True)
class Features:
    """Keypoints (N, 2) in pixels (float64), descriptors (N, 32) uint8, colours (N, 3) uint8 RGB."""

    points: np.ndarray
    descriptors: np.ndarray
    colors: np.ndarray
    reason: str | None = None

    def __len__(self) -> int:
        return len(self.points)


def _empty(reason: str) -> Features:
    return Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros((0, 3), np.uint8), reason)


def check_image(image: object) -> str | None:
    """Why ``image`` cannot be used (None when it can): an HxWx3 uint8 RGB array with contrast."""
    if not isinstance(image, np.ndarray):
        return f"image is a {type(image).__name__}, expected a numpy array"
    if image.dtype != np.uint8:
        return f"image dtype is {image.dtype}, expected uint8"
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 16 or image.shape[1] < 16:
        return f"image shape is {image.shape}, expected (H, W, 3) with H, W >= 16"
    if float(image[::4, ::4].std()) < MIN_CONTRAST:  # a subsample: the full std costs 2 ms a frame
        return "image is uniform (no texture to detect features on)"
    return None


def detect(image: np.ndarray, n_features: int = 2000, orb: cv2.ORB | None = None,
           grid: tuple[int, int] | None = (16, 12), fast_threshold: int = 10) -> Features:
    """ORB keypoints and descriptors of an RGB image.

    ``grid = (columns, rows)`` spreads the keypoints over the image: ORB alone keeps the
    ``n_features`` strongest corners, which crowd onto the few most contrasted faces (in the paper's
    world 95 of 192 image cells held any of 2,000). With a grid, ORB detects up to five times as many
    candidates (FAST threshold ``fast_threshold``) and each cell keeps its strongest, up to a common
    cap chosen so that about ``n_features`` remain (cells with fewer keep all theirs). ``grid=None``
    is plain ORB. A caller's ``orb`` is used as given (its own count and threshold).
    """
    reason = check_image(image)
    if reason is not None:
        return _empty(reason)
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if orb is None:
        orb = (cv2.ORB_create(nfeatures=n_features) if grid is None
               else cv2.ORB_create(nfeatures=5 * n_features, fastThreshold=fast_threshold))
    try:
        if grid is None:
            keypoints, descriptors = orb.detectAndCompute(gray, None)
        else:
            keypoints = _bucket(orb.detect(gray, None), gray.shape, grid, n_features)
            keypoints, descriptors = orb.compute(gray, keypoints)
    except cv2.error as exc:  # pragma: no cover - defensive: OpenCV rejected the input
        return _empty(f"ORB failed: {exc}")
    if descriptors is None or len(keypoints) == 0:
        return _empty("no features found")
    points = cv2.KeyPoint_convert(keypoints).astype(np.float64)
    ij = np.clip(np.round(points).astype(int), 0, [image.shape[1] - 1, image.shape[0] - 1])
    return Features(points, descriptors, image[ij[:, 1], ij[:, 0]].copy())


def _bucket(keypoints, shape: tuple[int, int], grid: tuple[int, int], n: int) -> list:
    """The strongest keypoints of every grid cell, one cap for all cells, about ``n`` in all."""
    if len(keypoints) <= n:
        return list(keypoints)
    cols, rows = grid
    pts = cv2.KeyPoint_convert(keypoints)
    response = np.fromiter((k.response for k in keypoints), dtype=np.float64, count=len(keypoints))
    cell = (np.minimum(pts[:, 1] * rows // shape[0], rows - 1) * cols
            + np.minimum(pts[:, 0] * cols // shape[1], cols - 1)).astype(np.int64)
    order = np.lexsort((-response, cell))  # by cell, strongest first
    sorted_cells = cell[order]
    first = np.r_[0, np.flatnonzero(np.diff(sorted_cells)) + 1]
    counts = np.diff(np.r_[first, len(order)])
    rank = np.arange(len(order)) - np.repeat(first, counts)
    # Smallest cap c with sum(min(count, c)) >= n: "water filling" over the cells.
    caps = np.arange(1, counts.max() + 1)
    kept = np.minimum(counts[None, :], caps[:, None]).sum(axis=1)
    cap = int(caps[np.searchsorted(kept, n)]) if kept[-1] >= n else int(counts.max())
    chosen = np.sort(order[rank < cap])  # detection order: deterministic and independent of the grid
    return [keypoints[i] for i in chosen]


def match(a: Features, b: Features, ratio: float = 0.8, cross_check: bool = False,
          backend: str = "auto") -> np.ndarray:
    """Index pairs (M, 2) of nearest neighbours in Hamming space passing the ratio test.

    ``cross_check`` additionally keeps only mutual nearest neighbours. ``backend``: ``"auto"``
    finds the two nearest neighbours with the compiled brute force of ``hamming.c`` where a C
    compiler is available (the same pairs as OpenCV's, about four times faster), else with
    OpenCV's ``BFMatcher``; ``"opencv"`` always uses OpenCV.
    """
    if backend not in ("auto", "opencv"):
        raise ValueError(f"backend {backend!r} is not 'auto' or 'opencv'")
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    nearest = nearest_two(a.descriptors, b.descriptors) if backend == "auto" else None
    if nearest is not None:
        index, first, second = nearest
        good = np.flatnonzero(first < ratio * second)
        out = np.stack([good, index[good]], axis=1).astype(np.int64)
    else:
        pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a.descriptors, b.descriptors, k=2)
        good = [(m[0].queryIdx, m[0].trainIdx) for m in pairs
                if len(m) == 2 and m[0].distance < ratio * m[1].distance]
        out = np.array(good, dtype=np.int64).reshape(-1, 2)
    if cross_check and len(out):
        back = cv2.BFMatcher(cv2.NORM_HAMMING).match(b.descriptors, a.descriptors)
        best = {m.queryIdx: m.trainIdx for m in back}
        out = out[[best.get(j) == i for i, j in out]]
    return out


_HAMMING: tuple[ctypes.PyDLL | None, str] | None = None


def hamming_library() -> tuple[ctypes.PyDLL | None, str]:
    """The compiled brute-force matcher (``hamming.c``, built and cached on first use) and a status
    line; (None, reason) without a C compiler. Once per process."""
    global _HAMMING
    if _HAMMING is None:
        flags = ["-O2"]
        if platform.machine().lower() in ("x86_64", "amd64") and _cpu_has("popcnt"):
            flags.append("-mpopcnt")  # the instruction, not GCC's portable bit-counting routine
        lib, status = load_c_library(Path(__file__).with_name("hamming.c"), "perception", flags)
        if lib is not None:
            vp, i = ctypes.c_void_p, ctypes.c_int
            lib.fr_hamming_knn2.argtypes, lib.fr_hamming_knn2.restype = [vp, i, vp, i, vp, vp, vp], None
        _HAMMING = (lib, status)
    return _HAMMING


def _cpu_has(flag: str) -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and flag in line.split() for line in f)
    except OSError:
        return False


def nearest_two(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """For each row of ``a`` (N, 32) uint8: the index of its nearest row of ``b`` (M >= 2) in Hamming
    distance, that distance and the second nearest's, by the compiled matcher; None when it is not
    available or the descriptors are not 32-byte rows."""
    lib = hamming_library()[0]
    if (lib is None or a.dtype != np.uint8 or b.dtype != np.uint8 or a.ndim != 2 or b.ndim != 2
            or a.shape[1] != DESCRIPTOR_BYTES or b.shape[1] != DESCRIPTOR_BYTES or len(b) < 2):
        return None
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    index, first, second = (np.empty(len(a), dtype=np.int32) for _ in range(3))
    lib.fr_hamming_knn2(a.ctypes.data, len(a), b.ctypes.data, len(b), index.ctypes.data, first.ctypes.data,
                        second.ctypes.data)
    return index, first, second


TRACK_LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
FB_TOLERANCE = 0.5  # px: a track that does not lead back to within this of its start is lost


def track(gray0: np.ndarray, gray1: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 2) of grey image ``gray0`` followed into ``gray1`` by pyramidal Lucas-Kanade,
    with a forward-backward check: the moved points (N, 2) and the mask of those kept."""
    start = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 1, 2)
    if len(start) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=bool)
    moved, status, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, start, None, **TRACK_LK)
    back, status_b, _ = cv2.calcOpticalFlowPyrLK(gray1, gray0, moved, None, **TRACK_LK)
    fb = np.linalg.norm((back - start).reshape(-1, 2), axis=1)
    return moved.reshape(-1, 2), (status.ravel() == 1) & (status_b.ravel() == 1) & (fb < FB_TOLERANCE)


SUBPIXEL_LK = dict(winSize=(11, 11), maxLevel=1, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3),
                   flags=cv2.OPTFLOW_USE_INITIAL_FLOW)


def refine_subpixel(left: np.ndarray, right: np.ndarray, p_left: np.ndarray, p_right: np.ndarray,
                    max_shift: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Matched right-image points refined to sub-pixel accuracy by Lucas-Kanade from the left points.

    ORB keypoints sit on the integer grid of their pyramid level (0.25 px median epipolar residual
    in the paper's world); the refined ones reach 0.05 px. Returns the refined points (N, 2) and a
    mask of those that converged within ``max_shift`` px of the ORB match (the rest keep their match).
    """
    p_left = np.ascontiguousarray(p_left, dtype=np.float32).reshape(-1, 1, 2)
    start = np.ascontiguousarray(p_right, dtype=np.float32).reshape(-1, 1, 2)
    if len(start) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=bool)
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    try:
        moved, status, _ = cv2.calcOpticalFlowPyrLK(gl, gr, p_left, start.copy(), None, **SUBPIXEL_LK)
    except cv2.error:  # pragma: no cover - defensive: the inputs were checked upstream
        return start.reshape(-1, 2).astype(float), np.zeros(len(start), dtype=bool)
    moved = moved.reshape(-1, 2).astype(float)
    ok = (status.ravel() == 1) & (np.linalg.norm(moved - start.reshape(-1, 2), axis=1) < max_shift)
    return np.where(ok[:, None], moved, start.reshape(-1, 2)), ok
