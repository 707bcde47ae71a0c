"""What limits the online map: its known error sources taken out one at a time (issue 21, section 3).

The COLMAP issue asks for a map within 0.5 cm of the true surfaces at the median (every voxel) and
0.95 precision at 5 cm. This replays one recording of the paper's flight per world (the
reconstruction benchmark's: both drones on the reference controller, 20 Hz in formation) through
the pipeline, with exact odometry (the env's default sensors, the COLMAP comparison's setting;
``--odometry-bias-deg``/``--odometry-noise-deg`` bias the follower's attitude as the
reconstruction benchmark does), row by row:

- ``default``: the pipeline as the env runs it;
- ``rendered_principal_point``: the pipeline given the renderer's true principal point, half a
  pixel from ``CameraParams.intrinsics``' (docs/decisions.md);
- ``inverse_variance``: each voxel's points weighted by ``1 / sigma^2`` (``map_fusion``);
- ``both``: the two above;
- ``trimmed_bias``: both, and each leader-motion measurement of the bias solved again without
  its outlying points (``bias_trim=2.5``);
- ``odometry_position``: both, and each keyframe pair's translation direction from odometry's
  relative position (``relative_pose="odometry_position"``: the rotation still estimated; what
  the images' loose translation direction costs);
- ``trimmed_bias_odometry_position``: both, the trimmed bias and odometry's translation direction;
- ``odometry_pose``: both, and each keyframe pair triangulated with odometry's relative pose as
  given (``relative_pose="odometry"``: with exact odometry, the true pose; what the pose estimate
  costs);
- ``lone_edge``: the trimmed bias and odometry's translation direction row, and block matching
  without the pixels whose window holds a lone vertical edge (``DenseConfig(lone_edge=0.95)``:
  the border bleeding at occluding contours);
- ``odometry_pose_lone_edge``: the true pose's row with the same filter (what the matching costs
  once the bleeding is out);
- ``slanted``: the ``lone_edge`` row with each block match refined where a disparity slope along
  the columns explains its window better (``DenseConfig(slanted=True)``: the floor);
- ``near_features``: the ``slanted`` row with the triangulated features mapped to 8 m only, as
  far as block matching reaches (``max_depth=8``; 12 by default);
- ``odometry_pose_near_features``: the true pose's row with the three changes above (what the
  matching costs after them);

each with the map's median, p90 and precision at 5 cm over every voxel and the confirmed ones, the
completeness of the cells both cameras of a keyframe saw, the median relative rotation and
translation-direction errors of the keyframe pairs, and the median time per keyframe (ms, on the
pinned core).

    python benchmarks/map_error_budget.py [--duration 40] [--worlds 7 8 9]

Writes ``benchmarks/results/map_error_budget.json``. One core, pinned.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(__file__))

from _common import machine, pin_to_one_core, write_json
from reconstruction import follower_odometry, paper_flight, recordings, recordings_parser

from flexrig_env.perception.camera import rendered_intrinsics
from flexrig_env.perception.dense import DenseConfig

LONE_EDGE = 0.95  # the lone-edge rows' DenseConfig.lone_edge
NEAR_FEATURES = 8.0  # m: the near_features rows' max_depth (DenseConfig's own max_depth)

KEYS = ("median", "p90", "precision_5cm", "points")


def rows(camera) -> dict[str, dict]:
    """The pipeline options of each row (``intrinsics`` goes to paper_flight, the rest to SfMPipeline)."""
    K = rendered_intrinsics(camera)
    both = {"intrinsics": K, "map_fusion": "inverse_variance"}
    lone_edge = DenseConfig(lone_edge=LONE_EDGE)
    slanted = DenseConfig(lone_edge=LONE_EDGE, slanted=True)
    return {"default": {}, "rendered_principal_point": {"intrinsics": K},
            "inverse_variance": {"map_fusion": "inverse_variance"}, "both": both,
            "trimmed_bias": {**both, "bias_trim": 2.5},
            "odometry_position": {**both, "relative_pose": "odometry_position"},
            "trimmed_bias_odometry_position": {**both, "bias_trim": 2.5, "relative_pose": "odometry_position"},
            "odometry_pose": {**both, "relative_pose": "odometry"},
            "lone_edge": {**both, "bias_trim": 2.5, "relative_pose": "odometry_position", "dense": lone_edge},
            "odometry_pose_lone_edge": {**both, "relative_pose": "odometry", "dense": lone_edge},
            "slanted": {**both, "bias_trim": 2.5, "relative_pose": "odometry_position", "dense": slanted},
            "near_features": {**both, "bias_trim": 2.5, "relative_pose": "odometry_position", "dense": slanted,
                              "max_depth": NEAR_FEATURES},
            "odometry_pose_near_features": {**both, "relative_pose": "odometry", "dense": slanted,
                                            "max_depth": NEAR_FEATURES}}


def figures(flight: dict) -> dict:
    return {"every_voxel": {k: flight["map_all"][k] for k in KEYS},
            "confirmed": {k: flight["map_confirmed"][k] for k in KEYS},
            "completeness_stereo_seen": flight["completeness_of_stereo_seen_cells"],
            "relative_rotation_error_deg": flight["relative_rotation_error_deg"]["median"],
            "translation_direction_error_deg": flight["translation_direction_error_deg"]["median"],
            "ms_per_keyframe": flight["ms_per_keyframe"]["median"]}


def main() -> None:
    parser = recordings_parser(__doc__, "map_error_budget")
    parser.add_argument("--odometry-bias-deg", type=float, default=0.0)
    parser.add_argument("--odometry-noise-deg", type=float, default=0.0)
    args = parser.parse_args()
    core = pin_to_one_core()
    worlds = {}
    for seed, env, frames in recordings(args.duration, args.worlds):
        odometry = follower_odometry(frames, args.odometry_bias_deg, args.odometry_noise_deg)
        worlds[str(seed)] = {}
        for name, options in rows(env.scenario.camera).items():
            worlds[str(seed)][name] = row = figures(paper_flight(env, frames, odometry, **options))
            print(f"world {seed} {name:26s} median {100 * row['every_voxel']['median']:.2f} cm (confirmed "
                  f"{100 * row['confirmed']['median']:.2f}), precision {row['every_voxel']['precision_5cm']:.3f}, "
                  f"rotation {row['relative_rotation_error_deg']:.4f} deg, translation "
                  f"{row['translation_direction_error_deg']:.3f} deg", flush=True)
    payload = {"benchmark": "map_error_budget", "machine": machine(), "pinned_core": core,
               "duration_s": args.duration,
               "odometry": {"follower_attitude_bias_deg": args.odometry_bias_deg,
                            "follower_attitude_noise_deg": args.odometry_noise_deg},
               "worlds": worlds}
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
