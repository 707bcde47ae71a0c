"""Dense disparity on a keyframe pair once its relative pose is known: the map between the features.

A keyframe pair whose relative pose has been estimated (and fused with odometry) is a calibrated
stereo rig for that instant. Rectified (``cv2.stereoRectify`` with the pair's ``R`` and metric
``t``), its epipolar lines are image rows, and OpenCV's block matcher (``cv2.StereoBM``) finds a
disparity for every textured pixel. Sparse ORB features fill about a third of the surface cells
that both cameras see (corners crowd on texture edges); the block matcher fills the rest of what
has texture. Why BM and not semi-global matching: on this world's rendered pairs with the true
pose, BM (9 px blocks) put 95% of its points within 5 cm in 22 ms, SGBM 82% in 96 ms.

Checks, each reported as a reason and never raised: unusable images (:func:`.features.check_image`),
a right camera that is not to the right of the left one (a vertical or reversed baseline
rectifies to columns, not rows), a zero baseline, images of different sizes, and OpenCV errors.
The disparity range searched is set by the depth range (``min_depth``..``max_depth``): a surface
nearer than ``min_depth`` has a disparity outside the search and is left out rather than matched
wrongly. Both images are padded on the left before matching: OpenCV's matcher leaves the left
``min + number of disparities`` columns (a third of the image here) without disparity; matching
that margin took the benchmark flight's confirmed completeness of the two-camera cells from 0.47
to 0.56.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from flexrig_env.perception.camera import CameraPose
from flexrig_env.perception.features import check_image
from flexrig_env.perception.slant import refine_slanted

MAX_DISPARITIES = 256  # the block matcher's widest search (a multiple of 16)
MIN_HORIZONTAL = 0.8  # the baseline's x component (left camera frame) over its length


@dataclass(frozen=True)
class DenseConfig:
    """Block matching on the rectified pair.

    Args:
        block_size: odd matching window (px).
        uniqueness: percent by which the best match must beat the second best.
        texture_threshold: windows with less texture than this are left without disparity.
        step: keep one pixel in ``step`` along each image axis (the map's voxels are 5 cm: at 6 m a
            pixel spans 1 cm, so denser samples only repeat one another).
        max_consistency_px: left-right consistency tolerance (OpenCV's ``disp12MaxDiff``).
        max_depth: farthest dense point (m; None: the pipeline's ``max_depth``). Over a 1 m baseline
            a block-matched point's depth error grows as z^2 with the keyframe's rotation error about
            the vertical axis (0.016 degrees per keyframe from odometry's noise: 2 cm at 9 m); on the
            benchmark flight points out to 10 m took the confirmed map's precision at 5 cm from 0.94
            to 0.86.
        search_beyond: the disparity search reaches this many times ``max_depth`` (points beyond
            ``max_depth`` are then dropped): a surface just beyond the kept range, searched only
            within it, matches at a wrong, nearer disparity where its silhouette meets the sky.
            On the benchmark flight with the true pose, 1.0 left 1.1% of the points more than 30
            cm off (stripes along the far cubes' edges in the first seconds), 1.5 left 0.06%.
            Surfaces beyond the search can still do it; searching to infinity would cost half
            as much matching again.
        lone_edge: leave out the pixels whose matching window holds more than this fraction of
            its gradient energy in the horizontal gradient (1.0: keep every pixel). Such a window holds one
            vertical edge and little else: where that edge is an occluding contour (a box's side
            against the sky or a farther surface), the window finds the contour's disparity on both
            sides of it, and the pixels just beyond the silhouette take the near surface's depth
            (border bleeding, Okutomi and Kanade 1994; Hirschmueller 2005). On the error budget's
            three worlds with the true pose, points whose window's fraction exceeds 0.95 were
            4.3-5.7% of the block-matched points and held 69-74% of those more than 5 cm off
            (``benchmarks/map_error_sources.py``, docs/decisions.md).
        slanted: refine each match where a disparity slope along the columns explains its window
            better (:func:`.slant.refine_slanted`: the floor, whose disparity grows by baseline
            over height per row, which a square window does not follow).
    """

    block_size: int = 9
    uniqueness: int = 15
    texture_threshold: int = 10
    step: int = 3
    max_consistency_px: int = 1
    max_depth: float | None = 8.0
    search_beyond: float = 1.5
    lone_edge: float = 1.0
    slanted: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.block_size, int) and self.block_size >= 5 and self.block_size % 2 == 1):
            raise ValueError(f"block_size must be an odd int >= 5, got {self.block_size!r}")
        if not (isinstance(self.step, int) and self.step >= 1):
            raise ValueError(f"step must be an int >= 1, got {self.step!r}")
        if not (isinstance(self.search_beyond, (int, float)) and self.search_beyond >= 1.0):
            raise ValueError(f"search_beyond must be a number >= 1, got {self.search_beyond!r}")
        if not (isinstance(self.lone_edge, (int, float)) and not isinstance(self.lone_edge, bool)
                and 0.5 <= self.lone_edge <= 1.0):
            raise ValueError(f"lone_edge must be a fraction in [0.5, 1] (1: off), got {self.lone_edge!r}")
        if not isinstance(self.slanted, bool):
            raise ValueError(f"slanted must be True or False, got {self.slanted!r}")
        for name in ("uniqueness", "texture_threshold", "max_consistency_px"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")


@dataclass
class DenseCloud:
    """World points (N, 3) with colours (N, 3) uint8 from one pair; ``reason`` when there are none."""

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    reason: str | None = None
    disparity_range: tuple[int, int] = (0, 0)  # (min, number) searched, px in the rectified image
    # The matched pixels' rays (N, 3), z = 1, in the left and the right camera frames (undistorted):
    # what the matcher measured, independent of the pose that rectified the pair.
    rays: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.points)


def dense_points(left: np.ndarray, right: np.ndarray, K: np.ndarray, dist: np.ndarray | None, R: np.ndarray,
                 t: np.ndarray, left_pose: CameraPose, min_depth: float, max_depth: float,
                 config: DenseConfig | None = None) -> DenseCloud:
    """Points of the pair's textured surfaces between ``min_depth`` and ``max_depth`` (m, along the
    left camera's axis), in the world, from RGB images, intrinsics, the relative pose
    ``x_right = R x_left + t`` (``t`` metric) and the left camera's pose."""
    config = config or DenseConfig()
    bad = check_image(left) or check_image(right)
    if bad is not None:
        return DenseCloud(reason=f"frame skipped: {bad}")
    if left.shape != right.shape:
        return DenseCloud(reason=f"image shapes differ: {left.shape} vs {right.shape}")
    t = np.asarray(t, dtype=float).reshape(3)
    baseline = float(np.linalg.norm(t))
    if baseline < 1e-3:
        return DenseCloud(reason=f"baseline {baseline:.2g} m: no disparity to measure")
    centre = -np.asarray(R, dtype=float).T @ t  # the right camera's centre in the left camera's frame
    if centre[0] < MIN_HORIZONTAL * baseline:
        return DenseCloud(reason=f"the right camera is not to the right of the left one (t = {t.round(3).tolist()})")
    if not (0 < min_depth < max_depth):
        return DenseCloud(reason=f"empty depth range {min_depth:.2f}..{max_depth:.2f} m")
    h, w = left.shape[:2]
    d = np.zeros((1, 5)) if dist is None else np.asarray(dist, dtype=float).reshape(1, -1)
    try:
        R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(K, d, K, d, (w, h), np.asarray(R, dtype=float),
                                                    t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
        f, cx, cy = P1[0, 0], P1[0, 2], P1[1, 2]
        fb = -P2[0, 3]  # f times the rectified baseline
        lo = max(0, int(math.floor(fb / (config.search_beyond * max_depth))))
        span = min(MAX_DISPARITIES, 16 * int(math.ceil((fb / min_depth - lo + 1) / 16.0)))
        maps_l = cv2.initUndistortRectifyMap(K, d, R1, P1, (w, h), cv2.CV_16SC2)
        maps_r = cv2.initUndistortRectifyMap(K, d, R2, P2, (w, h), cv2.CV_16SC2)
        color_l = cv2.remap(left, *maps_l, cv2.INTER_LINEAR)
        gray_l = cv2.cvtColor(color_l, cv2.COLOR_RGB2GRAY)
        gray_r = cv2.cvtColor(cv2.remap(right, *maps_r, cv2.INTER_LINEAR), cv2.COLOR_RGB2GRAY)
        matcher = cv2.StereoBM_create(numDisparities=span, blockSize=config.block_size)
        matcher.setMinDisparity(lo)
        matcher.setUniquenessRatio(config.uniqueness)
        matcher.setTextureThreshold(config.texture_threshold)
        matcher.setSpeckleWindowSize(100)
        matcher.setSpeckleRange(2)
        matcher.setDisp12MaxDiff(config.max_consistency_px)
        # The matcher leaves the left (min + number of disparities) columns without disparity
        # (their search would leave the right image): padded, both images are matched there too
        # (by the number of disparities: a pixel left of the smallest disparity has no match).
        pad = span
        disparity = matcher.compute(cv2.copyMakeBorder(gray_l, 0, 0, pad, 0, cv2.BORDER_REPLICATE),
                                    cv2.copyMakeBorder(gray_r, 0, 0, pad, 0, cv2.BORDER_REPLICATE))[:, pad:]
    except cv2.error as exc:
        return DenseCloud(reason=f"OpenCV failed on the pair: {str(exc).strip().splitlines()[-1]}")
    s = config.step
    v, u = np.mgrid[s // 2:h:s, s // 2:w:s]
    disp = disparity[v, u].astype(np.float64) / 16.0  # fixed point, 4 fractional bits
    # Invalid pixels are lo - 1; a disparity at either end of the search is a clipped match.
    ok = (disp > lo + 0.5) & (disp < lo + span - 1.5)
    if config.lone_edge < 1.0:
        ok &= ~lone_edges(gray_l, config.block_size, config.lone_edge)[v, u]
    u, v, disp = u[ok], v[ok], disp[ok]
    z = fb / disp
    keep = (z >= min_depth) & (z <= max_depth)
    u, v, z = u[keep], v[keep], z[keep]
    disp = disp[keep]
    if config.slanted:
        disp = refine_slanted(gray_l, gray_r, u, v, disp, config.block_size)[0]
        z = fb / disp
        keep = (z >= min_depth) & (z <= max_depth)
        u, v, z, disp = u[keep], v[keep], z[keep], disp[keep]
    rect = np.stack([(u - cx) * z / f, (v - cy) * z / f, z], axis=1)
    cam = rect @ R1  # x_rect = R1 x_cam
    world = cam @ left_pose.rotation.T + left_pose.position
    right_rays = np.stack([(u - disp - cx) / f, (v - cy) / f, np.ones(len(u))], axis=1) @ R2
    rays = (cam / cam[:, 2:3], right_rays / right_rays[:, 2:3])
    return DenseCloud(world, color_l[v, u], None if len(world) else "no disparity found", (lo, span), rays)


def lone_edges(gray: np.ndarray, block_size: int, fraction: float) -> np.ndarray:
    """Mask of the pixels of ``gray`` whose ``block_size`` window holds more than ``fraction`` of
    its gradient energy (Sobel, summed over the window) in the horizontal gradient: a lone vertical
    edge (:attr:`DenseConfig.lone_edge`). A window without any gradient is not one."""
    g = gray.astype(np.float32)
    window = (block_size, block_size)
    gxx = cv2.blur(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) ** 2, window)
    gyy = cv2.blur(cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) ** 2, window)
    return gxx > fraction * (gxx + gyy) + 1e-6


def retriangulate(cloud: DenseCloud, R: np.ndarray, t: np.ndarray, left_pose: CameraPose, min_depth: float,
                  max_depth: float) -> DenseCloud:
    """``cloud``'s matched pixels triangulated again with another relative pose ``x_right = R x_left
    + t`` (``t`` metric): the point of each left ray nearest to its right ray, kept between
    ``min_depth`` and ``max_depth`` along the left camera's axis.

    For a pose corrected by a small rotation (the pipeline's provisional keyframes once the bias
    estimate settles) this is what matching the pair again would give, at a small part of the
    cost: the matches were found along the old rectification's rows, which a correction of a few
    hundredths of a degree moves by less than a tenth of a pixel. With the pose that rectified the
    pair it returns the cloud's own points."""
    if cloud.rays is None or len(cloud) == 0:
        return DenseCloud(reason=cloud.reason or "no rays to triangulate", disparity_range=cloud.disparity_range)
    r1, r2 = cloud.rays
    R, t = np.asarray(R, dtype=float), np.asarray(t, dtype=float).reshape(3)
    d1 = r1 @ R.T  # the left rays in the right camera's frame: a d1 + t = b r2
    a11, a12, a22 = (d1 * d1).sum(axis=1), -(d1 * r2).sum(axis=1), (r2 * r2).sum(axis=1)
    b1, b2 = -(d1 @ t), r2 @ t
    det = a11 * a22 - a12 * a12
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (b1 * a22 - a12 * b2) / det  # along the left ray, whose z is 1
    keep = np.isfinite(depth) & (depth >= min_depth) & (depth <= max_depth)
    cam = r1[keep] * depth[keep, None]
    world = cam @ left_pose.rotation.T + left_pose.position
    return DenseCloud(world, cloud.colors[keep], None if len(world) else "no point in the depth range",
                      cloud.disparity_range, (r1[keep], r2[keep]))
