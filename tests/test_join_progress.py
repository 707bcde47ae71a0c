"""baselines/join_progress.py: the learning curve of training stages that start from one another."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "baselines" / "join_progress.py"


def _log(path: Path, steps: list[int], reward: list[float]) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time/total_timesteps", "rollout/ep_rew_mean"])
        w.writerows(zip(steps, reward))
    return path


def test_stages_are_counted_across_and_labelled(tmp_path):
    a = _log(tmp_path / "a.csv", [4096, 8192], [1.0, 2.0])
    b = _log(tmp_path / "b.csv", [4096, 8192, 12288], [3.0, 4.0, 5.0])
    out = tmp_path / "joined.csv"
    proc = subprocess.run([sys.executable, str(SCRIPT), str(out), str(a), str(b)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.DictReader(open(out, newline="")))
    assert [int(r["time/total_timesteps"]) for r in rows] == [4096, 8192, 12288, 16384, 20480]
    assert [r["stage"] for r in rows] == ["1", "1", "2", "2", "2"]
    assert [float(r["rollout/ep_rew_mean"]) for r in rows] == [1.0, 2.0, 3.0, 4.0, 5.0]


def test_a_missing_or_foreign_log_is_one_line_and_writes_nothing(tmp_path):
    out = tmp_path / "joined.csv"
    proc = subprocess.run([sys.executable, str(SCRIPT), str(out), str(tmp_path / "none.csv")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "no such progress log" in proc.stderr and "Traceback" not in proc.stderr
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    proc = subprocess.run([sys.executable, str(SCRIPT), str(out), str(tmp_path / "other.csv")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "not an SB3 progress log" in proc.stderr
    assert not out.exists()
