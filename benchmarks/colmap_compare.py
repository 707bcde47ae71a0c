"""The online SfM map against COLMAP on the same images, both scored against ground truth (issue 21, section 2).

    python benchmarks/colmap_compare.py [--worlds 7 8 9] [--duration 40] [--start 5] [--rate 2]

Per world (7 is the paper's): the paper's flight (both drones on the MPC, ``perception="sfm"``)
exported with :class:`~flexrig_env.colmap_export.ColmapExport` at ``--rate`` images per second
per camera; COLMAP (pycolmap, CPU, the ``[compare]`` extra) on the images from ``--start`` s on,
with the exact intrinsics (a single ``PINHOLE`` camera, not refined):

- ``colmap_incremental``: SIFT, sequential matching (the export's names interleave the two
  cameras tick by tick), the incremental mapper; its largest model aligned to the world by the
  similarity from its camera centres to the true ones (the alignment's residual is reported);
- ``colmap_triangulation``: the same matches triangulated from the true camera poses.

Each map, and the online pipeline's ``map.ply`` (every voxel and the confirmed ones), is scored
as the project scores its own: distance of every point to the nearest true surface (median, p90,
precision at 5 and 10 cm), and the completeness of the 25 cm surface cells that both cameras of
some keyframe saw. Wall times: the flight (simulation, rendering and the online pipeline
together) and each COLMAP stage. Writes ``benchmarks/results/colmap_compare.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import machine, write_json

import flexrig_env
from flexrig_env.colmap_export import ColmapExport
from flexrig_env.controllers import MPCPolicy
from flexrig_env.perception.camera import rendered_intrinsics
from flexrig_env.perception.colmap_model import ColmapCamera, ColmapImage, read_model, write_model
from flexrig_env.perception.evaluation import completeness, map_accuracy, stereo_seen_cells, surface_cells
from flexrig_env.policies import episode


def fly(world: int, duration: float, rate: float, folder: Path) -> dict:
    """The paper's flight over ``world`` with the export; the online map's figures."""
    sc = flexrig_env.builtin_scenario("paper_sinusoid")
    sc = sc.replace(duration=duration, world=dataclasses.replace(sc.world, seed=world))
    env = flexrig_env.parallel_env(scenario=sc, perception="sfm")
    policies = {a: MPCPolicy(env, a) for a in env.possible_agents}
    export = ColmapExport(env, folder, rate)
    pairs, wall = [], time.perf_counter()
    steps = episode(env, policies, 0)
    next(steps)  # the reset: a camera tick too
    while True:
        export.observe()
        if env.sfm.keyframes > len(pairs):
            pairs.append((env.camera_pose("leader"), env.camera_pose("follower")))
        if next(steps, None) is None:
            break
    wall = time.perf_counter() - wall
    export.write()
    cells = surface_cells(env.world)
    cam = env.scenario.camera
    stereo = stereo_seen_cells(env.model, env.data, cells, pairs, env.intrinsics, cam.width, cam.height)
    vmap = env.sfm.map
    maps = {"online_every_voxel": vmap.points, "online_confirmed": vmap.points[vmap.confirmed(2)]}
    scores = {name: {**map_accuracy(pts, env.world),
                     "completeness_stereo_seen": completeness(pts, env.world, cells, stereo)}
              for name, pts in maps.items()}
    scores["online_every_voxel"]["wall_s"] = wall
    context = {"env": env, "cells": cells, "stereo": stereo, "camera": cam}
    return {"scores": scores, "keyframes": len(pairs), "context": context}


def colmap_maps(folder: Path, names: list[str], cam, work: Path) -> dict:
    """COLMAP's incremental model and its triangulation from the true poses, with their timings."""
    import pycolmap

    K = rendered_intrinsics(cam)
    exact = ColmapCamera.from_opencv(1, K, np.zeros(5), cam.width, cam.height)
    images = folder / "images"
    database = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model, reader.camera_params = "PINHOLE", ",".join(repr(v) for v in exact.params)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    times = {}
    t = time.perf_counter()
    pycolmap.extract_features(database, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    times["features_s"] = time.perf_counter() - t
    t = time.perf_counter()
    pycolmap.match_sequential(database, device=pycolmap.Device.cpu)
    times["matching_s"] = time.perf_counter() - t
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = options.ba_refine_principal_point = options.ba_refine_extra_params = False
    options.random_seed = 0
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(database, images, work / "incremental", options)
    times["incremental_s"] = time.perf_counter() - t
    incremental = max(models.values(), key=lambda r: r.num_reg_images()) if models else None

    # The true poses under the database's image ids (triangulation looks images up by id).
    _, truth, _ = read_model(folder / "sparse" / "truth")
    by_name = {im.name: im for im in truth.values()}
    db = pycolmap.Database.open(str(database))
    known = [ColmapImage(im.image_id, im.camera_id, im.name, by_name[im.name].pose) for im in db.read_all_images()]
    db_camera = db.read_all_cameras()[0]
    db.close()
    write_model(work / "truth_db", [dataclasses.replace(exact, camera_id=db_camera.camera_id)], known, [])
    t = time.perf_counter()
    triangulated = pycolmap.triangulate_points(pycolmap.Reconstruction(str(work / "truth_db")), database, images,
                                               work / "triangulated", options=options)
    times["triangulation_s"] = time.perf_counter() - t
    truth_rec = pycolmap.Reconstruction(str(work / "truth_db"))
    return {"incremental": incremental, "triangulated": triangulated, "truth": truth_rec, "times": times}


def aligned_points(rec, truth) -> tuple[np.ndarray, dict]:
    """The model's points moved by the similarity from its camera centres to the true ones, and
    the alignment's figures (registered images, residual of the centres after it)."""
    import pycolmap

    sim = pycolmap.align_reconstructions_via_proj_centers(rec, truth, max_proj_center_error=0.5)
    info = {"registered_images": rec.num_reg_images(), "aligned": sim is not None}
    if sim is None:
        return np.zeros((0, 3)), info
    rec.transform(sim)
    true_centres = {im.name: im.projection_center() for im in truth.images.values()}
    gaps = [np.linalg.norm(im.projection_center() - true_centres[im.name]) for im in rec.images.values()
            if im.has_pose and im.name in true_centres]
    info.update({"scale": float(sim.scale), "centre_residual_median": float(np.median(gaps)),
                 "centre_residual_max": float(np.max(gaps))})
    return np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3), info


def compare(world: int, args) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"colmap_compare_{world}_"))
    try:
        flight = fly(world, args.duration, args.rate, work / "colmap")
        ctx = flight["context"]
        period = ctx["env"].camera_period / ctx["env"].control_rate  # seconds per camera tick
        names = sorted(p.name for p in (work / "colmap" / "images").iterdir() if int(p.name[:6]) * period >= args.start)
        maps = colmap_maps(work / "colmap", names, ctx["camera"], work)
        scores = flight["scores"]
        for name, key in (("colmap_incremental", "incremental"), ("colmap_triangulation", "triangulated")):
            rec = maps[key]
            if key == "incremental":
                pts, info = aligned_points(rec, maps["truth"]) if rec is not None else (np.zeros((0, 3)), {})
            else:
                pts, info = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3), {
                    "registered_images": rec.num_reg_images()}
            scores[name] = {**map_accuracy(pts, ctx["env"].world), **info, "completeness_stereo_seen":
                            completeness(pts, ctx["env"].world, ctx["cells"], ctx["stereo"])}
        t = maps["times"]
        scores["colmap_incremental"]["wall_s"] = t["features_s"] + t["matching_s"] + t["incremental_s"]
        scores["colmap_triangulation"]["wall_s"] = t["features_s"] + t["matching_s"] + t["triangulation_s"]
        ctx["env"].close()
        for name, s in scores.items():
            print(f"world {world} {name:22s} pts {s['points']:6d} median {(s['median'] or np.nan) * 100:5.2f} cm "
                  f"p5 {s['precision_5cm'] or 0:.3f} p10 {s['precision_10cm'] or 0:.3f} compl "
                  f"{s['completeness_stereo_seen'] or 0:.3f} {s.get('wall_s', 0):.0f} s", flush=True)
        return {"world": world, "images": len(names), "keyframes": flight["keyframes"], "times": t, "maps": scores}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[7, 8, 9])
    parser.add_argument("--duration", type=float, default=40.0, help="seconds flown (default the paper's 40)")
    parser.add_argument("--start", type=float, default=5.0, help="COLMAP takes the images from here on (s)")
    parser.add_argument("--rate", type=float, default=2.0, help="images per second per camera")
    parser.add_argument("--out", default="benchmarks/results/colmap_compare.json")
    args = parser.parse_args()
    try:
        import pycolmap
    except ImportError:
        raise SystemExit("colmap_compare.py needs pycolmap: pip install -e '.[compare]'") from None
    pycolmap.logging.minloglevel = 2  # COLMAP's own progress log is thousands of lines: errors only
    results = [compare(w, args) for w in args.worlds]
    payload = {"benchmark": "colmap_compare", "machine": machine(), "pycolmap": pycolmap.__version__,
               "duration_s": args.duration, "start_s": args.start, "rate_hz": args.rate, "worlds": results}
    print("wrote", write_json(args.out, payload))


if __name__ == "__main__":
    main()
