"""A run folder's life: made whole in a hidden sibling, swapped into place, and read back strictly.

``flexrig fly --out DIR`` writes into ``.DIR.flexrig-new-XXXX`` next to ``DIR`` and, at the end
(also after Ctrl-C or SIGTERM), moves it to ``DIR``: a run owns its folder, and no file of an
earlier run survives there. An existing ``DIR`` is replaced only when it is a run folder (its
``config.toml`` has the ``[run]`` table that ``fly`` writes) or empty, or with ``--overwrite``;
anything else is refused before anything is written. The readers here give errors that name the
file and line (``ValueError``), for ``flexrig evaluate``.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from flexrig_env.validation import Problem, is_integer, is_real, raise_if_any

POLICY_CHOICES = ("mpc", "mpc_offset_free", "reference", "reference_integral")  # the last two: for disturbances
PERCEPTION_CHOICES = ("geometric", "none", "sfm", "predicted")
STAGING = ".flexrig-new-"
RETIRED = ".flexrig-old-"


def policy_problem(spec: Any) -> str | None:
    from flexrig_env import rllib

    if isinstance(spec, str) and (spec in POLICY_CHOICES or spec.endswith(".zip") or rllib.is_checkpoint(spec)):
        return None
    return f"one of {list(POLICY_CHOICES)}, an SB3 checkpoint .zip or an RLlib checkpoint directory"


def _run_checks() -> dict[str, Any]:
    from flexrig_env.envs.actuation import ACTION_TYPES

    number = lambda v: is_real(v) and math.isfinite(v)  # noqa: E731
    return {  # key -> what is expected, or None when the value is acceptable
        "seed": lambda v: None if is_integer(v) and v >= 0 else "an integer >= 0",
        "leader": policy_problem, "follower": policy_problem,
        "perception": lambda v: None if v in PERCEPTION_CHOICES else f"one of {list(PERCEPTION_CHOICES)}",
        "action_type": lambda v: None if v in ACTION_TYPES else f"one of {list(ACTION_TYPES)}",
        "baseline": lambda v: None if v == "auto" else "'auto' (the leader commands the baseline by the adaptive rule)",
        "control_rate": lambda v: None if number(v) and v > 0 else "a positive number of Hz",
        "physics_dt": lambda v: None if number(v) and v > 0 else "a positive number of seconds",
        "flexrig_env": lambda v: None if isinstance(v, str) else "a version string (the flexrig_env that wrote it)",
    }


def run_problems(run: Any) -> list[Problem]:
    """Every unknown key and bad value of a ``[run]`` table."""
    if not isinstance(run, dict):
        return [Problem("run", run, "a [run] table")]
    checks = _run_checks()
    problems = []
    for key, value in run.items():
        if key not in checks:
            problems.append(Problem(f"run.{key}", value, "", text=(
                f"run.{key} = {value!r}: unknown key (the [run] table takes {', '.join(checks)})")))
        elif (expected := checks[key](value)) is not None:
            problems.append(Problem(f"run.{key}", value, expected))
    return problems


def run_options(run: Any, source: str) -> dict[str, Any]:
    """A ``[run]`` table, checked: every unknown key and bad value named at once (``ValueError``)."""
    raise_if_any(run_problems(run), source)
    return dict(run)


def is_run_folder(path: Path) -> bool:
    """A folder that ``flexrig fly`` wrote: its ``config.toml`` holds a ``[run]`` table naming flexrig_env."""
    from flexrig_env.scenario import tomllib

    try:
        config = tomllib.loads((path / "config.toml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    run = config.get("run")
    return isinstance(run, dict) and "flexrig_env" in run


def _problem(path: Path, overwrite: bool) -> str | None:
    """Why ``path`` cannot become a run folder, or None."""
    if path.is_symlink() or path.exists():
        if not path.is_dir():
            return "is an existing file, not a folder"
        if path.is_symlink():
            return "is a symbolic link: give the folder it points to"
        cwd = Path.cwd().resolve()
        if path.resolve() == cwd or path.resolve() in cwd.parents:
            return "holds the current directory: give a folder of its own"
        if not overwrite and any(path.iterdir()) and not is_run_folder(path):
            return ("is a folder that is not a flexrig run folder (no config.toml with a [run] table): "
                    "give another --out, or --overwrite to replace it and everything in it")
        return None
    for parent in path.parents:
        if parent.is_dir():
            break
        if parent.exists() or parent.is_symlink():
            return f"cannot be made: {str(parent)!r} is a file, not a folder"
    return None


class RunFolder:
    """The staging folder of one run (``.path``) and where it goes (``.out``)."""

    def __init__(self, out: str | Path, overwrite: bool = False) -> None:
        self.out = Path(os.path.abspath(out))
        self.overwrite = overwrite
        name = str(out)
        problem = _problem(self.out, overwrite)
        if problem is not None:
            raise ValueError(f"--out {name!r} {problem}")
        self._made = [p for p in self.out.parents if not p.exists()]  # parents made here, removed by discard
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            if not os.access(self.out.parent, os.W_OK | os.X_OK):
                raise PermissionError(13, "Permission denied")
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.out.name}{STAGING}", dir=self.out.parent))
            os.chmod(self.path, 0o777 & ~_umask())  # mkdtemp makes 0700; the usual permissions
        except OSError as exc:
            self._remove_made()
            raise ValueError(f"--out {name!r} cannot be written: {exc.strerror or exc}") from None

    def commit(self) -> Path:
        """Move the finished run into place, replacing the folder there (checked again now)."""
        problem = _problem(self.out, self.overwrite)
        if problem is not None:
            raise ValueError(f"{self.out} {problem} (it changed during the flight); the run was kept in {self.path}")
        retired = None
        if self.out.exists():
            retired = Path(tempfile.mkdtemp(prefix=f".{self.out.name}{RETIRED}", dir=self.out.parent))
            os.rename(self.out, retired / self.out.name)
        try:
            os.rename(self.path, self.out)
        except OSError:
            if retired is not None:
                os.rename(retired / self.out.name, self.out)
                retired.rmdir()
            raise
        if retired is not None:
            shutil.rmtree(retired, ignore_errors=True)
        return self.out

    def discard(self) -> None:
        """Remove the staging folder (a run that never started): the folder at ``out`` is untouched."""
        shutil.rmtree(self.path, ignore_errors=True)
        self._remove_made()

    def _remove_made(self) -> None:
        for parent in self._made:  # deepest first
            try:
                parent.rmdir()
            except OSError:
                break


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class VideoWriter:
    """The onboard streams side by side (two, or every drone's of a rig), ORB matches drawn between
    each stream and the next, written as MP4 at the camera rate."""

    def __init__(self, path: Path, camera, streams: int = 2) -> None:
        import cv2

        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp.mp4")
        self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"), camera.rate,
                                      (streams * camera.width, camera.height))
        if not self.writer.isOpened():
            raise ValueError(f"--video: OpenCV cannot write MP4 files here ({self.tmp})")
        self.orb = cv2.ORB_create(500)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def add(self, *images: np.ndarray) -> None:
        """One frame of every stream (RGB, in the order the writer was made for)."""
        import cv2

        frame = np.concatenate(images, axis=1)[..., ::-1].copy()
        gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images]
        features = [self.orb.detectAndCompute(g, None) for g in gray]
        width = images[0].shape[1]
        for k, ((k1, d1), (k2, d2)) in enumerate(zip(features, features[1:])):
            if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
                continue
            for pair in self.matcher.knnMatch(d1, d2, k=2):
                if len(pair) == 2 and pair[0].distance < 0.75 * pair[1].distance:
                    a, b = k1[pair[0].queryIdx].pt, k2[pair[0].trainIdx].pt
                    cv2.line(frame, (int(a[0]) + k * width, int(a[1])), (int(b[0]) + (k + 1) * width, int(b[1])),
                             (0, 255, 0), 1, cv2.LINE_AA)
        self.writer.write(frame)

    def close(self) -> None:
        self.writer.release()
        os.replace(self.tmp, self.path)
