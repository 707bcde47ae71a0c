"""The robustness benchmark's smoke test (issue 16, section 4): ``--quick`` on one flight axis and
one sensor axis, the whole script as a user runs it (the full grid stays in the benchmark)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_quick_grid_measures_what_each_axis_costs(tmp_path):
    out = tmp_path / "robustness.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "robustness.py"), "--quick", "--axes", "wind",
                          "frame_drop", "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-4000:]
    d = json.loads(out.read_text())
    assert d["axes"] == ["wind", "frame_drop"] and d["seeds"] == 2 and d["map_seeds"] == 1
    assert out.with_suffix(".png").stat().st_size > 10_000  # the figure beside it
    wind = d["summary"]["wind"]
    assert set(wind["controllers"]) == {"mpc", "reference", "ppo_follower"}
    for controller, rows in wind["controllers"].items():
        assert [r["level"] for r in rows] == [0.0, 1.0, 3.0, 5.0] and all(r["flights"] == 2 for r in rows)
        assert rows[0]["formation_held"] == 1.0, controller  # still air: every controller holds it
    # 5 m/s from the side costs the PPO follower, trained in still air, the formation or much of its
    # baseline accuracy; the offset-free NMPC holds it
    ppo, mpc = wind["controllers"]["ppo_follower"], wind["controllers"]["mpc"]
    assert ppo[-1]["formation_held"] < 1.0 or ppo[-1]["baseline_rmse_median"] > 2 * ppo[0]["baseline_rmse_median"]
    assert mpc[-1]["baseline_rmse_median"] < 0.01
    # the sensor axis: the real map, flown by the NMPC only; lost frames are skipped, never raise
    drop = d["summary"]["frame_drop"]["controllers"]
    assert set(drop) == {"mpc"} and [r["level"] for r in drop["mpc"]] == [0.0, 0.05, 0.2]
    assert all(r["map_aligned_median"] is not None and r["map_aligned_median"] < 0.05 for r in drop["mpc"])
    flights = {f["level"]: f for f in d["flights"] if f["axis"] == "frame_drop"}
    assert sum(flights[0.2]["map"]["skipped_frames"].values()) > sum(flights[0.0]["map"]["skipped_frames"].values())
