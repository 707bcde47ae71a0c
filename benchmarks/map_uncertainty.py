"""Is a voxel's uncertainty (``map.ply``'s) honest? The map's predicted uncertainty against its true error.

Each voxel of the online map carries its point's standard deviation, predicted by the stereo
model (:meth:`flexrig_env.perception.map.VoxelMap.uncertainty`: every merged point uncertain
along its ray by ``z^2 sigma_d / (f b)``, independent points averaged). This flies the paper's
flight (the reconstruction benchmark's recording: both drones on the reference controller, 20 Hz in
formation, the follower's odometry with its 0.5 degree attitude bias and 0.02 degree noise) on the
paper's world and the two other benchmark worlds through the default pipeline, and compares each
voxel's uncertainty with its distance to the true surfaces (the error's component across the
surface: a lower bound of the point's error, which is all the truth measures):

- per fifth of the voxels by uncertainty: its median uncertainty, the median distance and the
  precision at 5 cm there, and the rank correlation (Spearman) of the two over every voxel;
- the ratio of distance to uncertainty (median, and the fraction within 2 sigma);
- keeping the voxels below an uncertainty threshold (90%, 75% and 50% of them) against keeping
  the confirmed ones (seen by two or more keyframes): median, precision at 5 cm and completeness
  of the cells both cameras of a keyframe saw.

    python benchmarks/map_uncertainty.py [--duration 40] [--worlds 7 8 9]

Writes ``benchmarks/results/map_uncertainty.json``. One core, pinned.
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from _common import machine, pin_to_one_core, write_json
from reconstruction import follower_odometry, paper_flight, recordings, recordings_parser

from flexrig_env.perception.evaluation import completeness, map_accuracy

KEEP = (0.9, 0.75, 0.5)  # fractions of the voxels kept by uncertainty


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Rank correlation (no ties expected in continuous values)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def subset(points: np.ndarray, keep: np.ndarray, flight: dict, world) -> dict:
    acc = map_accuracy(points[keep], world)
    return {"voxels": int(keep.sum()), "median_m": acc["median"], "precision_5cm": acc["precision_5cm"],
            "completeness_stereo_seen": completeness(points[keep], world, flight["_cells"], flight["_stereo_seen"])}


def calibration(flight: dict, world) -> dict:
    vmap = flight["_map"]
    points, sigma = vmap.points, vmap.uncertainty()
    if not np.isfinite(sigma).all():
        raise RuntimeError("the pipeline merged a point without its uncertainty")
    dist = world.distance_to_surface(points)
    fifths = np.array_split(np.argsort(sigma), 5)
    bins = [{"uncertainty_median_m": float(np.median(sigma[i])), "distance_median_m": float(np.median(dist[i])),
             "precision_5cm": float((dist[i] <= 0.05).mean()), "voxels": int(len(i))} for i in fifths]
    by_uncertainty = {f"{int(100 * f)}%": subset(points, sigma <= np.quantile(sigma, f), flight, world) for f in KEEP}
    return {"voxels": int(len(points)), "spearman_distance_uncertainty": spearman(dist, sigma),
            "distance_over_uncertainty_median": float(np.median(dist / sigma)),
            "within_2_sigma": float((dist <= 2 * sigma).mean()), "fifths_by_uncertainty": bins,
            "every_voxel": subset(points, np.ones(len(points), bool), flight, world),
            "kept_by_uncertainty": by_uncertainty, "confirmed": subset(points, vmap.confirmed(2), flight, world)}


def main() -> None:
    parser = recordings_parser(__doc__, "map_uncertainty")
    args = parser.parse_args()
    core = pin_to_one_core()
    worlds = {}
    for seed, env, frames in recordings(args.duration, args.worlds):
        flight = paper_flight(env, frames, follower_odometry(frames, 0.5, 0.02))
        worlds[str(seed)] = row = calibration(flight, env.world)
        print(f"world {seed}: Spearman {row['spearman_distance_uncertainty']:.2f}, distance / uncertainty "
              f"{row['distance_over_uncertainty_median']:.2f} (median), within 2 sigma {row['within_2_sigma']:.2f}; "
              "fifths: " + ", ".join(f"{100 * b['uncertainty_median_m']:.2f} -> {100 * b['distance_median_m']:.2f} cm"
                                     for b in row["fifths_by_uncertainty"]), flush=True)
    payload = {"benchmark": "map_uncertainty", "machine": machine(), "pinned_core": core, "duration_s": args.duration,
               "odometry": {"follower_attitude_bias_deg": 0.5, "follower_attitude_noise_deg": 0.02},
               "worlds": worlds}
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
