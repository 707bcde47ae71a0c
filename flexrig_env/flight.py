"""One flight of ``flexrig fly``: the run folder's first files, the episode, and everything written
after it, whatever ended it (the end, a crash, Ctrl-C or SIGTERM, an error), then the folder swapped
into place (:class:`~flexrig_env.run_folder.RunFolder`)."""

from __future__ import annotations

import hashlib
import logging
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("flexrig")


class _Stop(Exception):
    pass


def _on_sigterm(signum, frame):  # pragma: no cover - exercised through a subprocess in the tests
    raise _Stop()


def start_folder(path: Path, env, scenario, args, seed, leader, follower, perception, action_type,
                 baseline: str | None = None) -> dict:
    """config.toml and scene.xml, and the video and Rerun writers: everything written before the flight."""
    import flexrig_env
    from flexrig_env.assets.export import export_scene
    from flexrig_env.run_folder import VideoWriter
    from flexrig_env.runs import atomic_write_text
    from flexrig_env.scenario import dump_toml

    run_table = {"seed": seed, "leader": leader, "follower": follower, "perception": perception,
                 "action_type": action_type, "control_rate": env.control_rate, "physics_dt": env.config.physics_dt,
                 "flexrig_env": flexrig_env.__version__, **({"baseline": baseline} if baseline else {})}
    config = dump_toml({**scenario.to_dict(), "run": run_table})
    atomic_write_text(path / "config.toml", config)
    export_scene(scenario, path, physics_dt=env.config.physics_dt)
    setup = {"config_sha256": hashlib.sha256(config.encode()).hexdigest(), "video": None, "recording": None,
             "export": None}
    if getattr(args, "export", None) == "colmap":
        from flexrig_env.colmap_export import ColmapExport

        setup["export"] = ColmapExport(env, path / "colmap", getattr(args, "export_rate", None))
    if args.video:
        setup["video"] = VideoWriter(path / "cameras.mp4", env.scenario.camera, len(env.possible_agents))
    if args.rerun:
        from flexrig_env.rerun_log import RerunRecorder

        setup["recording"] = RerunRecorder(path / "run.rrd", env)
    return setup


def fly_and_write(folder, env, policies, setup, args, seed, leader, follower) -> dict[str, Any]:
    """Fly the episode; write trajectory, metrics and figures whatever happens; swap the folder in."""
    from flexrig_env.metrics import FlightRecorder
    from flexrig_env.policies import episode
    from flexrig_env.provenance import SolveTimes

    scenario = env.scenario
    video, recording, export = setup["video"], setup["recording"], setup.get("export")
    recorder, solves = FlightRecorder(), SolveTimes()
    mixer_inputs = {a: np.zeros(4) for a in env.possible_agents}
    keyframe_poses: list[tuple[Any, Any]] = []
    outcome, infos, bar = "interrupted", {}, None
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    wall = time.perf_counter()
    try:
        steps = episode(env, policies, seed)
        infos = next(steps).infos  # the reset: a camera tick too (a flight in formation keyframes there)
        recorder.record(infos, None, mixer_inputs)
        _keyframe_poses(env, infos, keyframe_poses)
        if export is not None:
            export.observe()
        if recording is not None:
            recording.log(0, infos)
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=round(scenario.duration, 2), unit="sim s", bar_format="{l_bar}{bar}| {n:.1f}/{total} "
                       "sim s [{elapsed}<{remaining}{postfix}]")
        for step in steps:
            infos, ticks = step.infos, step.index
            for a in step.actions:
                solves.observe(a, policies[a])
            for a in env.possible_agents:
                mixer_inputs[a] = env.applied_inputs(a)
            recorder.record(infos, step.rewards, mixer_inputs)
            _keyframe_poses(env, infos, keyframe_poses)
            if export is not None:
                export.observe()
            if video is not None and ticks % env.camera_period == 0:
                video.add(*(env.camera_image(a) for a in env.possible_agents))
            if recording is not None:
                recording.log(ticks, infos)
            if bar is not None and ticks % 20 == 0:
                t = infos["leader"]["time"]
                bar.n = round(t, 2)
                points = f", map {infos['leader']['map']['points']} pts" if "points" in infos["leader"].get("map", {}) \
                    else ""
                bar.set_postfix_str(f"{t / (time.perf_counter() - wall):.1f}x real time, "
                                    f"overlap {infos['leader']['overlap']:.2f}{points}", refresh=True)
        failures = infos["leader"].get("failures") or {}
        outcome = "crashed" if any(failures.values()) else "completed"
    except (KeyboardInterrupt, _Stop):
        log.warning("interrupted: writing what was flown so far")
    except BaseException:
        outcome = "error"  # a bug: the folder is written with what was flown, then the traceback
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - wall
        try:
            metrics = _write_results(folder.path, env, policies, recorder, solves, keyframe_poses, infos, outcome,
                                     wall, setup, args, seed, leader, follower)
        finally:
            env.close()
            folder.commit()
    return metrics


def _keyframe_poses(env, infos, poses: list) -> None:
    """The true camera poses of a keyframe made at this step, the leader's first (the map's
    completeness is judged from them; a rig's: every camera's)."""
    if "map" in infos["leader"] and infos["leader"]["map"].get("keyframes", 0) > len(poses):
        poses.append(tuple(env.camera_pose(a) for a in env.possible_agents))


def _write_results(path, env, policies, recorder, solves, keyframe_poses, infos, outcome, wall, setup, args,
                   seed, leader, follower) -> dict[str, Any]:
    from flexrig_env.metrics import formation_metrics
    from flexrig_env.provenance import map_completeness, provenance
    from flexrig_env.runs import save_png, write_csv, write_json
    from flexrig_env.viz import save_flight_figures

    data = recorder.arrays()
    if len(recorder):
        write_csv(path / "trajectory.csv", _trajectory_columns(data))
    metrics: dict[str, Any] = formation_metrics(data) if len(recorder) > 1 else {}
    info = infos.get("leader", {})
    failures = dict(info.get("failures") or dict.fromkeys(env.possible_agents))
    flown = float(data["time"][-1]) if len(recorder) else 0.0
    metrics.update({
        "complete": outcome in ("completed", "crashed"), "outcome": outcome, "failures": failures,
        "ended_by": [a for a, r in failures.items() if r], "end_time": flown,
        "termination_reason": info.get("termination_reason"), "samples": len(recorder),
        "wall_time_s": wall, "real_time_factor": flown / wall if wall > 0 else None,
        "scenario": env.scenario.name, "seed": seed, "leader": leader, "follower": follower,
        "paper": {"roll_mad": 0.02, "pitch_mad": 0.02, "yaw_mad": 0.07},
        "options": {k: v for k, v in vars(args).items() if k != "func"},
        "config_sha256": setup["config_sha256"], "mpc": solves.report(policies),
        "provenance": provenance(env, policies)})
    write_json(path / "metrics.json", metrics)
    if env.sfm is not None:
        from flexrig_env.perception.evaluation import map_report
        from flexrig_env.viz import save_reconstruction_figure

        env.sfm.map.write_ply(path / "map.ply")
        metrics["map"] = map_report(env.sfm.map, env.world, env.sfm.keyframes)  # the world frame, as before
        metrics["map"].update(env.map_report())  # + world_frame, aligned, odometry drift, skipped frames
        metrics["processing_time"] = env.sfm.times.summary(1.0 / env.scenario.camera.rate)
        metrics["map"]["completeness"] = map_completeness(env, keyframe_poses)
        write_json(path / "metrics.json", metrics)
        save_reconstruction_figure(path / "figures" / "reconstruction.png", env.sfm.map.points, env.world)
    if setup.get("export") is not None and env.sfm is not None:
        try:
            metrics["colmap"] = setup["export"].write()
        except Exception as exc:  # the export fails alone: the rest of the run's results are still written
            log.error("the COLMAP export failed: %s", exc)
            metrics["colmap"] = {"error": f"{type(exc).__name__}: {exc}"}
        write_json(path / "metrics.json", metrics)
    if env.predicted is not None:  # beside the SfM's measured figures, or alone
        summary = env.predicted.summary()
        metrics.setdefault("map", {})["predicted"] = {"completeness": summary["of_stereo_seen_cells"],
                                                      "median": summary["median_error"], **summary}
        write_json(path / "metrics.json", metrics)
    if len(recorder) > 1:
        save_flight_figures(path / "figures", data, metrics.get("time_to_formation"), env.world)
        save_png(path / "figures" / "chase_view.png", env.render())
    if setup["video"] is not None:
        setup["video"].close()
    if setup["recording"] is not None:
        setup["recording"].close()
        metrics["rerun_image_frames"] = setup["recording"].frames
        write_json(path / "metrics.json", metrics)
    return metrics


def _trajectory_columns(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    from flexrig_env.metrics import rig_followers

    cols = {"time": data["time"]}
    followers = rig_followers(data)
    for agent in ("leader", *followers):
        for key in ("position", "quaternion", "velocity", "inputs"):
            cols[f"{agent}_{key}"] = data[f"{agent}_{key}"]
    cols.update({"baseline": data["baseline"], "baseline_reference": data["baseline_reference"],
                 "overlap": data["overlap"]})
    if followers != ["follower"]:  # a rig: each follower's own distance, slot and overlap
        for f in followers:
            cols.update({f"{f}_{key}": data[f"{f}_{key}"] for key in ("baseline", "baseline_reference", "overlap")})
    return cols


