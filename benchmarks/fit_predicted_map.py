"""Fit the predicted map's parameters to the real pipeline's flights on the fit worlds (11, 12, 13).

Reads the records of ``benchmarks/predicted_map.py record`` and prints a ``StereoErrorParams`` to
ship as ``flexrig_env.perception.predicted.CALIBRATED``.

1. Errors, from each keyframe's block-matched points (their range error along the left ray, turned
   into the right ray's angle, ``along sin(parallax) / range_right``): the median per keyframe is that
   keyframe's relative-rotation error (common to all its points), whose spread gives
   ``rotation_sigma_deg``; the scatter about it, ``pixel_sigma``. The floor and the outlier fraction
   then maximise the likelihood of the points' distances to the surface.
2. Coverage, from the cells both cameras of each real keyframe saw: the fills, the incidence limit
   and the feature density maximise the likelihood of which of them the map holds within 5 cm.

    python benchmarks/fit_predicted_map.py [--cache /tmp/flexrig_predicted_map]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

import numpy as np
from predicted_map import FIT_WORLDS, _pose, flights, load, world_env
from scipy.optimize import minimize
from scipy.special import expit, logit

from flexrig_env.perception.predicted import (
    StereoErrorParams,
    LEVELS,
    REFERENCE_PARALLAX,
    PredictedMap,
    match_probabilities,
    merge_levels,
    stereo_error,
)
from flexrig_env.perception.predicted import (
    rotation_sigma as rotation_sigma_of,
    within_probability,
)


def fit_errors(samples: np.ndarray, parallaxes: dict, focal: float, params):
    """Stage 1 on the points (columns: range_left, range_right, parallax, cos, distance, along, keyframe);
    ``parallaxes``: each keyframe's median parallax (rad) (by its key)."""
    r_l, r_r, parallax, cos_l, dist, along, key = samples.T
    inlier = np.abs(along) < 0.5
    angle = along * np.sin(parallax) / r_r
    rot, scatter, views = [], [], []
    for k in np.unique(key[inlier]):
        a = angle[inlier & (key == k)]
        if len(a) >= 50:
            rot.append(np.median(a))
            scatter.append(a - rot[-1])
            views.append(parallaxes[k])
    rot, views = np.array(rot), np.array(views)
    # log|x| of a zero-mean normal has mean log(sigma) - 0.635: a line in log(parallax)
    slope, intercept = np.polyfit(np.log(views / REFERENCE_PARALLAX), np.log(np.abs(rot) + 1e-9), 1)
    rotation_sigma = float(np.degrees(np.exp(intercept + 0.635)))
    scatter = np.concatenate(scatter)
    pixel_sigma = float(1.4826 * np.median(np.abs(scatter)) * focal / math.sqrt(2.0))
    params = dataclasses.replace(params, rotation_sigma_deg=rotation_sigma, pixel_sigma=pixel_sigma,
                                 rotation_parallax_power=float(slope))
    rotation = np.array([rotation_sigma_of(parallaxes[k], params) for k in key])

    def nll(x):
        p = dataclasses.replace(params, floor_sigma=float(np.exp(x[0])), outlier_fraction=float(expit(x[1])))
        s = stereo_error(r_l, r_r, parallax, cos_l, focal, p, rotation)
        normal = 2.0 / (s * math.sqrt(2 * math.pi)) * np.exp(-0.5 * (dist / s) ** 2)
        return -np.log((1 - p.outlier_fraction) * normal + p.outlier_fraction * (dist <= 1.0) + 1e-12).sum()

    res = minimize(nll, [math.log(0.01), logit(0.02)], method="Nelder-Mead")
    params = dataclasses.replace(params, floor_sigma=float(np.exp(res.x[0])), outlier_fraction=float(expit(res.x[1])))
    return params, {"keyframes": len(rot), "points": int(len(samples)), "inliers": int(inlier.sum()),
                    "rotation_errors_deg": np.degrees(rot).round(4).tolist(), "parallaxes": views.round(3).tolist()}


def _coverage_params(params, x):
    return dataclasses.replace(params, dense_fill_floor=float(expit(x[0])), dense_fill_cube=float(expit(x[1])),
                               footprint_px=float(np.exp(x[2])), gradient_limit=float(np.exp(x[3])),
                               gradient_width=float(np.exp(x[4])), feature_density=float(np.exp(x[5])))


def coverage_data(cache: str, names: list[str]) -> list[tuple]:
    """Per fit flight: the observations at its real keyframes and the cells the map held."""
    out = []
    for name, seed in names:
        record, arrays = load(cache, name)
        env = world_env(seed)
        pm = PredictedMap(env.model, env.sim.camera_model, env.world)
        obs = [pm.observe(env.data, _pose(k[:12]), _pose(k[12:])) for k in arrays["keyframes"]]
        out.append((obs, arrays["held"], len(pm.cells)))
    return out


def fit_coverage(data: list[tuple], params, focal: float):
    def nll(x):
        p = _coverage_params(params, x)
        total = 0.0
        for obs, held, n in data:
            uncovered, empty = np.ones((n, len(LEVELS))), np.ones((n, len(LEVELS)))
            seen = np.zeros(n, dtype=bool)
            for o in obs:
                if not len(o.cells):
                    continue
                dense, feature = match_probabilities(o.features, p)
                sigma = stereo_error(o.features["range_left"], o.features["range_right"], o.features["parallax"],
                                     o.features["cos_left"], focal, p, rotation_sigma_of(o.viewpoint, p))
                o = dataclasses.replace(o, p_dense=dense, p_feature=feature, p_within=within_probability(sigma, p))
                uncovered[o.cells], empty[o.cells] = merge_levels(uncovered[o.cells], empty[o.cells], o)
                seen[o.cells] = True
            filled = 1.0 - uncovered[seen].mean(axis=1)
            y = held[seen]
            total -= (np.log(np.clip(filled[y], 1e-9, 1)).sum() + np.log(np.clip(1 - filled[~y], 1e-9, 1)).sum())
        return total

    x0 = [logit(params.dense_fill_floor), logit(params.dense_fill_cube), math.log(params.footprint_px),
          math.log(params.gradient_limit), math.log(params.gradient_width), math.log(params.feature_density)]
    res = minimize(nll, x0, method="Nelder-Mead", options={"maxiter": 1200, "xatol": 1e-3, "fatol": 1e-2})
    return _coverage_params(params, res.x), float(res.fun)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cache", default="/tmp/flexrig_predicted_map")
    args = parser.parse_args()
    names = [(f["name"], f["seed"]) for f in flights() if f["seed"] in FIT_WORLDS
             and os.path.exists(os.path.join(args.cache, f["name"] + ".json"))]
    print("fit flights:", [n for n, _ in names])
    samples = np.vstack([np.column_stack([load(args.cache, n)[1]["samples"][:, :6],
                                          1000 * i + load(args.cache, n)[1]["samples"][:, 6]])
                         for i, (n, _) in enumerate(names)])
    focal = float(world_env(names[0][1]).sim.camera_model.K[0, 0])
    data = coverage_data(args.cache, names)
    parallaxes = {1000 * i + k: o.viewpoint for i, (obs, _, _) in enumerate(data) for k, o in enumerate(obs)}
    params, info = fit_errors(samples, parallaxes, focal, StereoErrorParams())  # from the defaults
    print("errors:", params, info)
    params, nll = fit_coverage(data, params, focal)
    print("coverage nll", nll)
    print("CALIBRATED =", params)


if __name__ == "__main__":
    main()
