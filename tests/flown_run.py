"""One short run folder flown once per test session, shared by the run-folder test files (each
works on copies): flying costs seconds here, evaluating a copy milliseconds."""

from pathlib import Path

import pytest

from flexrig_env.cli import main

FAST = ["--leader", "reference", "--follower", "reference", "--perception", "none", "--quiet", "--duration", "0.5"]
_FLOWN: dict[str, Path] = {}


def flown_once(tmp_path_factory) -> Path:
    """The folder of ``flexrig fly`` with FAST options (without its figures, which take seconds to
    draw and which these tests do not read). Do not modify it: copy it."""
    if "run" not in _FLOWN:
        out = tmp_path_factory.mktemp("flown") / "run"
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr("flexrig_env.viz.save_flight_figures", lambda *a, **k: None)
            assert main(["fly", "--out", str(out), *FAST]) == 0
        _FLOWN["run"] = out
    return _FLOWN["run"]
