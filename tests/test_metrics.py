"""Formation metrics on hand-checkable data, and the run-folder writers."""

import json

import numpy as np
import pytest

from flexrig_env.metrics import FlightRecorder, formation_metrics, time_to_formation
from flexrig_env.runs import atomic_write_text, write_csv, write_json


def _episode(n=400, dt=0.01, join_at=100):
    t = np.arange(n) * dt
    lead = np.column_stack([t, np.zeros(n), np.full(n, 2.0)])
    ref_f = lead + [0, -1.0, 0]
    fol = ref_f.copy()
    fol[:join_at] += [0, 0, -1.0]  # 1 m low until it joins
    le = np.zeros((n, 3))
    fe = np.zeros((n, 3))
    fe[:, 0] = 0.01  # roll differs by 0.01 rad throughout
    fe[:, 2] = np.where(np.arange(n) < join_at, 1.0, -0.02)  # yaw off before joining
    baseline = np.linalg.norm(lead - fol, axis=1)
    return {
        "time": t, "leader_position": lead, "follower_position": fol, "leader_reference": lead.copy(),
        "follower_reference": ref_f, "leader_euler": le, "follower_euler": fe,
        "baseline": baseline, "baseline_reference": np.full(n, 1.0),
        "overlap": np.where(np.arange(n) < 200, 0.5, 0.9),
    }


def test_formation_metrics_hand_checked():
    m = formation_metrics(_episode())
    assert m["time_to_formation"] == pytest.approx(1.0)
    assert m["roll_mad"] == pytest.approx(0.01)
    assert m["pitch_mad"] == pytest.approx(0.0)
    assert m["yaw_mad"] == pytest.approx(0.02)
    assert m["baseline_rmse"] == pytest.approx(0.0, abs=1e-12)
    assert m["overlap_min"] == 0.5
    assert m["overlap_mean"] == pytest.approx((100 * 0.5 + 200 * 0.9) / 300)
    assert m["leader_path_rmse"] == 0.0


def test_angle_differences_wrap():
    data = _episode()
    data["leader_euler"][:, 2] = np.pi - 0.01
    data["follower_euler"][:, 2] = -np.pi + 0.01  # 0.02 rad apart across the wrap
    m = formation_metrics(data)
    assert m["yaw_mad"] == pytest.approx(0.02)


def test_never_joining_reports_none():
    t = np.arange(100) * 0.01
    assert time_to_formation(t, np.ones(100), np.zeros(100)) is None
    data = _episode(join_at=10**6)
    assert formation_metrics(data)["roll_mad"] is None


def test_recorder_collects_env_infos():
    import flexrig_env

    env = flexrig_env.parallel_env(scenario="hover")
    rec = FlightRecorder()
    _, infos = env.reset(seed=0)
    rec.record(infos)
    _, rewards, _, _, infos = env.step({a: np.zeros(4, np.float32) for a in env.agents})
    rec.record(infos, rewards)
    arrays = rec.arrays()
    assert len(rec) == 2 and arrays["leader_position"].shape == (2, 3)
    assert arrays["time"][1] == pytest.approx(0.01)
    assert arrays["follower_reward"][1] == rewards["follower"]


def test_writers_are_readable(tmp_path):
    p = write_json(tmp_path / "m.json", {"a": np.float64(1.5), "b": np.arange(3)})
    assert json.loads(p.read_text()) == {"a": 1.5, "b": [0, 1, 2]}
    c = write_csv(tmp_path / "t.csv", {"time": np.arange(3.0), "pos": np.ones((3, 2))})
    assert c.read_text().splitlines()[0] == "time,pos_0,pos_1"
    assert list(tmp_path.glob("*.tmp")) == []
    atomic_write_text(tmp_path / "m.json", "new")
    assert (tmp_path / "m.json").read_text() == "new"
    assert (tmp_path / "m.json").stat().st_mode & 0o044  # readable by others, not mkstemp's 0600


@pytest.mark.parametrize("where", ["os.fsync", "os.replace"])
def test_a_write_interrupted_midway_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch, where):
    target = tmp_path / "metrics.json"
    write_json(target, {"complete": True, "samples": 151})
    before = target.read_bytes()
    calls = []

    def interrupted(*args):  # the write dies after the new bytes went to the temporary file
        calls.append(args)
        raise KeyboardInterrupt

    monkeypatch.setattr(where, interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_json(target, {"complete": False, "samples": 3})
    monkeypatch.undo()
    assert calls, f"{where} was never reached: the test interrupted nothing"
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def _strict_loads(text):
    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_json_is_strict_non_finite_values_become_null_with_a_reason(tmp_path):
    p = write_json(tmp_path / "m.json", {"roll_mad": float("nan"), "map": {"median": np.float32("inf")},
                                         "series": [1.0, -np.inf], "ok": 2.0})
    data = _strict_loads(p.read_text())
    assert data["roll_mad"] is None and data["map"]["median"] is None and data["series"] == [1.0, None]
    assert data["non_finite"] == {"roll_mad": "nan", "map.median": "inf", "series[1]": "-inf"}
    assert data["ok"] == 2.0
    # Read back and written again (flexrig evaluate does), a null keeps its reason; a value now finite drops it.
    data["map"]["median"] = 0.5
    again = _strict_loads(write_json(tmp_path / "m.json", data).read_text())
    assert again["non_finite"] == {"roll_mad": "nan", "series[1]": "-inf"}


def test_a_value_json_cannot_hold_raises_instead_of_writing(tmp_path):
    write_json(tmp_path / "m.json", {"a": 1})
    with pytest.raises(TypeError):
        write_json(tmp_path / "m.json", {"a": object()})
    assert json.loads((tmp_path / "m.json").read_text()) == {"a": 1}
