"""The ``flexrig`` command (also ``python -m flexrig_env``).

    flexrig fly                         # the paper's experiment, defaults everywhere
    flexrig fly --scenario my_site.toml --baseline 2.0 --out runs/site --video
    flexrig fly --export colmap --out runs/site   # with colmap/: images and COLMAP text models
    flexrig export runs/site --format colmap      # the same for a run flown before (flown again)
    flexrig sweep sweeps/baselines.toml --out runs/sweep   # every cell a run folder (Ray: all cores)
    flexrig sweep --summarize runs/sweep --by baseline      # the cells' figures grouped by an axis
    flexrig evaluate runs/site          # recompute metrics.json from trajectory.csv
    flexrig scenarios                   # list the built-in scenarios
    flexrig bench [env|mpc|reconstruction]   # the benchmarks (from a source checkout; JSON under runs/bench)
    flexrig --version

A run folder holds ``config.toml`` (the resolved scenario plus a ``[run]`` table: ``flexrig fly
--scenario runs/x/config.toml`` flies it again exactly), ``scene.xml`` (the MJCF flown, with its
textures), ``trajectory.csv``, ``metrics.json`` (the figures, the outcome and the provenance) and
``figures/``, optionally ``map.ply``, ``cameras.mp4`` and ``run.rrd``. A run owns its folder: it
is written whole in a hidden sibling and swapped into place at the end, so no file of an earlier
run survives (a folder that is not a run folder is refused unless ``--overwrite``; see
:mod:`flexrig_env.run_folder`). Every file is written atomically; Ctrl-C or SIGTERM leaves a valid
folder with what was done and ``metrics.json`` marked ``"complete": false``.

Exit codes: 0 the flight completed (or the command succeeded); 2 a usage or input error (one line
on stderr naming the problem; nothing written, or for ``evaluate`` nothing overwritten); 3 a drone
crashed (the run folder is written, ``"outcome": "crashed"``); 130 interrupted (Ctrl-C or SIGTERM).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Any


from flexrig_env.run_folder import PERCEPTION_CHOICES, POLICY_CHOICES, policy_problem, run_problems
from flexrig_env import rllib

log = logging.getLogger("flexrig")

EXIT_USAGE, EXIT_CRASHED, EXIT_INTERRUPTED = 2, 3, 130

# -- configuration ----------------------------------------------------------------------------------
def _load_scenario(text: str):
    """A built-in name or a TOML file; a file's ``[run]`` table (written by ``fly``) is returned too, checked."""
    from flexrig_env.missions import BUILTIN_SCENARIOS
    from flexrig_env.scenario import Scenario, builtin_scenario, read_toml
    from flexrig_env.validation import ConfigError, raise_if_any

    if text in BUILTIN_SCENARIOS:
        return builtin_scenario(text), {}
    path = Path(text)
    if path.is_dir():
        raise ValueError(f"--scenario {text!r} is a directory, not a scenario file "
                         f"(a run folder's scenario is {str(path / 'config.toml')!r})")
    if not path.exists():
        raise ValueError(f"--scenario {text!r} is neither a built-in scenario {sorted(BUILTIN_SCENARIOS)} "
                         "nor an existing TOML file")
    data = read_toml(path, "scenario file")
    run = data.pop("run", {})
    problems = run_problems(run)  # reported together with the scenario's own
    try:
        scenario = Scenario.from_dict(data)
    except ConfigError as exc:
        problems = exc.problems + problems
    raise_if_any(problems, f"scenario file {text!r}")
    return scenario, dict(run)


def _policy(env, agent: str, spec: str, baseline=None):
    from flexrig_env.controllers import MPCConfig, MPCPolicy, ReferenceController
    from flexrig_env.controllers.reference import DISTURBANCE_INTEGRAL_GAIN

    if spec in ("mpc", "mpc_offset_free"):  # offset-free: for_disturbances(), knowing the motors' lag
        lag = env.scenario.disturbances.motor_time_constant
        config = None if spec == "mpc" else MPCConfig.for_disturbances(motor_time_constant=lag)
        return MPCPolicy(env, agent, config=config, baseline=baseline)
    if spec in ("reference", "reference_integral"):
        gain = DISTURBANCE_INTEGRAL_GAIN if spec != "reference" else 0.0
        return ReferenceController(env, agent, integral_gain=gain, baseline=baseline)
    if spec.endswith(".zip"):
        from flexrig_env.policies import SB3Policy

        return SB3Policy.load(spec, env=env, agent=agent)  # a trusted file only: SB3 checkpoints are pickles
    if rllib.is_checkpoint(spec):
        return rllib.RLlibPolicy.load(spec, agent, env=env)  # pickles too: a trusted run only
    raise ValueError(f"--{agent} {spec!r}: expected {policy_problem(spec)}")


def _action_type(given: str | None, *specs: str) -> str:
    """The env's action type: ``given`` (the option or the run config's), else the one the SB3 or
    RLlib checkpoints among ``specs`` were trained for, else ``thrust_torque``; a checkpoint trained
    for another than ``given``, or two that disagree, are refused here, before anything is written."""
    from flexrig_env import checkpoint

    wanted = {}
    for spec in specs:
        if spec.endswith(".zip") and Path(spec).is_file():
            description = checkpoint.read(spec)  # ValueError naming the file when it is none
            if description is not None and description.get("action_type"):
                wanted[spec] = description["action_type"]
        elif rllib.is_checkpoint(spec) and rllib.action_type(spec):
            wanted[spec] = rllib.action_type(spec)
    for spec, kind in wanted.items():
        if given is not None and kind != given:
            raise ValueError(f"action type {given!r} asked for (--action-type or the run's action_type), but the "
                             f"checkpoint {spec} was trained for {kind!r}")
    kinds = set(wanted.values())
    if len(kinds) > 1:
        raise ValueError("the checkpoints were trained for different action types: "
                         + ", ".join(f"{spec} {kind!r}" for spec, kind in wanted.items()))
    return given or (kinds.pop() if kinds else "thrust_torque")


def _require_rerun() -> None:
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise ValueError("--rerun needs rerun-sdk: pip install 'flexrig-env[viz]'") from None


# -- fly ------------------------------------------------------------------------------------------
def fly(args: argparse.Namespace) -> int:
    import flexrig_env
    from flexrig_env.controllers import AdaptiveBaseline
    from flexrig_env.flight import fly_and_write, start_folder
    from flexrig_env.run_folder import RunFolder

    scenario, run = _load_scenario(args.scenario)
    # Options given on the command line win over a config file's [run] table, which wins over defaults.
    seed = args.seed if args.seed is not None else int(run.get("seed", 0))
    leader = args.leader or run.get("leader", "mpc")
    follower = args.follower or run.get("follower", "mpc")
    perception = args.perception or run.get("perception", "sfm")
    for agent, spec in (("leader", leader), ("follower", follower)):
        if policy_problem(spec) is not None:
            raise ValueError(f"--{agent} {spec!r}: expected {policy_problem(spec)}")
    action_type = _action_type(args.action_type or run.get("action_type"), leader, follower)
    auto = args.baseline == "auto" or (args.baseline is None and run.get("baseline") == "auto")
    if auto and perception not in ("sfm", "predicted"):
        raise ValueError(f"--baseline auto decides on the scene depth that the map's perception measures: use "
                         f"--perception sfm or predicted, not {perception}")
    if auto and leader not in POLICY_CHOICES:
        raise ValueError(f"--baseline auto: the leader's baseline comes from the adaptive rule, which "
                         f"{', '.join(POLICY_CHOICES)} append; --leader {leader!r} cannot take it")
    if args.baseline is not None and not auto:
        scenario = scenario.replace(baseline=args.baseline)
    if args.duration is not None:
        scenario = scenario.replace(duration=args.duration)
    if args.export and perception != "sfm":
        raise ValueError(f"--export {args.export} exports the SfM's keyframes and map: use --perception sfm, "
                         f"not {perception}")
    if args.export_rate is not None and not args.export:
        raise ValueError("--export-rate sets the rate of an export: add --export colmap")
    if args.export_rate is not None and not 0 < args.export_rate <= scenario.camera.rate:
        raise ValueError(f"--export-rate {args.export_rate:g}: expected images per second in (0, "
                         f"{scenario.camera.rate:g}] (the camera's rate)")
    if args.rerun:
        _require_rerun()  # before anything is written
    folder = RunFolder(args.out, overwrite=args.overwrite)  # checks --out; the run is written here, then swapped
    env = None
    try:
        env = flexrig_env.parallel_env(scenario=scenario, render_mode="rgb_array", action_type=action_type,
                                       perception=None if perception == "none" else perception,
                                       control_rate=run.get("control_rate", 100.0),
                                       physics_dt=run.get("physics_dt", 0.005), baseline_control=auto)
        rule = AdaptiveBaseline(env) if auto else None
        leader_policy = _policy(env, "leader", leader) if rule is None else _policy(env, "leader", leader,
                                                                                        baseline=rule)
        # every follower of a rig flies the --follower policy, each its own slot
        policies = {"leader": leader_policy, **{a: _policy(env, a, follower) for a in env.possible_agents[1:]}}
        setup = start_folder(folder.path, env, scenario, args, seed, leader, follower, perception, action_type,
                             baseline="auto" if auto else None)
    except BaseException:
        folder.discard()
        if env is not None:
            env.close()
        raise
    metrics = fly_and_write(folder, env, policies, setup, args, seed, leader, follower)
    if not args.quiet:
        print(_summary(metrics, Path(args.out)))
    return {"completed": 0, "crashed": EXIT_CRASHED}.get(metrics["outcome"], EXIT_INTERRUPTED)


def _summary(m: dict[str, Any], out: Path) -> str:
    def f(key, unit=""):
        v = m.get(key)
        return "n/a" if v is None else f"{v:.4g}{unit}"

    outcome = m.get("outcome")
    if outcome == "crashed":
        what = ", ".join(f"{a} {r}" for a, r in (m.get("failures") or {}).items() if r)
        state = f"CRASHED ({what} at {f('end_time', ' s')})"
    elif outcome == "interrupted" or m.get("complete") is False:
        state = "INCOMPLETE (interrupted)" if outcome == "interrupted" else "INCOMPLETE"
    elif outcome == "completed":
        state = "complete"
    else:
        state = f"outcome {outcome or 'unknown'}"
    mapped = m.get("map") or {}
    measured = (mapped.get("completeness") or {}).get("of_stereo_seen_cells")
    predicted = (mapped.get("predicted") or {}).get("completeness")
    map_line = "".join(f"; {what} map completeness {v:.2f}" for what, v in (("measured", measured),
                                                                             ("predicted", predicted))
                       if v is not None)
    return (f"{state}: formation at {f('time_to_formation', ' s')}; roll/pitch/yaw MAD {f('roll_mad')} "
            f"{f('pitch_mad')} {f('yaw_mad')} rad (paper 0.02 0.02 0.07); baseline RMSE {f('baseline_rmse', ' m')}; "
            f"overlap min {f('overlap_min')}{map_line}\nwrote {out}/")


# -- evaluate, bench, scenarios -----------------------------------------------------------------
def evaluate(args: argparse.Namespace) -> int:
    """Recompute metrics.json from a run folder's files (refused when they do not belong together)."""
    from flexrig_env.run_evaluation import evaluate_folder

    print(_summary(evaluate_folder(Path(args.run)), Path(args.run)))
    return 0


def export(args: argparse.Namespace) -> int:
    """Write RUN/colmap/ for a run folder flown before, by flying it again (:mod:`flexrig_env.run_export`)."""
    from flexrig_env.run_export import export_run

    summary = export_run(Path(args.run), args.format, args.export_rate, quiet=args.quiet)
    if not args.quiet:
        print(f"exported {summary['images']} images ({summary['keyframes']} keyframe pairs), {summary['points']} "
              f"points ({summary['points_with_track']} with tracks), poses {', '.join(summary['pose_sets'])}"
              f"\nwrote {Path(args.run) / 'colmap'}/")
    return 0


def sweep(args: argparse.Namespace) -> int:
    """Fly a sweep file's cells (:mod:`flexrig_env.sweep`), or summarise a finished sweep."""
    from flexrig_env.sweep import run_sweep, summarize

    if args.summarize:
        if args.file or not args.by:
            raise ValueError("--summarize DIR takes --by AXIS and no sweep file")
        print(summarize(args.summarize, args.by))
        return 0
    if not args.file:
        raise ValueError("give a sweep file (or --summarize DIR --by AXIS)")
    code, payload = run_sweep(args.file, args.out, args.workers, args.address, args.retries, quiet=args.quiet)
    states = [c["status"] for c in payload["cells"]]
    if not args.quiet:
        counts = ", ".join(f"{states.count(s)} {s}" for s in dict.fromkeys(states))
        print(f"{len(states)} cells: {counts}\nwrote {args.out}/sweep.json and sweep.csv")
    return code or (1 if "failed" in states else 0)


BENCHMARKS = {"env": "env_throughput.py", "mpc": "mpc_solve.py", "reconstruction": "reconstruction.py"}


def bench(args: argparse.Namespace) -> int:
    """Run the benchmark scripts of a source checkout; their JSON (and figures) go to ``--out``
    (default runs/bench), or over the tracked files in benchmarks/results/ with ``--update-results``."""
    import subprocess

    folder = Path(args.benchmarks) if args.benchmarks else Path(__file__).resolve().parents[1] / "benchmarks"
    names = list(BENCHMARKS) if args.which == "all" else [args.which]
    missing = [BENCHMARKS[n] for n in names if not (folder / BENCHMARKS[n]).exists()]
    if missing:
        raise ValueError(f"benchmark scripts {missing} not found in {folder}: `flexrig bench` runs from a source "
                         "checkout (pip install -e .), or pass --benchmarks DIR")
    out = None
    if not args.update_results:
        out = Path(args.out).resolve()  # the scripts run from the checkout's root: an absolute path
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--out {args.out!r} cannot be made: {exc.strerror or exc}") from None
    for name in names:
        script = folder / BENCHMARKS[name]
        extra = [] if out is None else ["--out", str(out / f"{script.stem}.json")]
        print(f"== {name}: python {script} {' '.join(extra)}".rstrip(), flush=True)
        code = subprocess.call([sys.executable, str(script), *extra], cwd=folder.parent)
        if code != 0:
            return code
    return 0


def scenarios(args: argparse.Namespace) -> int:
    from flexrig_env.missions import BUILTIN_SCENARIOS

    for name, (_, description) in BUILTIN_SCENARIOS.items():
        print(f"{name:16s} {description}")
    return 0


# -- entry point ------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (``flexrig fly: error: ...``) and exit 2, as every other input error."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is negative: expected an integer >= 0")
    return value


def _baseline(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number (m) nor auto") from None
    return _finite(text)


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _version() -> str:
    import flexrig_env
    from flexrig_env.provenance import git_commit

    git = git_commit()
    where = f" (git {git['commit'][:12]}{', modified' if git['dirty'] else ''})" if git else ""
    return f"flexrig {flexrig_env.__version__}{where}"


class _VersionAction(argparse.Action):
    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(_version())  # computed only when asked (git runs then)
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    from flexrig_env.envs.actuation import ACTION_TYPES

    parser = _Parser(prog="flexrig", description="Two camera drones as a flexible stereo rig.")
    parser.add_argument("--version", action=_VersionAction, help="print the version (and git commit) and exit")
    parser.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fly", help="fly a scenario and write a run folder")
    f.add_argument("--scenario", default="paper_sinusoid", help="built-in name or TOML file (default: the paper's)")
    f.add_argument("--baseline", type=_baseline, help="Dy in metres, or auto: the leader commands it from the "
                   "scene depth (the adaptive rule; needs --perception sfm or predicted)")
    f.add_argument("--duration", type=_finite, help="seconds")
    f.add_argument("--seed", type=_seed, help="integer >= 0 (default 0)")
    for agent in ("leader", "follower"):
        rig = "; every follower of a rig flies it" if agent == "follower" else ""
        f.add_argument(f"--{agent}", help=f"policy: {' | '.join(POLICY_CHOICES)} | an SB3 checkpoint .zip | an RLlib "
                       f"checkpoint directory (default mpc){rig}")
    f.add_argument("--action-type", choices=ACTION_TYPES, help="default: the one an SB3 checkpoint given as "
                   "--leader or --follower was trained for, else thrust_torque")
    f.add_argument("--perception", choices=PERCEPTION_CHOICES, help="default sfm")
    f.add_argument("--out", default="runs/latest", help="run folder, replaced whole (default runs/latest)")
    f.add_argument("--overwrite", action="store_true",
                   help="replace --out even when it is a folder that is not a flexrig run folder")
    f.add_argument("--video", action="store_true", help="write cameras.mp4 (every onboard stream side by side, "
                   "matches drawn between neighbours)")
    f.add_argument("--rerun", action="store_true", help="write run.rrd (Rerun; needs the [viz] extra)")
    f.add_argument("--export", choices=["colmap"], help="write colmap/: the keyframes' images and COLMAP text "
                   "models (true, odometry and SfM poses, the map's points with tracks)")
    f.add_argument("--export-rate", type=_finite, help="images per second for --export instead of the keyframes")
    f.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    f.set_defaults(func=fly)
    e = sub.add_parser("evaluate", help="recompute metrics.json of a run folder from trajectory.csv")
    e.add_argument("run")
    e.set_defaults(func=evaluate)
    x = sub.add_parser("export", help="write RUN/colmap/ for a run folder (flies its config.toml again)")
    x.add_argument("run")
    x.add_argument("--format", default="colmap", choices=["colmap"], help="COLMAP's text model (default)")
    x.add_argument("--export-rate", type=_finite, help="images per second instead of the keyframes")
    x.add_argument("--quiet", action="store_true", help="no summary")
    x.set_defaults(func=export)
    w = sub.add_parser("sweep", help="fly every cell of a sweep file (local Ray, a cluster, or one at a time)")
    w.add_argument("file", nargs="?", help="the sweep file (TOML: scenario, [run], [axes])")
    w.add_argument("--out", default="runs/sweep", help="folder of the cells' run folders (default runs/sweep)")
    w.add_argument("--workers", type=int, help="cells at a time (default: all cores with Ray, else 1)")
    w.add_argument("--address", help="a running Ray cluster's address (auto: the one on this machine)")
    w.add_argument("--retries", type=int, default=1, help="attempts after a cell's first failure (default 1)")
    w.add_argument("--summarize", metavar="DIR", help="print a finished sweep's table instead")
    w.add_argument("--by", help="the axis --summarize groups by")
    w.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    w.set_defaults(func=sweep)
    s = sub.add_parser("scenarios", help="list the built-in scenarios")
    s.set_defaults(func=scenarios)
    b = sub.add_parser("bench", help="run the speed and accuracy benchmarks (a source checkout)")
    b.add_argument("which", nargs="?", default="all", choices=["all", *BENCHMARKS])
    b.add_argument("--benchmarks", help="folder of the benchmark scripts (default: the checkout's benchmarks/)")
    b.add_argument("--out", default="runs/bench", help="folder for the results (default runs/bench)")
    b.add_argument("--update-results", action="store_true",
                   help="write over the tracked results in benchmarks/results/ instead of --out")
    b.set_defaults(func=bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # a usage error (already said in one line), --help or --version
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    logging.basicConfig(level=args.log_level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"flexrig: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # the file system refused (full, read-only, ...): say which file, no traceback
        where = f" {exc.filename!r}" if exc.filename else ""
        print(f"flexrig: error:{where} {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("flexrig: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
