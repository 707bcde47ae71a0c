"""The ``flexrig`` command (also ``python -m flexrig_env``).

    flexrig fly                         # the paper's experiment, defaults everywhere
    flexrig fly --scenario my_site.toml --baseline 2.0 --out runs/site --video
    flexrig evaluate runs/site          # recompute metrics.json from trajectory.csv
    flexrig scenarios                   # list the built-in scenarios
    flexrig bench [env|mpc|reconstruction]   # the benchmarks (from a source checkout)

A run folder holds ``config.toml`` (the resolved scenario plus a ``[run]`` table: ``flexrig fly
--scenario runs/x/config.toml`` flies it again exactly), ``scene.xml`` (the MJCF flown, with its
textures), ``trajectory.csv``, ``metrics.json`` and ``figures/``, optionally ``cameras.mp4``.
Every file is written atomically; Ctrl-C or SIGTERM leaves a valid folder with what was done and
``metrics.json`` marked ``"complete": false``.
"""

from __future__ import annotations

import argparse
import csv
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("flexrig")

POLICY_CHOICES = ("mpc", "reference")
PERCEPTION_CHOICES = ("geometric", "none", "sfm")


# -- configuration ----------------------------------------------------------------------------------
def _load_scenario(text: str):
    """A built-in name or a TOML file; a file's ``[run]`` table (written by ``fly``) is returned too."""
    from flexrig_env.scenario import BUILTIN_SCENARIOS, Scenario, builtin_scenario, tomllib

    if text in BUILTIN_SCENARIOS:
        return builtin_scenario(text), {}
    path = Path(text)
    if not path.exists():
        raise ValueError(f"--scenario {text!r} is neither a built-in scenario {sorted(BUILTIN_SCENARIOS)} "
                         "nor an existing TOML file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"scenario file {text!r} is not valid TOML: {exc}") from None
    run = data.pop("run", {})
    try:
        return Scenario.from_dict(data), run
    except ValueError as exc:
        raise ValueError(f"scenario file {text!r}: {exc}") from None


def _policy(env, agent: str, spec: str):
    from flexrig_env.controllers import MPCPolicy, ReferenceController

    if spec == "mpc":
        return MPCPolicy(env, agent)
    if spec == "reference":
        return ReferenceController(env, agent)
    if spec.endswith(".zip"):
        from flexrig_env.policies import SB3Policy

        return SB3Policy.load(spec)  # a trusted file only: SB3 checkpoints are pickles
    raise ValueError(f"--{agent} {spec!r}: expected one of {list(POLICY_CHOICES)} or an SB3 checkpoint .zip")


# -- fly ------------------------------------------------------------------------------------------
class _Stop(Exception):
    pass


def _on_sigterm(signum, frame):  # pragma: no cover - exercised through a subprocess in the tests
    raise _Stop()


def fly(args: argparse.Namespace) -> int:
    import flexrig_env
    from flexrig_env.assets.export import export_scene
    from flexrig_env.metrics import FlightRecorder, formation_metrics
    from flexrig_env.runs import atomic_write_text, save_png, write_csv, write_json
    from flexrig_env.scenario import dump_toml
    from flexrig_env.viz import save_flight_figures

    scenario, run = _load_scenario(args.scenario)
    # Options given on the command line win over a config file's [run] table, which wins over defaults.
    seed = args.seed if args.seed is not None else int(run.get("seed", 0))
    leader = args.leader or run.get("leader", "mpc")
    follower = args.follower or run.get("follower", "mpc")
    perception = args.perception or run.get("perception", "sfm")
    if args.baseline is not None:
        scenario = scenario.replace(baseline=args.baseline)
    if args.duration is not None:
        scenario = scenario.replace(duration=args.duration)
    if perception not in PERCEPTION_CHOICES:
        raise ValueError(f"--perception {perception!r}: expected one of {list(PERCEPTION_CHOICES)}")

    action_type = args.action_type or run.get("action_type", "thrust_torque")
    env = flexrig_env.parallel_env(scenario=scenario, render_mode="rgb_array", action_type=action_type,
                                   perception=None if perception == "none" else perception)
    policies = {"leader": _policy(env, "leader", leader), "follower": _policy(env, "follower", follower)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run_table = {"seed": seed, "leader": leader, "follower": follower, "perception": perception,
                 "action_type": action_type,
                 "control_rate": env.control_rate, "physics_dt": env.sim.physics_dt,
                 "flexrig_env": flexrig_env.__version__}
    atomic_write_text(out / "config.toml", dump_toml({**scenario.to_dict(), "run": run_table}))
    export_scene(scenario, out, physics_dt=env.sim.physics_dt)

    video = _VideoWriter(out / "cameras.mp4", env.scenario.camera) if args.video else None
    recording = None
    if args.rerun:
        from flexrig_env.rerun_log import RerunRecorder

        recording = RerunRecorder(out / "run.rrd", env)
    recorder = FlightRecorder()
    mixer_inputs = {a: np.zeros(4) for a in env.possible_agents}
    complete, reason = False, None
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    bar = None
    wall = time.perf_counter()
    try:
        obs, infos = env.reset(seed=seed)
        for pol in policies.values():
            pol.reset(seed)
        recorder.record(infos, None, mixer_inputs)
        if recording is not None:
            recording.log(0, infos)
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=round(scenario.duration, 2), unit="sim s", bar_format="{l_bar}{bar}| {n:.1f}/{total} "
                       "sim s [{elapsed}<{remaining}{postfix}]")
        ticks = 0
        while env.agents:
            actions = {a: policies[a].act(obs[a], infos[a]) for a in env.agents}
            obs, rewards, _, _, infos = env.step(actions)
            for a in env.possible_agents:
                mixer_inputs[a] = env.scenario.quadrotor.mixer @ env.data.ctrl[env.sim.handles[a].actuators]
            recorder.record(infos, rewards, mixer_inputs)
            ticks += 1
            if video is not None and ticks % env.camera_period == 0:
                video.add(env.camera_image("leader"), env.camera_image("follower"))
            if recording is not None:
                recording.log(ticks, infos)
            if bar is not None and ticks % 20 == 0:
                t = infos["leader"]["time"]
                bar.n = round(t, 2)
                points = f", map {infos['leader']['map']['points']} pts" if "map" in infos["leader"] else ""
                bar.set_postfix_str(f"{t / (time.perf_counter() - wall):.1f}x real time, "
                                    f"overlap {infos['leader']['overlap']:.2f}{points}", refresh=True)
        reason = infos["leader"]["termination_reason"]
        complete = True
    except (KeyboardInterrupt, _Stop):
        log.warning("interrupted: writing what was flown so far")
    finally:
        signal.signal(signal.SIGTERM, previous)
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - wall
        data = recorder.arrays()
        if len(recorder):
            write_csv(out / "trajectory.csv", _trajectory_columns(data))
        metrics: dict[str, Any] = formation_metrics(data) if len(recorder) > 1 else {}
        metrics.update({"complete": complete, "termination_reason": reason, "wall_time_s": wall,
                        "scenario": scenario.name, "seed": seed, "leader": leader, "follower": follower,
                        "paper": {"roll_mad": 0.02, "pitch_mad": 0.02, "yaw_mad": 0.07}})
        write_json(out / "metrics.json", metrics)
        if env.sfm is not None:
            from flexrig_env.perception.evaluation import map_report
            from flexrig_env.viz import save_reconstruction_figure

            env.sfm.map.write_ply(out / "map.ply")
            metrics["map"] = map_report(env.sfm.map, env.world, env.sfm.keyframes)
            write_json(out / "metrics.json", metrics)
            save_reconstruction_figure(out / "figures" / "reconstruction.png", env.sfm.map.points, env.world)
        if len(recorder) > 1:
            save_flight_figures(out / "figures", data, metrics.get("time_to_formation"), env.world)
            save_png(out / "figures" / "chase_view.png", env.render())
        if video is not None:
            video.close()
        if recording is not None:
            recording.close()
            metrics["rerun_image_frames"] = recording.frames
            write_json(out / "metrics.json", metrics)
        env.close()
    if not args.quiet:
        print(_summary(metrics, out))
    return 0 if complete else 130


def _trajectory_columns(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    cols = {"time": data["time"]}
    for agent in ("leader", "follower"):
        for key in ("position", "quaternion", "velocity", "inputs"):
            cols[f"{agent}_{key}"] = data[f"{agent}_{key}"]
    cols.update({"baseline": data["baseline"], "baseline_reference": data["baseline_reference"],
                 "overlap": data["overlap"]})
    return cols


def _summary(m: dict[str, Any], out: Path) -> str:
    def f(key, unit=""):
        v = m.get(key)
        return "n/a" if v is None else f"{v:.4g}{unit}"

    state = "complete" if m.get("complete") else "INCOMPLETE (interrupted)"
    return (f"{state}: formation at {f('time_to_formation', ' s')}; roll/pitch/yaw MAD {f('roll_mad')} "
            f"{f('pitch_mad')} {f('yaw_mad')} rad (paper 0.02 0.02 0.07); baseline RMSE {f('baseline_rmse', ' m')}; "
            f"overlap min {f('overlap_min')}\nwrote {out}/")


class _VideoWriter:
    """Both onboard streams side by side, ORB matches between them drawn, written as MP4 at the camera rate."""

    def __init__(self, path: Path, camera) -> None:
        import cv2

        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp.mp4")
        self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"), camera.rate,
                                      (2 * camera.width, camera.height))
        if not self.writer.isOpened():
            raise ValueError(f"--video: OpenCV cannot write MP4 files here ({self.tmp})")
        self.orb = cv2.ORB_create(500)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def add(self, left: np.ndarray, right: np.ndarray) -> None:
        import cv2

        frame = np.concatenate([left, right], axis=1)[..., ::-1].copy()
        gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (left, right)]
        (k1, d1), (k2, d2) = (self.orb.detectAndCompute(g, None) for g in gray)
        if d1 is not None and d2 is not None and len(k1) >= 2 and len(k2) >= 2:
            for pair in self.matcher.knnMatch(d1, d2, k=2):
                if len(pair) == 2 and pair[0].distance < 0.75 * pair[1].distance:
                    a = tuple(int(c) for c in k1[pair[0].queryIdx].pt)
                    b = k2[pair[0].trainIdx].pt
                    cv2.line(frame, a, (int(b[0]) + left.shape[1], int(b[1])), (0, 255, 0), 1, cv2.LINE_AA)
        self.writer.write(frame)

    def close(self) -> None:
        import os

        self.writer.release()
        os.replace(self.tmp, self.path)


# -- evaluate, scenarios ----------------------------------------------------------------------
def evaluate(args: argparse.Namespace) -> int:
    from flexrig_env.metrics import formation_metrics
    from flexrig_env.runs import write_json
    from flexrig_env.scenario import tomllib

    folder = Path(args.run)
    traj = folder / "trajectory.csv"
    if not traj.exists():
        raise ValueError(f"{folder} is not a run folder: {traj} does not exist")
    columns = _read_csv(traj)
    data: dict[str, np.ndarray] = {"time": columns["time"], "baseline": columns["baseline"],
                                   "baseline_reference": columns["baseline_reference"], "overlap": columns["overlap"]}
    config = tomllib.loads((folder / "config.toml").read_text()) if (folder / "config.toml").exists() else {}
    from flexrig_env.rotations import euler_from_quat
    from flexrig_env.scenario import Scenario

    scenario = Scenario.from_dict({k: v for k, v in config.items() if k != "run"})
    for agent in ("leader", "follower"):
        for key, n in (("position", 3), ("quaternion", 4), ("velocity", 3)):
            data[f"{agent}_{key}"] = np.column_stack([columns[f"{agent}_{key}_{j}"] for j in range(n)])
        data[f"{agent}_euler"] = np.array([euler_from_quat(q) for q in data[f"{agent}_quaternion"]])
    # References: the leader's from the path; the follower's from the leader's position and the offset.
    data["leader_reference"] = scenario.reference(data["time"])[0]
    data["follower_reference"] = data["leader_position"] + np.array([scenario.formation_offset(t)
                                                                     for t in data["time"]])
    old = {}
    if (folder / "metrics.json").exists():
        import json

        old = json.loads((folder / "metrics.json").read_text())
    metrics = {**old, **formation_metrics(data), "evaluated_from": "trajectory.csv"}
    if (folder / "map.ply").exists() and (folder / "scene.xml").exists():
        import mujoco

        from flexrig_env.assets.world import world_geometry
        from flexrig_env.perception.evaluation import map_accuracy
        from flexrig_env.perception.map import read_ply

        world = world_geometry(mujoco.MjModel.from_xml_path(str(folder / "scene.xml")))
        points, _ = read_ply(folder / "map.ply")
        metrics["map"] = {**old.get("map", {}), **map_accuracy(points, world)}
        metrics["evaluated_from"] = "trajectory.csv, map.ply, scene.xml"
    write_json(folder / "metrics.json", metrics)
    print(_summary(metrics, folder))
    return 0


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], np.array(rows[1:], dtype=float)
    return {name: body[:, j] for j, name in enumerate(header)}


BENCHMARKS = {"env": "env_throughput.py", "mpc": "mpc_solve.py", "reconstruction": "reconstruction.py"}


def bench(args: argparse.Namespace) -> int:
    """Run the benchmark scripts of a source checkout (they write JSON under benchmarks/results/)."""
    import subprocess

    folder = Path(args.benchmarks) if args.benchmarks else Path(__file__).resolve().parents[1] / "benchmarks"
    names = list(BENCHMARKS) if args.which == "all" else [args.which]
    missing = [BENCHMARKS[n] for n in names if not (folder / BENCHMARKS[n]).exists()]
    if missing:
        raise ValueError(f"benchmark scripts {missing} not found in {folder}: `flexrig bench` runs from a source "
                         "checkout (pip install -e .), or pass --benchmarks DIR")
    for name in names:
        print(f"== {name}: python {folder / BENCHMARKS[name]}", flush=True)
        code = subprocess.call([sys.executable, str(folder / BENCHMARKS[name])], cwd=folder.parent)
        if code != 0:
            return code
    return 0


def scenarios(args: argparse.Namespace) -> int:
    from flexrig_env.scenario import BUILTIN_SCENARIOS

    for name, (_, description) in BUILTIN_SCENARIOS.items():
        print(f"{name:16s} {description}")
    return 0


# -- entry point ------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="flexrig", description="Two camera drones as a flexible stereo rig.")
    parser.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fly", help="fly a scenario and write a run folder")
    f.add_argument("--scenario", default="paper_sinusoid", help="built-in name or TOML file (default: the paper's)")
    f.add_argument("--baseline", type=float, help="Dy in metres")
    f.add_argument("--duration", type=float, help="seconds")
    f.add_argument("--seed", type=int)
    f.add_argument("--leader", help=f"policy: {' | '.join(POLICY_CHOICES)} | an SB3 checkpoint .zip (default mpc)")
    f.add_argument("--follower", help=f"policy: {' | '.join(POLICY_CHOICES)} | an SB3 checkpoint .zip (default mpc)")
    f.add_argument("--action-type", help="thrust_torque | rotor_speeds | thrust_rates (default thrust_torque; "
                   "an SB3 checkpoint needs the one it was trained with)")
    f.add_argument("--perception", help=f"{' | '.join(PERCEPTION_CHOICES)} (default sfm)")
    f.add_argument("--out", default="runs/latest", help="run folder (default runs/latest)")
    f.add_argument("--video", action="store_true", help="write cameras.mp4 (both onboard streams, matches drawn)")
    f.add_argument("--rerun", action="store_true", help="write run.rrd (Rerun)")
    f.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    f.set_defaults(func=fly)
    e = sub.add_parser("evaluate", help="recompute metrics.json of a run folder from trajectory.csv")
    e.add_argument("run")
    e.set_defaults(func=evaluate)
    s = sub.add_parser("scenarios", help="list the built-in scenarios")
    s.set_defaults(func=scenarios)
    b = sub.add_parser("bench", help="run the speed and accuracy benchmarks (a source checkout)")
    b.add_argument("which", nargs="?", default="all", choices=["all", *BENCHMARKS])
    b.add_argument("--benchmarks", help="folder of the benchmark scripts (default: the checkout's benchmarks/)")
    b.set_defaults(func=bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"flexrig: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
