"""The README's code blocks run as written.

Every ```python block runs on its own in a fresh interpreter (a subprocess whose working directory
is a temporary one), and every command of the ```bash blocks is run or checked. Two substitutions
keep flights short, and nothing else is changed:

- in a Python block, ``flexrig_env.parallel_env`` gets ``max_cycles=SHORT_STEPS`` unless the block
  passes its own (the episode is truncated after 1.5 s instead of the scenario's 40 s);
- a ``flexrig fly`` command gets ``--duration SHORT_DURATION`` unless it has its own.

The temporary directory holds links ``baselines`` and ``examples`` to the checkout's, since the
snippets name files of a clone (the shipped checkpoints, the example sweep file), and
``my_site.toml``, which stands for the user's own scenario in the README (the built-in paper
scenario written as TOML). Commands that are not run: ``pip install`` (it would reinstall into the
environment the suite runs in, and needs the network), ``python -m pytest`` (the suite itself),
making or entering a virtual environment, ``ray start`` and ``flexrig sweep --address`` (a
cluster), ``flexrig`` flying an RLlib checkpoint where RLlib is not installed,
``flexrig bench`` and the training and benchmark scripts (minutes to hours: their ``--help`` is run
and the files they name must exist; tests/test_policies.py smoke-trains every config). An unknown
command fails the test, so that each new one is classified here.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from flexrig_env import rllib

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SHORT_STEPS = 150  # 1.5 s at 100 Hz
SHORT_DURATION = "1"  # s, for flexrig fly
HAVE_RLLIB = importlib.util.find_spec("tree") is not None  # RLlib's own dependency: the [rllib] extra

RUNNER = """
import functools, sys
import flexrig_env

_parallel_env = flexrig_env.parallel_env


@functools.wraps(_parallel_env)
def _short(*args, **kwargs):
    kwargs.setdefault("max_cycles", {steps})
    return _parallel_env(*args, **kwargs)


flexrig_env.parallel_env = _short
source = open(sys.argv[1]).read()
exec(compile(source, sys.argv[2], "exec"), {{"__name__": "__main__"}})
"""


def blocks(language: str) -> list[tuple[int, str]]:
    """(line number, text) of every fenced block of ``language`` in the README."""
    text = README.read_text()
    out = []
    for m in re.finditer(rf"^```{language}\n(.*?)^```", text, re.M | re.S):
        out.append((text.count("\n", 0, m.start()) + 1, m.group(1)))
    return out


def commands(block: str) -> list[list[str]]:
    """The commands of a bash block: comments dropped, ``a && b`` split, each shlex-split."""
    out = []
    for line in block.splitlines():
        words = shlex.split(line, comments=True)
        while words:
            cut = words.index("&&") if "&&" in words else len(words)
            if words[:cut]:
                out.append(words[:cut])
            words = words[cut + 1:]
    return out


def classify(cmd: list[str]) -> tuple[str, str]:
    """(what the test does with a README command, why)."""
    if cmd[:2] == ["pip", "install"]:
        return "skip", "pip install reinstalls into the suite's own environment and needs the network"
    if cmd[:3] == ["python", "-m", "pytest"]:
        return "skip", "the test suite itself"
    if cmd[0] == "flexrig" and len(cmd) > 1 and cmd[1] == "bench":
        return "help", "the benchmarks take minutes"
    if cmd[:3] == ["python", "-m", "venv"] or cmd[0] in (".", "source"):
        return "skip", "makes or enters a virtual environment (the suite runs in its own)"
    if cmd[:2] == ["flexrig", "sweep"] and "--address" in cmd:
        return "skip", "sweeps on a running Ray cluster (tests/test_sweep.py starts a two-node one and sweeps on it)"
    if cmd[:2] == ["ray", "start"]:
        return "skip", "starts a Ray cluster node (tests/test_sweep.py starts a two-node one and sweeps on it)"
    if cmd[0] == "flexrig" and any(rllib.is_checkpoint(str(ROOT / w)) for w in cmd) and not HAVE_RLLIB:
        return "skip", "flies an RLlib checkpoint, and RLlib is not installed here (tests/test_rllib.py flies one)"
    if cmd[0] == "flexrig":
        return "run", ""
    if cmd[0] == "python" and len(cmd) > 1 and cmd[1].startswith(("baselines/", "benchmarks/", "examples/")):
        return "help", "training and benchmarks take minutes to hours"
    return "unknown", ""


def _flexrig() -> list[str]:
    script = Path(sys.executable).with_name("flexrig")
    return [str(script)] if script.exists() else [sys.executable, "-m", "flexrig_env"]


def _workdir(tmp_path: Path) -> Path:
    for name in ("baselines", "examples"):
        (tmp_path / name).symlink_to(ROOT / name)
    return tmp_path


def _env() -> dict:
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


# -- fast: the blocks parse and every command is known --------------------------------------------
def test_readme_blocks_parse_and_every_command_is_classified():
    python, bash = blocks("python"), blocks("bash")
    assert len(python) >= 3 and len(bash) >= 3
    for line, source in python:
        compile(source, f"README.md:{line}", "exec")
    for line, block in bash:
        for cmd in commands(block):
            action, _ = classify(cmd)
            assert action != "unknown", f"README.md:{line}: {shlex.join(cmd)!r}: not classified in this file"
            for word in cmd:  # files a command names in the checkout exist
                if word.startswith(("baselines/", "benchmarks/", "examples/")) and action == "help":
                    assert (ROOT / word).exists(), f"README.md:{line}: {word} does not exist"


# -- slow: run them --------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("line, source", blocks("python"), ids=[f"line{n}" for n, _ in blocks("python")])
def test_readme_python_block_runs(tmp_path, line, source):
    work = _workdir(tmp_path)
    (work / "block.py").write_text(source)
    (work / "runner.py").write_text(RUNNER.format(steps=SHORT_STEPS))
    proc = subprocess.run([sys.executable, "runner.py", "block.py", f"README.md:{line}"], cwd=work, env=_env(),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"README.md:{line} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"


@pytest.mark.slow
@pytest.mark.parametrize("line, block", blocks("bash"), ids=[f"line{n}" for n, _ in blocks("bash")])
def test_readme_bash_block_runs(tmp_path, line, block):
    from flexrig_env.scenario import builtin_scenario

    work = _workdir(tmp_path)
    ran = 0
    for cmd in commands(block):
        action, _ = classify(cmd)
        if action == "skip":
            continue
        if action == "help":
            argv = (_flexrig() + cmd[1:2] if cmd[0] == "flexrig" else [sys.executable, cmd[1]]) + ["--help"]
            cwd = ROOT
        else:
            argv = _flexrig() + cmd[1:]
            cwd = work
            if cmd[1] == "fly":
                if "--duration" not in cmd:
                    argv += ["--duration", SHORT_DURATION]
                if "--scenario" in cmd:
                    name = cmd[cmd.index("--scenario") + 1]
                    if name.endswith(".toml") and not (work / name).exists():  # the user's own scenario
                        (work / name).write_text(builtin_scenario("paper_sinusoid").to_toml())
        proc = subprocess.run(argv, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, (f"README.md:{line}: {shlex.join(cmd)!r} exited {proc.returncode}:\n"
                                      f"{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
        ran += 1
    if not ran:
        pytest.skip("every command of this block is skipped: " + "; ".join(
            f"{shlex.join(c)}: {classify(c)[1]}" for c in commands(block)))
