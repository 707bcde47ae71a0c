"""The closed-form stereo error model of the predicted map, its fitted parameters, and the dense matcher's window.

:func:`stereo_error` is a triangulated point's error from the rig's geometry; :data:`CALIBRATED`
holds the parameters fitted to real SfM flights (``benchmarks/fit_predicted_map.py``); the
pipeline's own settings (depth limits, keyframe rule) are read from the pipeline, so that the model
follows it. :mod:`.predicted` uses these to predict the map; the adaptive baseline rule, to choose
a baseline.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import numpy as np

from flexrig_env.perception.dense import MAX_DISPARITIES, DenseConfig
from flexrig_env.perception.pipeline import SfMPipeline

PIPELINE_DEFAULTS = {name: p.default for name, p in inspect.signature(SfMPipeline).parameters.items()
                     if p.default is not inspect.Parameter.empty}
REFERENCE_PARALLAX = 0.2  # rad: about a 1 m baseline at 5 m
TOLERANCE = 0.05  # m: a point "within 5 cm" of the surface, as completeness counts it
# The pipeline's settings that shape what it maps, from the pipeline itself (one source).
MAX_DEPTH = PIPELINE_DEFAULTS["max_depth"]  # m: also the stereo-seen cells' max_range
DENSE_MIN_DEPTH = PIPELINE_DEFAULTS["dense_min_depth"]
KEYFRAME_RATIO, MAX_INTERVAL = PIPELINE_DEFAULTS["keyframe_ratio"], PIPELINE_DEFAULTS["max_interval"]
DENSE_MAX_DEPTH, SEARCH_BEYOND = DenseConfig().max_depth, DenseConfig().search_beyond


@dataclass(frozen=True)
class StereoErrorParams:
    """The model's parameters (see :func:`stereo_error` and :meth:`PredictedMap.observe`).

    Attributes:
        pixel_sigma: matching noise per ray (px).
        rotation_sigma_deg: relative-rotation uncertainty (degrees) of a keyframe pair whose
            median parallax over the cells both see is ``REFERENCE_PARALLAX``; it grows as
            ``(parallax / REFERENCE_PARALLAX) ** rotation_parallax_power``: a wider viewpoint change
            between the two images leaves fewer features that match (ORB is not affine invariant).
        floor_sigma: error floor (m): the map's 5 cm voxels, rendering, discretisation.
        outlier_fraction: points placed anywhere within a metre (mismatches).
        dense_fill_floor, dense_fill_cube: chance that block matching fills an in-window cell of
            ample footprint seen face on (texture: the floor's noise, the cubes' patterns).
        footprint_px: footprint (px) below which the texture left to match fades (1 - exp(-A / this)):
            far and grazing surfaces are minified, their fine texture filtered away.
        gradient_limit: disparity gradient (px of disparity per px) at which block matching's
            chance halves; it fades over ``gradient_width``. A plane of normal n at distance c from
            the left camera has the gradient ``b |n x axis| / c``: the floor's is b / altitude.
        feature_density: matched ORB features per pixel of a cell's footprint.
        min_shared_cells: a keyframe whose two views share fewer cells fails (too few matches).
    """

    pixel_sigma: float = 0.5
    rotation_sigma_deg: float = 0.02
    rotation_parallax_power: float = 0.0
    floor_sigma: float = 0.01
    outlier_fraction: float = 0.02
    dense_fill_floor: float = 0.9
    dense_fill_cube: float = 0.9
    footprint_px: float = 100.0
    gradient_limit: float = 0.6
    gradient_width: float = 0.1
    feature_density: float = 0.003
    min_shared_cells: int = 10


# Fitted by `python benchmarks/fit_predicted_map.py` on the records of `benchmarks/predicted_map.py
# record`: the nine flights on worlds 11, 12 and 13 (validated on worlds 7, 8 and 9).
CALIBRATED = StereoErrorParams(pixel_sigma=0.143, rotation_sigma_deg=0.0495, rotation_parallax_power=1.26,
                               floor_sigma=0.0132, outlier_fraction=0.0372, dense_fill_floor=0.904,
                               dense_fill_cube=0.887, footprint_px=66.8, gradient_limit=0.611, gradient_width=0.113,
                               feature_density=2.51e-4)


def rotation_sigma(parallax: float, params: StereoErrorParams = CALIBRATED) -> float:
    """A keyframe pair's relative-rotation uncertainty (degrees) at a median ``parallax`` (rad)."""
    return params.rotation_sigma_deg * (max(parallax, 1e-3) / REFERENCE_PARALLAX) ** params.rotation_parallax_power


def stereo_error(range_left, range_right, parallax, cos_incidence, focal: float,
                 params: StereoErrorParams = CALIBRATED, rotation_deg: float | None = None) -> np.ndarray:
    """Standard deviation (m) of a triangulated point's distance to its surface.

    A right ray off by ``dphi`` (radians) moves the intersection along the left ray by
    ``range_right * dphi / sin(parallax)``; ``dphi`` is the two rays' pixel noise and the pair's
    rotation error, ``sqrt(2 (pixel_sigma / f)^2 + rotation_sigma^2)``. Seen face on with the
    baseline across the rays this is the textbook ``z^2 sigma / (f b)``. Normal to the surface it
    is scaled by the cosine of the left ray's incidence, and added in quadrature to the floor.
    ``rotation_deg``: the pair's rotation uncertainty (default: ``params.rotation_sigma_deg``).
    """
    rotation = params.rotation_sigma_deg if rotation_deg is None else rotation_deg
    dphi = np.sqrt(2.0 * (params.pixel_sigma / focal) ** 2 + np.radians(rotation) ** 2)
    along = np.asarray(range_right) * dphi / np.maximum(np.sin(parallax), 1e-9)
    return np.sqrt(params.floor_sigma ** 2 + (along * np.asarray(cos_incidence)) ** 2)


def within_probability(sigma, params: StereoErrorParams = CALIBRATED, tol: float = TOLERANCE) -> np.ndarray:
    """P(|e| <= tol) for the error model: a normal of ``sigma`` but for the outliers."""
    from scipy.special import erf

    return (1.0 - params.outlier_fraction) * erf(tol / (math.sqrt(2.0) * np.asarray(sigma)))


def dense_window(focal: float, baseline: float, nearest: float) -> tuple[float, float]:
    """Depths (m, along the left axis) that :func:`.dense.dense_points` can return for a keyframe:
    the pipeline's range (from the nearest features' depth) cut by the disparity search."""
    z_lo = max(0.5, min(DENSE_MIN_DEPTH, 0.9 * nearest))
    fb = focal * baseline
    lo = max(0, math.floor(fb / (SEARCH_BEYOND * DENSE_MAX_DEPTH)))
    span = min(MAX_DISPARITIES, 16 * math.ceil((fb / z_lo - lo + 1) / 16.0))
    return max(z_lo, fb / max(lo + span - 1.5, 1e-9)), min(DENSE_MAX_DEPTH, fb / (lo + 0.5))
