"""What the pipeline's half-pixel principal point costs the map (a known error, docs/decisions.md).

MuJoCo renders the optical axis at the image's geometric centre, ``((W - 1) / 2, (H - 1) / 2)``
in OpenCV's pixel coordinates (:func:`flexrig_env.perception.camera.rendered_intrinsics`), where
``CameraParams.intrinsics``, which the pipeline is given, puts it at ``(W / 2, H / 2)``. This
replays the reconstruction benchmark's recording of the paper's flight (both drones on the
reference controller, the follower's odometry with its 0.5 degree attitude bias and 0.02 degree
noise) on the paper's world and the two other benchmark worlds through the default pipeline twice,
with each principal point, and reports the map's median and precision at 5 cm (every voxel and
the confirmed ones) and its completeness of the cells both cameras of a keyframe saw.

    python benchmarks/principal_point.py [--duration 40] [--worlds 7 8 9]

Writes ``benchmarks/results/principal_point.json``. One core, pinned.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

from _common import machine, pin_to_one_core, write_json
from reconstruction import follower_odometry, paper_flight, record_flight

from flexrig_env.perception.camera import rendered_intrinsics


def figures(flight: dict) -> dict:
    return {"every_voxel": {k: flight["map_all"][k] for k in ("median", "precision_5cm", "points")},
            "confirmed": {k: flight["map_confirmed"][k] for k in ("median", "precision_5cm", "points")},
            "completeness_stereo_seen": flight["completeness_of_stereo_seen_cells"],
            "relative_rotation_error_deg": flight["relative_rotation_error_deg"]["median"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--worlds", type=int, nargs="+", default=[7, 8, 9], help="world seeds (7: the paper's)")
    parser.add_argument("--out", default="benchmarks/results/principal_point.json")
    args = parser.parse_args()
    core = pin_to_one_core()
    worlds = {}
    for seed in args.worlds:
        env, frames = record_flight(args.duration, seed)
        odometry = follower_odometry(frames, 0.5, 0.02)
        worlds[str(seed)] = row = {
            "params_intrinsics": figures(paper_flight(env, frames, odometry)),
            "rendered_intrinsics": figures(paper_flight(env, frames, odometry,
                                                        intrinsics=rendered_intrinsics(env.scenario.camera)))}
        env.close()
        print(f"world {seed}: " + ", ".join(f"{k}: median {100 * v['every_voxel']['median']:.2f} cm (confirmed "
                                            f"{100 * v['confirmed']['median']:.2f}), rotation "
                                            f"{v['relative_rotation_error_deg']:.4f} deg" for k, v in row.items()),
              flush=True)
    payload = {"benchmark": "principal_point", "machine": machine(), "pinned_core": core, "duration_s": args.duration,
               "odometry": {"follower_attitude_bias_deg": 0.5, "follower_attitude_noise_deg": 0.02},
               "worlds": worlds}
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
