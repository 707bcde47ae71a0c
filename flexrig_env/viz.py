"""Figures of a flight: the paper's Fig. 4 (3D trajectories) and the formation over time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display needed
import matplotlib.pyplot as plt
import numpy as np

from flexrig_env.assets.world import WorldGeometry, drone_rgba
from flexrig_env.metrics import rig_followers
from flexrig_env.rotations import wrap_angle
from flexrig_env.runs import save_figure

COLOURS = {"leader": "tab:red", "follower": "tab:blue"}


def _colour(agent: str):
    """The pair's colours; a rig's followers in their drones' colours."""
    return COLOURS.get(agent) or drone_rgba(agent)


def _rig(data: dict[str, np.ndarray]) -> list[tuple[str, str]]:
    """Each follower and the prefix of its own baseline and overlap columns ("" for two drones)."""
    followers = rig_followers(data)
    return [("follower", "")] if followers == ["follower"] else [(f, f"{f}_") for f in followers]


def _mark_formation(ax, t_form: float | None) -> None:
    if t_form is not None:
        ax.axvline(t_form, color="0.4", ls="--", lw=1, label="formation reached")


def trajectory_figure(data: dict[str, np.ndarray], world: WorldGeometry | None = None):
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    for agent in ("leader", *rig_followers(data)):
        p = data[f"{agent}_position"]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=_colour(agent), label=agent)
        ax.scatter(*p[0], color=_colour(agent), marker="o", s=20)
    ref = data["leader_reference"]
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], color="k", ls=":", lw=1, label="leader reference")
    if world is not None:
        for box in world.boxes:
            c, h = box.center, box.half_extents
            ax.bar3d(c[0] - h[0], c[1] - h[1], c[2] - h[2], 2 * h[0], 2 * h[1], 2 * h[2], color="0.8",
                     alpha=0.15, edgecolor="0.6", linewidth=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("3D displacement of every quadrotor")
    ax.legend(loc="upper left")
    ax.set_box_aspect((np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())))
    return fig


def attitude_figure(data: dict[str, np.ndarray], t_form: float | None = None):
    t = data["time"]
    rig = _rig(data)
    diffs = {f: wrap_angle(data["leader_euler"] - data[f"{f}_euler"]) for f, _ in rig}
    fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for k, (ax, name) in enumerate(zip(axes, ("roll", "pitch", "yaw"))):
        for f, diff in diffs.items():
            ax.plot(t, diff[:, k], lw=1, **({} if len(rig) == 1 else {"color": _colour(f), "label": f}))
        ax.set_ylabel(f"Δ{name} (rad)")
        _mark_formation(ax, t_form)
        if t_form is not None:
            after = t >= t_form
            span = max(max(float(np.abs(d[after, k]).max()) for d in diffs.values()) * 1.5, 1e-3)
            ax.set_ylim(-span, span)  # the join manoeuvre would otherwise hide the formation
    if len(rig) > 1:
        axes[0].legend(fontsize="small")
    axes[0].set_title("Leader minus follower attitude (after formation: zoomed)")
    axes[-1].set_xlabel("time (s)")
    return fig


def baseline_figure(data: dict[str, np.ndarray], t_form: float | None = None):
    fig, ax = plt.subplots(figsize=(8, 3.5))
    rig = _rig(data)
    if len(rig) == 1:
        ax.plot(data["time"], data["baseline"], label="distance between the drones")
        ax.plot(data["time"], data["baseline_reference"], "k--", lw=1, label="desired baseline Dy")
    for f, prefix in rig if len(rig) > 1 else ():
        ax.plot(data["time"], data[f"{prefix}baseline"], color=_colour(f), label=f"{f} to the leader")
        ax.plot(data["time"], data[f"{prefix}baseline_reference"], "--", color=_colour(f), lw=1, label=f"{f}'s slot")
    _mark_formation(ax, t_form)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("baseline (m)")
    ax.legend()
    return fig


def overlap_figure(data: dict[str, np.ndarray], t_form: float | None = None):
    fig, ax = plt.subplots(figsize=(8, 3.5))
    rig = _rig(data)
    if len(rig) == 1:
        ax.plot(data["time"], data["overlap"])
    for f, prefix in rig if len(rig) > 1 else ():
        ax.plot(data["time"], data[f"{prefix}overlap"], color=_colour(f), label=f)
    if len(rig) > 1:
        ax.legend(fontsize="small")
    _mark_formation(ax, t_form)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("field-of-view overlap")
    ax.set_title("Fraction of the leader camera's view that the follower camera also sees")
    if len(rig) > 1:
        ax.set_title("Fraction of the leader camera's view that each follower's camera also sees")
    return fig


def save_flight_figures(folder: str | Path, data: dict[str, np.ndarray], t_form: float | None,
                        world: WorldGeometry | None = None) -> list[Path]:
    folder = Path(folder)
    out = []
    for name, fig in (("trajectory_3d.png", trajectory_figure(data, world)),
                      ("attitude_difference.png", attitude_figure(data, t_form)),
                      ("baseline.png", baseline_figure(data, t_form)),
                      ("overlap.png", overlap_figure(data, t_form))):
        out.append(save_figure(fig, folder / name))
        plt.close(fig)
    return out


def save_reconstruction_figure(path: str | Path, points: np.ndarray, world: WorldGeometry) -> Path:
    """The sparse map coloured by each point's distance to the true surfaces (the paper's Fig. 5,
    made quantitative), over the cubes' outlines."""
    err = world.distance_to_surface(points) if len(points) else np.zeros(0)
    fig = plt.figure(figsize=(9, 6))
    ax = fig.add_subplot(projection="3d")
    for box in world.boxes:
        c, h = box.center, box.half_extents
        ax.bar3d(c[0] - h[0], c[1] - h[1], c[2] - h[2], 2 * h[0], 2 * h[1], 2 * h[2], color="0.85", alpha=0.08,
                 edgecolor="0.6", linewidth=0.3)
    if len(points):
        sc = ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=np.minimum(err, 0.2) * 100, cmap="viridis",
                        s=2, vmin=0, vmax=20)
        fig.colorbar(sc, ax=ax, shrink=0.6, label="distance to the true surface (cm, clipped at 20)")
        ax.set_title(f"Map: {len(points)} voxels, median error {100 * np.median(err):.1f} cm")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    out = save_figure(fig, path)
    plt.close(fig)
    return out
