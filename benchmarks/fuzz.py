"""The property-based tests of tests/test_properties.py with many examples: counts and failures.

Runs each property (``env.step`` with arbitrary actions on both step kernels and all three action
types, ``step`` before ``reset``, ``Scenario.from_dict`` on arbitrary TOML-like dicts) under the
``large`` Hypothesis profile of tests/conftest.py, with a fixed seed (each step configuration its
own: ``1000 * seed + index``) and no example database, and records per property the examples
asked for, the examples that ran to completion, what they exercised (steps accepted, refused,
refused after the end or before reset; scenarios accepted or refused) and every failure with
Hypothesis's shrunk falsifying example.

    python benchmarks/fuzz.py [--step-examples 700] [--reset-examples 200] [--scenario-examples 3000]
                              [--seed 0] [--out benchmarks/results/fuzz.json]

Exits 1 when a property failed (after running all of them).
"""

from __future__ import annotations

import argparse
import importlib
import io
import os
import sys
import time
import traceback
from contextlib import redirect_stdout
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, str(ROOT / "tests"))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["HYPOTHESIS_PROFILE"] = "large"

import conftest  # noqa: E402,F401  (registers and loads the Hypothesis profiles)
import hypothesis  # noqa: E402
import test_properties as props  # noqa: E402
from _common import machine, write_json  # noqa: E402
from hypothesis import settings  # noqa: E402


def run_property(name: str, test: str, examples: int, seed: int, factor: int = 1, **params) -> dict:
    """One property with ``examples`` examples (the profile's ``examples / factor``, for a test that
    runs ``factor`` times its profile's examples); its counts and, if it failed, the failure."""
    # The tests take the profile loaded when their module is imported (the scenario property ten
    # times its examples), so the module is imported again under this run's profile.
    global props
    settings.register_profile("fuzz", settings.get_profile("large"), max_examples=max(1, examples // factor),
                              database=None)
    settings.load_profile("fuzz")
    props = importlib.reload(props)
    configured = hypothesis.seed(seed)(getattr(props, test))
    before = props.COUNTS.copy()
    out, failure = io.StringIO(), None
    t0 = time.perf_counter()
    try:
        with redirect_stdout(out):
            configured(**params)
    except Exception as exc:  # a property failed: Hypothesis has shrunk it; keep the report, go on
        notes = getattr(exc, "__notes__", [])
        failure = {"error": f"{type(exc).__name__}: {exc}"[:2000], "falsifying_example": "\n".join(notes)[:4000],
                   "traceback": "".join(traceback.format_exception(exc))[-3000:]}
    wall = time.perf_counter() - t0
    counts = {k: v - before.get(k, 0) for k, v in props.COUNTS.items() if v - before.get(k, 0)}
    entry = {"property": name, **params, "examples_asked": examples, "counts": counts, "wall_s": round(wall, 1),
             "passed": failure is None}
    if failure:
        entry["failure"] = failure
        if out.getvalue():
            entry["failure"]["hypothesis_output"] = out.getvalue()[-4000:]
    status = "ok" if failure is None else "FAILED: " + failure["error"].splitlines()[0][:160]
    print(f"{name} {params or ''}: {examples} examples, {counts}, {wall:.0f} s, {status}", flush=True)
    return entry


def code_version() -> dict:
    """The checkout's commit, and whether files differ from it (the properties test what is on disk)."""
    import subprocess

    def git(*cmd: str) -> str:
        try:
            return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    changed = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()]
    return {"commit": git("rev-parse", "HEAD") or None, "modified_files": changed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--step-examples", type=int, default=700, help="per step kernel and action type")
    parser.add_argument("--reset-examples", type=int, default=200, help="per step kernel and action type")
    parser.add_argument("--scenario-examples", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fuzz.json"))
    args = parser.parse_args()

    t0 = time.perf_counter()
    results = []
    for i, (kernel, action_type) in enumerate((k, a) for k in props.KERNELS for a in props.ACTION_TYPES):
        seed = 1000 * args.seed + i  # each configuration its own examples
        results.append(run_property("step", "test_step_refuses_bad_actions_and_flies_good_ones",
                                    args.step_examples, seed, kernel=kernel, action_type=action_type))
        results.append(run_property("step_before_reset", "test_step_before_reset_is_refused",
                                    args.reset_examples, seed, kernel=kernel, action_type=action_type))
    results.append(run_property("scenario_from_dict", "test_scenario_from_arbitrary_dicts_is_valid_or_names_a_key",
                                args.scenario_examples, args.seed, factor=props.SCENARIO_FACTOR))
    totals: dict[str, int] = {}
    for r in results:
        for k, v in r["counts"].items():
            totals[k] = totals.get(k, 0) + v
    payload = {
        "what": "tests/test_properties.py under the 'large' Hypothesis profile (benchmarks/fuzz.py)",
        "machine": machine(), "hypothesis": hypothesis.__version__, "seed": args.seed, "code": code_version(),
        "examples_asked": sum(r["examples_asked"] for r in results),
        "examples_completed": (totals.get("step sequences", 0) + totals.get("step refused before reset", 0)
                               + totals.get("scenario accepted", 0) + totals.get("scenario refused", 0)),
        "totals": totals, "failed_properties": [f"{r['property']} {r.get('kernel', '')} {r.get('action_type', '')}"
                                                .strip() for r in results if not r["passed"]],
        "wall_s": round(time.perf_counter() - t0, 1), "results": results,
    }
    print("wrote", write_json(args.out, payload))
    print(f"examples asked {payload['examples_asked']}, completed {payload['examples_completed']}, totals {totals}, "
          f"failed: {payload['failed_properties'] or 'none'}")
    sys.exit(1 if payload["failed_properties"] else 0)


if __name__ == "__main__":
    main()
