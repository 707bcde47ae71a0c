"""Flight metrics from the simulator's true states: what the paper reports, and more.

:class:`FlightRecorder` collects the per-step ``infos`` of a parallel-env episode into arrays;
:func:`formation_metrics` turns them into the figures of the paper's Section IV (mean absolute
roll, pitch and yaw differences between the drones after the formation is reached) plus baseline
error, time to formation, path tracking and field-of-view overlap.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flexrig_env.formation import FORMATION_REACHED_DISTANCE, FORMATION_REACHED_HOLD, FORMATION_REACHED_YAW
from flexrig_env.rotations import wrap_angle


@dataclass
class FlightRecorder:
    """Accumulates ``infos`` of both agents step by step (call :meth:`record` after reset and each step)."""

    columns: dict[str, list] = field(default_factory=dict)

    def record(self, infos: dict[str, dict[str, Any]], rewards: dict[str, float] | None = None,
               inputs: dict[str, np.ndarray] | None = None) -> None:
        """One sample; ``inputs`` (agent -> u1..u4 applied) is recorded when given (pass it every time or never)."""
        row = {"time": infos["leader"]["time"], "overlap": infos["leader"]["overlap"],
               "baseline": infos["leader"]["baseline"],
               "baseline_reference": infos.get("follower", infos["leader"])["baseline_reference"]}
        rig = len(infos) > 2
        for agent, info in infos.items():
            if rig and agent != "leader":  # each follower's own distance, slot and overlap
                for key in ("baseline", "baseline_reference", "overlap"):
                    row[f"{agent}_{key}"] = info[key]
            row[f"{agent}_position"] = np.asarray(info["position"], dtype=float).copy()
            row[f"{agent}_quaternion"] = np.asarray(info["quaternion"], dtype=float).copy()
            row[f"{agent}_velocity"] = np.asarray(info["velocity"], dtype=float).copy()
            row[f"{agent}_euler"] = np.asarray(info["euler"], dtype=float).copy()
            row[f"{agent}_reference"] = np.asarray(info["reference"]["position"], dtype=float).copy()
            row[f"{agent}_reward"] = float(rewards[agent]) if rewards else 0.0
            if inputs is not None:
                row[f"{agent}_inputs"] = np.asarray(inputs[agent], dtype=float).copy()
        for key, value in row.items():
            self.columns.setdefault(key, []).append(value)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.columns.items()}

    def __len__(self) -> int:
        return len(self.columns.get("time", []))


def time_to_formation(t: np.ndarray, follower_error: np.ndarray, yaw_difference: np.ndarray,
                      hold: float = FORMATION_REACHED_HOLD) -> float | None:
    """First time from which the follower stays within the formation-reached tolerances for ``hold`` s
    (:data:`~flexrig_env.formation.FORMATION_REACHED_DISTANCE` of its reference, yaws within
    :data:`~flexrig_env.formation.FORMATION_REACHED_YAW`)."""
    ok = (follower_error < FORMATION_REACHED_DISTANCE) & (np.abs(yaw_difference) < FORMATION_REACHED_YAW)
    if len(t) < 2:
        return None
    dt = float(np.median(np.diff(t)))
    need = max(1, int(round(hold / dt)))
    run = 0
    for i, flag in enumerate(ok):
        run = run + 1 if flag else 0
        if run >= need:
            return float(t[i - need + 1])
    return None


def rig_followers(data: dict[str, np.ndarray]) -> list[str]:
    """The followers recorded in ``data``: ``["follower"]``, or a rig's ``follower_1`` .. in order."""
    if "follower_position" in data:
        return ["follower"]
    names = [k[: -len("_position")] for k in data if k.startswith("follower_") and k.endswith("_position")]
    return sorted(names, key=lambda n: int(n.rsplit("_", 1)[1]))


def formation_metrics(data: dict[str, np.ndarray]) -> dict[str, Any]:
    """Metrics of one episode from :meth:`FlightRecorder.arrays`.

    Attitude differences are wrapped to (-pi, pi]. Everything marked ``after_formation`` is over
    the samples from the time the formation is reached on; when it never is, those are None.

    A rig of more than two drones: ``followers`` holds each follower's metrics (its attitude against
    the leader's, its distance to the leader against its slot's, its overlap with the leader's
    camera), and the top-level figures are the worst follower's (the rig is formed when its last
    follower is: the latest time to formation, the largest MADs and errors, the smallest overlap).
    """
    leader_err = np.linalg.norm(data["leader_position"] - data["leader_reference"], axis=1)
    followers = rig_followers(data)
    if followers == ["follower"]:
        return _follower_metrics(data, "follower", "", leader_err)
    each = {f: _follower_metrics(data, f, f"{f}_", leader_err) for f in followers}
    out = {k: each[followers[0]][k] for k in ("duration", "samples", "leader_path_rmse")}
    times = [m["time_to_formation"] for m in each.values()]
    out["time_to_formation"] = None if None in times else max(times)
    worst = {"roll_mad": max, "pitch_mad": max, "yaw_mad": max, "baseline_rmse": max, "follower_position_rmse": max,
             "leader_path_rmse_after_formation": max, "overlap_min": min, "overlap_mean": min}
    for key, pick in worst.items():
        values = [m.get(key) for m in each.values()]
        out[key] = None if out["time_to_formation"] is None or None in values else pick(values)
    out["followers"] = each
    return out


def _follower_metrics(data: dict[str, np.ndarray], follower: str, prefix: str, leader_err: np.ndarray) -> dict:
    """One follower's metrics; ``prefix`` names its own baseline and overlap columns ("" for two drones)."""
    t = data["time"]
    diff = wrap_angle(data["leader_euler"] - data[f"{follower}_euler"])
    follower_err = np.linalg.norm(data[f"{follower}_position"] - data[f"{follower}_reference"], axis=1)
    t_form = time_to_formation(t, follower_err, diff[:, 2])
    out: dict[str, Any] = {
        "duration": float(t[-1] - t[0]) if len(t) else 0.0,
        "samples": int(len(t)),
        "time_to_formation": t_form,
        "leader_path_rmse": float(np.sqrt(np.mean(leader_err**2))),
    }
    if t_form is None:
        out.update({k: None for k in ("roll_mad", "pitch_mad", "yaw_mad", "baseline_rmse",
                                      "follower_position_rmse", "overlap_min", "overlap_mean")})
        return out
    after = t >= t_form
    mad = np.mean(np.abs(diff[after]), axis=0)
    baseline_err = data[f"{prefix}baseline"][after] - data[f"{prefix}baseline_reference"][after]
    overlap = data[f"{prefix}overlap"][after]
    out.update({
        "roll_mad": float(mad[0]), "pitch_mad": float(mad[1]), "yaw_mad": float(mad[2]),
        "baseline_rmse": float(np.sqrt(np.mean(baseline_err**2))),
        "follower_position_rmse": float(np.sqrt(np.mean(follower_err[after] ** 2))),
        "leader_path_rmse_after_formation": float(np.sqrt(np.mean(leader_err[after] ** 2))),
        "overlap_min": float(np.min(overlap)),
        "overlap_mean": float(np.mean(overlap)),
    })
    return out
