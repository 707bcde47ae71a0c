"""How a voxel's points become its point: the plain mean (the default) against two weighted means.

The COLMAP issue's section 3 asks for a map whose median error is at most 0.5 cm; this measures
what fusing each voxel's points by their stereo uncertainty buys over the plain mean: weighted by
each point's scalar ``1 / sigma^2`` (``"inverse_variance"``: ``sigma = z^2 sigma_d / (f b)``, its
depth's) or by its information matrix (``"information"``, :func:`flexrig_env.perception.map.
stereo_information`: uncertain along its viewing ray by ``z / b`` times more than across it). The
paper's flight (the reconstruction benchmark's recording: both drones on the reference controller,
20 Hz in formation, the follower's odometry with its 0.5 degree attitude bias) on the paper's world
and the two other benchmark worlds, replayed through the default pipeline with each
``map_fusion``: the map's median and p90 distance to the true surfaces and its precision at 5 cm,
over every voxel and the confirmed ones, its completeness of the cells both cameras of a keyframe
saw, and the time per keyframe. One core, pinned.

    python benchmarks/map_fusion.py [--duration 40] [--worlds 7 8 9]

Writes ``benchmarks/results/map_fusion.json``.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

from _common import machine, pin_to_one_core, write_json
from reconstruction import follower_odometry, paper_flight, recordings, recordings_parser

FUSIONS = ("mean", "inverse_variance", "information")
KEYS = ("median", "p90", "precision_5cm", "points")


def figures(flight: dict) -> dict:
    return {"every_voxel": {k: flight["map_all"].get(k) for k in KEYS},
            "confirmed": {k: flight["map_confirmed"].get(k) for k in KEYS},
            "completeness_of_stereo_seen_cells": flight["completeness_of_stereo_seen_cells"],
            "ms_per_keyframe": flight["ms_per_keyframe"]["mean"], "keyframes": flight["keyframes"]}


def main() -> None:
    parser = recordings_parser(__doc__, "map_fusion")
    args = parser.parse_args()
    core = pin_to_one_core()
    worlds = {}
    for seed, env, frames in recordings(args.duration, args.worlds):
        odometry = follower_odometry(frames, 0.5, 0.02)
        worlds[str(seed)] = {f: figures(paper_flight(env, frames, odometry, map_fusion=f)) for f in FUSIONS}
        row = worlds[str(seed)]
        print(f"world {seed}: median every voxel " + ", ".join(
            f"{f} {100 * row[f]['every_voxel']['median']:.2f} cm" for f in FUSIONS) + "; confirmed " + ", ".join(
            f"{f} {100 * row[f]['confirmed']['median']:.2f} cm" for f in FUSIONS), flush=True)
    payload = {"benchmark": "map_fusion", "machine": machine(), "pinned_core": core, "duration_s": args.duration,
               "odometry": {"follower_attitude_bias_deg": 0.5, "follower_attitude_noise_deg": 0.02},
               "worlds": worlds}
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
