"""Write the README's benchmark tables from the JSON the benchmarks wrote (so that every figure in
the README comes from a rerunnable command): ``python benchmarks/readme_tables.py``.

Fills the blocks between ``<!-- sfm-table -->`` / ``<!-- /sfm-table -->`` and
``<!-- sfm-study -->`` / ``<!-- /sfm-study -->`` from ``benchmarks/results/reconstruction.json``,
``<!-- mpc-table -->`` from ``benchmarks/results/mpc_solve.json``, ``<!-- env-table -->`` from
``benchmarks/results/env_throughput.json``, ``<!-- predicted-table -->`` from
``benchmarks/results/predicted_map.json`` (and ``env_throughput_predicted.json``) and
``<!-- active-table -->`` from ``benchmarks/results/active_sensing.json``, ``<!-- rig-speed -->`` from
``benchmarks/results/env_throughput_rigs.json`` and ``<!-- colmap-table -->``
from ``benchmarks/results/colmap_compare.json``, ``<!-- disturbance-table -->`` from
``benchmarks/results/disturbance_targets.json``, ``<!-- rl-benchmark -->`` from
``baselines/results/benchmark.md`` (``python baselines/benchmark.py``), ``<!-- scaling-table -->``
from ``benchmarks/results/scaling.md`` (``python benchmarks/scaling.py``), ``<!-- error-budget -->`` from
``benchmarks/results/map_error_budget.json``.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from flexrig_env.runs import atomic_write_text  # noqa: E402


def cm(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} cm"


def sfm_table(d: dict) -> str:
    conf = d["configurations"]
    cols = [("default", "default (fused rotation, features + block matching)"),
            ("sparse", "features only"), ("paper", "paper's Algorithms 1-2 (images, ICP, features)")]
    t = d["targets"]

    def row(name: str, fn, target: str) -> str:
        return f"| {name} | " + " | ".join(fn(conf[k]) for k, _ in cols) + f" | {target} |"

    def met(key: str) -> str:
        return "met" if t[key]["met"] else "not met"

    lines = [
        "| metric | " + " | ".join(label for _, label in cols) + " | target |",
        "|---|" + "---|" * len(cols) + "---|",
        row("median distance to the true surfaces, confirmed / every voxel",
            lambda f: f"{cm(f['map_confirmed']['median'])} / {cm(f['map_all']['median'])}",
            f"<= 2 cm ({met('median_point_error_m (confirmed map)')} / {met('median_point_error_m (every voxel)')})"),
        row("voxels, confirmed / every",
            lambda f: f"{f['map_confirmed']['points']:,} / {f['map_all']['points']:,}", ""),
        row("precision at 5 cm within 10 m, confirmed / every voxel",
            lambda f: f"{f['map_confirmed_within_10m']['precision_5cm']:.2f} / "
                      f"{f['map_within_10m']['precision_5cm']:.2f}",
            f">= 0.9 ({met('precision_5cm_within_10m (confirmed map)')})"),
        row("completeness: 25 cm cells seen by a keyframe's two cameras holding a point within 5 cm, "
            "confirmed / every voxel",
            lambda f: f"{f['completeness_of_stereo_seen_cells_confirmed']:.2f} / "
                      f"{f['completeness_of_stereo_seen_cells']:.2f} of {f['cells_stereo_seen']:,}",
            f">= 0.5 ({met('completeness_of_stereo_seen_cells (confirmed map)')} / "
            f"{met('completeness_of_stereo_seen_cells (every voxel)')})"),
        row("completeness: the same of the cells seen by either camera, confirmed / every voxel",
            lambda f: f"{f['completeness_of_seen_cells_confirmed']:.2f} / "
                      f"{f['completeness_of_seen_cells']:.2f} of {f['cells_seen']:,}",
            f">= 0.5 ({met('completeness_of_seen_cells (every voxel)')})"),
        row("median relative rotation error per keyframe pair (images' own two-view)",
            lambda f: f"{f['relative_rotation_error_deg']['median']:.3f}° "
                      f"({f['two_view_rotation_error_deg']['median']:.3f}°)",
            f"<= 0.2° ({met('median_rotation_error_deg')})"),
        row("median translation-direction error per keyframe pair",
            lambda f: f"{f['translation_direction_error_deg']['median']:.2f}°",
            f"<= 1° ({met('median_translation_direction_error_deg')})"),
        row("keyframes (of which restarted from odometry)",
            lambda f: f"{f['keyframes']} ({f['keyframes_from_odometry']})", ""),
        row("mean time per frame pair between keyframes (KLT tracking)",
            lambda f: f"{f['ms_per_frame_between_keyframes']['mean']:.0f} ms",
            f"<= 25 ms ({met('ms_per_frame_between_keyframes')})"),
        row("mean time per keyframe", lambda f: f"{f['ms_per_keyframe']['mean']:.0f} ms",
            f"<= 150 ms ({met('ms_per_keyframe')})"),
    ]
    others = ", ".join(f"`{k}`: {cm(v['map_confirmed']['median'])} confirmed / {cm(v['map_all']['median'])} every voxel"
                       for k, v in conf.items() if k not in dict(cols))
    text = "\n".join(lines) + f"\n\nThe other configurations: {others}."
    worlds = d.get("worlds", {})
    if worlds:
        names = list(next(iter(worlds.values())))
        text += ("\n\nThe same flight over other worlds of the same statistics (world seed; the paper world is 7), "
                 "confirmed map: median / precision at 5 cm / completeness (two cameras):\n\n"
                 "| world | " + " | ".join(f"`{n}`" for n in names) + " |\n|---|" + "---|" * len(names) + "\n")
        for seed, v in worlds.items():
            text += (f"| {seed} | " + " | ".join(
                f"{cm(v[n]['confirmed_median_m'])} / {v[n]['confirmed_precision_5cm']:.2f} / "
                f"{v[n]['confirmed_completeness_stereo_seen']:.2f}" for n in names) + " |\n")
        text = text.rstrip("\n")
    return text


def sfm_study(d: dict) -> str:
    study = d["baseline_study"]
    bins = sorted({b for v in study.values() for b in v.get("bins", {})}, key=lambda k: float(k.split("-")[0]))
    lines = ["| baseline | pairs | " + " | ".join(f"depth {b} m" for b in bins) + " |",
             "|---|---|" + "---|" * len(bins)]
    for b, v in study.items():
        cells = [cm(v["bins"][k]["median_error"]) if k in v.get("bins", {}) else "" for k in bins]
        lines.append(f"| {float(b):g} m | {v.get('pairs', 0)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + (f"\n\n(Median point error per depth bin; σd = {d['sigma_d_px_fitted_at_1m']:.2f} px "
                               "fitted at 1 m for the stereo-model lines in the plot.)")


def ms(x: float) -> str:
    return f"{x:.2g}" if x < 10 else f"{x:.0f}"


def mpc_table(d: dict) -> str:
    r = d["results"]
    horizons = sorted({int(k.rsplit("_N", 1)[1]) for k in r})
    rows = [("sqp_hpipm", "SQP (Gauss-Newton) + HPIPM, default"), ("sqp_hpipm_codegen", "same, C code generated"),
            ("sqp_qrqp", "SQP (Gauss-Newton) + qrqp"), ("sqp_qrqp_codegen", "same, C code generated"),
            ("ipopt", "ipopt")]
    default = d["default"]["horizon"]
    lines = ["| solver | " + " | ".join(f"Np = {n}" + (" (default)" if n == default else "") for n in horizons)
             + " |", "|---|" + "---|" * len(horizons)]
    for key, label in rows:
        cells = []
        for n in horizons:
            v = r.get(f"{key}_N{n}")
            cells.append("" if v is None else f"{ms(v['median_ms'])} / {ms(v['p99_ms'])} ms"
                         + (f" ({v['failed']} failed)" if v["failed"] else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    c, k, t = d["closed_loop"], d["cascade"]["closed_loop"], d["targets"]
    w, a = c["whole_flight"], c["after_formation"]
    met = {name: "met" if v["met"] else "not met" for name, v in t.items()}
    return "\n".join(lines) + (
        f"\n\nIn closed loop (both drones, {w['solves']} solves in {d['duration_s']:g} s): median "
        f"{w['median_ms']:.2f} ms, p99 {w['p99_ms']:.2f} ms, max {w['max_ms']:.1f} ms over the whole flight; "
        f"p99 {a['p99_ms']:.2f} ms after the formation is reached. The paper's cascade: median "
        f"{k['whole_flight']['median_ms']:.2f} ms, p99 {k['whole_flight']['p99_ms']:.2f} ms. The paper's "
        f"experiment without cameras on MPC: {d['real_time_factor']['perception_none']:.1f}x real time "
        f"(target 5x, {met['real_time_factor']}). Targets at the default horizon (replayed): median "
        f"{t['median_ms_default']['measured']:.2f} ms <= 2 ms ({met['median_ms_default']}), p99 "
        f"{t['p99_ms_default']['measured']:.2f} ms <= 10 ms ({met['p99_ms_default']}).")


def env_table(d: dict) -> str:
    r, c, t, f = d["results"], d["camera"], d["targets"], d["step_floor"]

    def rate(key: str) -> str:
        return f"{r[key]['steps_per_s_median']:,.0f} steps/s"

    met = {name: "met" if v["met"] else "not met" for name, v in t.items()}
    state = r["state_geometric_overlap"]["steps_per_s_median"]
    python = r["state_geometric_overlap_python_step"]["steps_per_s_median"]
    lines = ["| configuration | measured | target |", "|---|---|---|",
             f"| state obs, random actions, 100 Hz control, geometric overlap | {rate('state_geometric_overlap')} "
             f"({state / d['control_rate_hz']:.0f}x real time) | 20,000 steps/s ({met['state_steps_per_s']}) |",
             "| the same with `step_kernel=\"python\"` (no C compiler) | "
             f"{rate('state_geometric_overlap_python_step')} "
             f"({state / python:.1f}x slower) | |",
             f"| state obs, `perception=None` | {rate('state_no_perception')} | |",
             f"| state obs, `thrust_rates` (inner rate loop at the physics rate) | {rate('state_thrust_rates')} | |",
             f"| both 640x480 cameras at 20 Hz: frames/s in the env vs a bare `mujoco.Renderer` | "
             f"{c['env_frames_per_s']:.1f} vs {c['bare_renderer_frames_per_s']:.1f} (ratio {c['ratio']:.2f}) | "
             f">= 0.9 ({met['camera_ratio']}) |"]
    return "\n".join(lines) + (
        f"\n\nOf a state-only step without perception ({f['state_no_perception_us']:.0f} µs, compiled step "
        f"kernel): {f['physics_us']:.0f} µs in `mj_step` (two 5 ms physics steps, both drones in the air), "
        f"{f['return_values_us']:.0f} µs to rebuild the step's return values (the five per-agent dicts, "
        f"infos of the same structure, fresh arrays) with nothing computed, and "
        f"{f['env_computation_us']:.0f} µs for the rest (action checks, thrusts, observations, rewards, "
        f"failure checks). Default env's step kernel in this run: {d['step_kernel'].split(' (')[0]}.")


def _met(target: dict) -> str:
    return "met" if target["met"] else "not met"


def predicted_table(pm: dict, speed: dict | None) -> str:
    """The predicted map against the real pipeline (benchmarks/predicted_map.py), and its speed."""
    lines = ["| flights | worlds | completeness: Pearson r | within 0.1 of the measured | mean abs. difference | "
             "median error: Pearson r | mean abs. difference |", "|---|---|---|---|---|---|---|"]
    for role, worlds in (("fit", pm["fit_worlds"]), ("validation", pm["validation_worlds"])):
        x = pm["summary"][role]
        lines.append(f"| {x['flights']} ({role}) | {', '.join(map(str, worlds))} | {x['completeness_pearson_r']:.3f} | "
                     f"{x['fraction_within_0.1']:.0%} | {x['completeness_mean_abs_diff']:.3f} | "
                     f"{x['median_error_pearson_r']:.2f} | {cm(x['median_error_mean_abs_diff_m'])} |")
    t = pm["targets"]
    text = "\n".join(lines) + (
        f"\n\nTargets on the validation worlds: Pearson r >= 0.9 for completeness "
        f"({t['completeness_pearson_r']['measured']:.3f}, {_met(t['completeness_pearson_r'])}), "
        f"within 0.1 on >= 80% of flights ({t['fraction_within_0.1']['measured']:.0%}, "
        f"{_met(t['fraction_within_0.1'])}).")
    if speed is not None:
        r = speed["results"]
        fast, plain = (r[k]["steps_per_s_median"] for k in ("in_formation_predicted", "in_formation_no_perception"))
        text += (f" Speed (`python benchmarks/env_throughput.py --only-predicted`, one recorded in-formation flight "
                 f"replayed, interleaved): {fast:,.0f} state-only steps/s with `perception=\"predicted\"` against "
                 f"{plain:,.0f} with `None` (medians); the median of the back-to-back pairs' ratios "
                 f"{speed['ratio']:.2f}x (target >= 0.4x: {_met(speed['target'])}).")
        if "ratio_baseline_control" in speed:
            text += (f" With `baseline_control=True` (the survey's env, which adds the scene depth's 24 rays a camera "
                     f"tick): {speed['ratio_baseline_control']:.2f}x of the same env without perception.")
    return text


def active_table(a: dict) -> str:
    """Choosing the baseline against fixing it, on the real SfM map (benchmarks/active_sensing.py)."""
    lines = ["| world | chooser | completeness: common cells | stereo-seen | seen | cells held | precision at 5 cm | "
             "median | points | mean baseline | crashed | predicted completeness (stereo-seen) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for f in a["flights"]:
        lines.append(f"| {f['world']} | {f['chooser']} | {f['completeness_common']:.3f} | "
                     f"{f['completeness_stereo_seen']:.2f} | {f['completeness_seen']:.2f} | {f['cells_held']:,} | "
                     f"{'n/a' if f['precision_5cm'] is None else format(f['precision_5cm'], '.2f')} | "
                     f"{cm(f['median'])} | {f['points']:,} | {f['baseline_mean']:.2f} m | "
                     f"{'yes' if f['crashed'] else 'no'} | "
                     f"{f['predicted']['completeness_stereo_seen']:.2f} |")
    verdict = "; ".join(f"world {w}: best fixed {v['best_fixed']}, " + ", ".join(
        f"{name} {c['gain_over_best_fixed']:+.1%}" for name, c in v["choosers"].items())
        for w, v in a["per_world"].items())
    met = ", ".join(f"{name}: {'met' if ok else 'not met'}" for name, ok in a["goal"]["met"].items())
    return "\n".join(lines) + (f"\n\nAgainst the best fixed baseline (common cells): {verdict}. "
                               f"Goal ({a['goal']['text']}): {met}.")


COLMAP_MAPS = (("online_every_voxel", "online SfM, every voxel"), ("online_confirmed", "online SfM, confirmed voxels"),
               ("colmap_incremental", "COLMAP incremental (aligned)"),
               ("colmap_triangulation", "COLMAP triangulation (true poses)"))


def colmap_table(c: dict) -> str:
    """The online map against COLMAP on the same images (benchmarks/colmap_compare.py)."""
    def frac(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.3f}"

    def cm2(x: float | None) -> str:  # the maps differ in the second decimal
        return "n/a" if x is None else f"{100 * x:.2f} cm"

    lines = ["| world | map | points | median | p90 | precision at 5 cm | at 10 cm | completeness (stereo-seen) | "
             "wall time |", "|---|---|---|---|---|---|---|---|---|"]
    for w in c["worlds"]:
        for key, label in COLMAP_MAPS:
            m = w["maps"][key]
            wall = f"{m['wall_s']:.0f} s" if "wall_s" in m else ""
            lines.append(f"| {w['world']} | {label} | {m['points']:,} | {cm2(m['median'])} | {cm(m['p90'])} | "
                         f"{frac(m['precision_5cm'])} | {frac(m['precision_10cm'])} | "
                         f"{frac(m['completeness_stereo_seen'])} | {wall} |")
    notes = "; ".join(f"world {w['world']}: {w['images']} images, COLMAP registered "
                      f"{w['maps']['colmap_incremental'].get('registered_images', 0)}, camera centres within "
                      f"{cm2(w['maps']['colmap_incremental'].get('centre_residual_median'))} (median) after alignment"
                      for w in c["worlds"])
    return "\n".join(lines) + (f"\n\n{c['duration_s']:g} s flights, COLMAP on {c['rate_hz']:g} images/s per camera "
                               f"from {c['start_s']:g} s on (pycolmap {c['pycolmap']}, CPU): {notes}. The online "
                               "pipeline's wall time is the whole flight: simulation, rendering and the pipeline.")


DISTURBANCE_CASES = (("still_air", "still air"), ("wind_3_turbulence_1", "3 m/s side wind + 1 m/s turbulence"),
                     ("follower_rotor_80", "one follower rotor at 80%"),
                     ("plan_delay_0.1_loss_0.2", "plan delayed 0.1 s, 20% lost"),
                     ("motor_lag_20ms", "20 ms motor lag (the offset-free NMPC told it; target: the wind's)"))
DISTURBANCE_CONTROLLERS = (("mpc", "offset-free NMPC (`MPCConfig.for_disturbances()`)"),
                           ("mpc_still_air", "default NMPC"),
                           ("reference", "reference controller + integral"))


def disturbance_table(d: dict) -> str:
    """The issue's disturbance targets on the paper's experiment (benchmarks/disturbance_targets.py)."""
    lines = ["| case | controller | crashes | formation reached | baseline RMSE median / max | "
             "largest attitude difference | target |", "|---|---|---|---|---|---|---|"]
    for case, label in DISTURBANCE_CASES:
        for controller, name in DISTURBANCE_CONTROLLERS:
            e = d["summary"].get(controller, {}).get(case)
            if e is None:
                continue
            rmse = "n/a" if e["baseline_rmse_median"] is None else \
                f"{1000 * e['baseline_rmse_median']:.1f} / {1000 * e['baseline_rmse_max']:.1f} mm"
            att = "n/a" if e["attitude_mad_max"] is None else f"{e['attitude_mad_max']:.4f} rad"
            target = "-" if "target" not in e else ("met" if e["target"]["met"] else "not met")
            n = e["flights"]
            lines.append(f"| {label} | {name} | {e['crashes']}/{n} | {e['formation_reached']}/{n} | {rmse} | {att} "
                         f"| {target} |")
    return "\n".join(lines) + (f"\n\n{len(d['seeds'])} seeds ({d['seeds'][0]}-{d['seeds'][-1]}) of the "
                               f"{d['duration_s']:g} s flight per row; {d['wall_s'] / 60:.0f} min on "
                               f"{d['machine'].get('cores', 2)} cores (2 processes)" + _reruns(d) + ".")


def _reruns(d: dict) -> str:
    runs = d.get("runs", [])
    if len(runs) < 2:
        return ""
    return "; " + ", then ".join(f"{' and '.join(r['cases'])} ({r['wall_s'] / 60:.0f} min)" for r in runs[1:]) + \
        " flown again alone (`--cases`)"


ROBUSTNESS_LABELS = {"mpc": "offset-free NMPC", "reference": "reference + integral",
                     "ppo_follower": "PPO follower (NMPC leader)"}


def robustness_table(d: dict) -> str:
    """Each disturbance on its own axis (benchmarks/robustness.py): per level and controller, the
    flights that held the formation and the median baseline RMSE; the map on the sensor axes."""
    s = d["summary"]
    controllers = [c for c in ROBUSTNESS_LABELS if any(c in a["controllers"] for a in s.values())]
    head = ("| axis | level | " + " | ".join(ROBUSTNESS_LABELS[c] for c in controllers)
            + " | map median: aligned / as built |")
    lines = [head, "|" + "---|" * (3 + len(controllers))]
    for axis, a in s.items():
        for i, level in enumerate(a["levels"]):
            cells = []
            for c in controllers:
                rows = [r for r in a["controllers"].get(c, []) if r["level"] == level]
                if not rows:
                    cells.append("-")
                    continue
                r = rows[0]
                rmse = "n/a" if r["baseline_rmse_median"] is None else f"{1000 * r['baseline_rmse_median']:.1f} mm"
                cells.append(f"{round(100 * r['formation_held'])}% held, {rmse}")
            mpc = [r for r in a["controllers"].get("mpc", []) if r["level"] == level]
            map_cell = "-"
            if mpc and "map_aligned_median" in mpc[0] and mpc[0]["map_aligned_median"] is not None:
                map_cell = f"{cm(mpc[0]['map_aligned_median'])} / {cm(mpc[0]['map_world_frame_median'])}"
            name = f"{axis.replace('_', ' ')} ({a['unit']})" if i == 0 else ""
            lines.append(f"| {name} | {level:g} | " + " | ".join(cells) + f" | {map_cell} |")
    return "\n".join(lines) + (f"\n\n`{d['scenario']}`, {d['duration_s']:g} s flights; {d['seeds']} seeds per level "
                               f"on the flight axes, {d['map_seeds']} on the sensor axes (the real SfM map, flown by "
                               f"the NMPC); {d['wall_s'] / 60:.0f} min on 2 cores (target: 20).")


def processing_table(p: dict) -> str:
    """The pipeline's stages against their budgets (benchmarks/processing_time.py)."""
    names = {"render": "rendering (both cameras)", "tracking": "tracking", "frame_total": "every frame (the two above)",
             "matching": "keyframe: matching", "two_view": "keyframe: two-view geometry",
             "block_matching": "keyframe: block matching", "adjustment": "keyframe: triangulation and adjustment",
             "map_merge": "keyframe: map merge", "keyframe_total": "every keyframe (the five above)"}
    lines = ["| stage | runs | median | p99 | budget |", "|---|---|---|---|---|"]
    for key, label in names.items():
        st = p["stages"].get(key)
        if st is None:
            continue
        budget = "-" if st["budget_ms"] is None else f"{st['budget_ms']:.0f} ms"
        lines.append(f"| {label} | {st['samples']} | {st['median_ms']:.1f} ms | {st['p99_ms']:.1f} ms | {budget} |")
    t = p["target"]
    return "\n".join(lines) + (f"\n\nThe {p['duration_s']:g} s flight took {p['flight_wall_s']:.1f} s; rendering its "
                               f"{p['frames']} frames alone {p['render_alone_s']:.1f} s: {p['ratio']:.2f}x (target "
                               f"{t['ratio']}x, {'met' if t['met'] else 'not met'}).")


def sensor_table(d: dict) -> str:
    """The map with exact and with the issue's sensors (benchmarks/sensor_targets.py)."""
    s = d["summary"]
    lines = ["| sensors | median, as built | precision at 5 cm, as built | median, aligned "
             "| precision at 5 cm, aligned |", "|---|---|---|---|---|"]
    for name, label in (("exact", "exact odometry, perfect frames"), ("typical", "`Sensors.typical()`"),
                        ("position_drift_only", "`Sensors.typical()` without its attitude drift and bias"),
                        ("attitude_drift_only", "`Sensors.typical()` without its position drift")):
        r = s.get(name)
        if r is None:
            continue
        lines.append(f"| {label} | {cm(r['world_frame_median'])} | {r['world_frame_precision_5cm']:.2f} | "
                     f"{cm(r['aligned_median'])} | {r['aligned_precision_5cm']:.2f} |")
    t = d["targets"]
    return "\n".join(lines) + (f"\n\nMedians over seeds {', '.join(str(x) for x in d['seeds'])}. The odometry had "
                               f"drifted {cm(s['typical']['position_drift_m'])} and "
                               f"{s['typical']['attitude_error_deg']:.2f} deg (the larger drone's, median) by the "
                               f"end; the baseline given to SfM as its scale was off by "
                               f"{100 * s['typical']['baseline_error_median']:.1f}% (median over the keyframes), "
                               f"which scales every depth by as much. "
                               f"Targets: aligned median <= 2 cm "
                               f"({'met' if t['aligned_median']['met'] else 'not met'}), precision at 5 cm >= 0.9 "
                               f"({'met' if t['aligned_precision_5cm']['met'] else 'not met'}).")


def rig_speed_table(d: dict) -> str:
    """The state-only speed of 2, 3 and 4 drones (``env_throughput.py --only-rigs``)."""
    lines = ["| drones | scenario | steps/s | drone-steps/s | per drone, against two drones |", "|---|---|---|---|---|"]
    for n, c in d["cases"].items():
        lines.append(f"| {n} | `{c['scenario']}` | {c['steps_per_s_median']:,.0f} | "
                     f"{c['drone_steps_per_s_median']:,.0f} | {c['per_drone_ratio_to_two']:.2f}x |")
    t = d["target"]
    return "\n".join(lines) + (f"\n\nMedians of {len(d['cases']['2']['runs'])} interleaved repeats of "
                               f"{d['cases']['2']['steps']:,} steps each (`perception=None`, random actions around "
                               f"hover, the compiled step kernel), on {d['machine']['cores']} cores. Target: per "
                               f"drone with 4 drones >= {t['target']}x two drones' "
                               f"({'met' if t['met'] else 'not met'}: {t['measured']:.2f}x).")


def rig_reconstruction_table(d: dict) -> str:
    """The line rig's SfM map against pairs (``rig_reconstruction.py``): the paper's world in full,
    the issue's goal on every world."""
    names = {"three_drones_0.6+1.4": "3 drones, 0.6 m + 1.4 m", "three_drones_pairs_only":
             "3 drones, the multi-view step off", "four_drones_0.6+0.8+1.0": "4 drones, 0.6 + 0.8 + 1.0 m",
             "pair_0.6": "2 drones, 0.6 m", "pair_1.0": "2 drones, 1 m", "pair_2.0": "2 drones, 2 m"}
    lines = ["| rig | voxels | median | precision at 5 cm | completeness | median of the points merged at 4-6 / 6-8 / "
             "8-10 m |", "|---|---|---|---|---|---|"]
    for key, r in d["worlds"]["paper"].items():
        bins = " / ".join("n/a" if b["median"] is None else f"{100 * b['median']:.2f}"
                          for b in r["merged_points_by_depth"].values())
        lines.append(f"| {names.get(key, key)} | {r['points']:,} | {100 * r['median']:.2f} cm | "
                     f"{r['precision_5cm']:.2f} | {r['completeness']:.2f} | {bins} cm |")
    lines += ["", f"Seed {d['seed']}, {d['duration_s']:g} s of the paper's path from formation, the reference "
              f"controllers, on {d['machine']['cores']} cores. The issue's goal on every world (the rig's median "
              "at 8-10 m at most half the best pair's, at equal or better completeness):", "",
              "| world | 3 drones at 8-10 m | the step off | best pair there | ratio | completeness, 3 drones / "
              "best pair | goal |", "|---|---|---|---|---|---|---|"]
    for world, results in d["worlds"].items():
        g = d["goal"][world]
        if g is None:
            lines.append(f"| {world} | n/a | | | | | not met |")
            continue
        far = {k: f"{100 * r['merged_points_by_depth']['8-10']['median']:.2f} cm" for k, r in results.items()
               if r["merged_points_by_depth"]["8-10"]["median"] is not None}
        lines.append(f"| {world} | {far['three_drones_0.6+1.4']} | {far.get('three_drones_pairs_only', 'n/a')} | "
                     f"{names[g['best_pair']]}: {far[g['best_pair']]} | {g['ratio_8_10m']:.2f}x | "
                     f"{results['three_drones_0.6+1.4']['completeness']:.2f} / "
                     f"{results[g['best_pair']]['completeness']:.2f} | {'met' if g['met'] else 'not met'} |")
    return "\n".join(lines)


def error_budget_table(d: dict) -> str:
    """What each known error source costs the map (``map_error_budget.py``), world by world."""
    names = {"default": "the default",
             "rendered_principal_point":
                 "the renderer's principal point (half a pixel from `CameraParams.intrinsics`')",
             "inverse_variance": "voxels fused by inverse variance (`map_fusion=\"inverse_variance\"`)",
             "both": "both",
             "trimmed_bias": "both, with the bias's motion measurements trimmed of outliers (`bias_trim=2.5`)",
             "odometry_position": "both, with the translation's direction from odometry's relative position "
                                  "(`relative_pose=\"odometry_position\"`)",
             "trimmed_bias_odometry_position": "both, the trimmed bias and odometry's translation direction",
             "odometry_pose": "both, with odometry's (here the true) relative pose (`relative_pose=\"odometry\"`)",
             "lone_edge": "both, the trimmed bias, odometry's translation direction, and block matching without "
                          "lone vertical edges (`lone_edge=0.95`)",
             "slanted": "that, and the block matches refined with a slope along the columns (`slanted=true`)",
             "near_features": "that, and the features mapped to 8 m only, as far as block matching reaches "
                              "(`max_depth=8`)",
             "odometry_pose_lone_edge": "both and the true relative pose, block matching without lone vertical edges",
             "odometry_pose_near_features": "both and the true relative pose, with the three changes above"}
    worlds = list(d["worlds"])
    lines = [f"| pipeline | median, worlds {' / '.join(worlds)} | precision at 5 cm | completeness |",
             "|---|---|---|---|"]
    for key, label in names.items():
        if not all(key in d["worlds"][w] for w in worlds):  # a row the results were measured without
            continue
        rows = [d["worlds"][w][key] for w in worlds]
        median = " / ".join(f"{100 * r['every_voxel']['median']:.2f}" for r in rows)
        precision = " / ".join(f"{r['every_voxel']['precision_5cm']:.3f}" for r in rows)
        complete = " / ".join(f"{r['completeness_stereo_seen']:.2f}" for r in rows)
        lines.append(f"| {label} | {median} cm | {precision} | {complete} |")
    bias, noise = d["odometry"]["follower_attitude_bias_deg"], d["odometry"]["follower_attitude_noise_deg"]
    odometry = ("exact odometry" if not (bias or noise) else
                f"the follower's odometry biased by {bias:g} degrees ({noise:g} per frame)")
    lines += ["", f"One recording per world ({d['duration_s']:g} s of the paper's flight, the reference "
              f"controllers), {odometry}, one core of the {d['machine']['cores']}; median over every voxel."]
    return "\n".join(lines)


def fill(text: str, tag: str, body: str) -> str:
    pattern = re.compile(rf"(<!-- {tag} -->\n).*?(<!-- /{tag} -->)", re.S)
    if not pattern.search(text):
        raise SystemExit(f"README.md has no <!-- {tag} --> block")
    return pattern.sub(lambda m: m.group(1) + body + "\n" + m.group(2), text)


def main() -> None:
    d = json.loads((ROOT / "benchmarks/results/reconstruction.json").read_text())
    readme = ROOT / "README.md"
    text = fill(readme.read_text(), "sfm-table", sfm_table(d))
    text = fill(text, "sfm-study", sfm_study(d))
    text = fill(text, "env-table", env_table(json.loads((ROOT / "benchmarks/results/env_throughput.json").read_text())))
    text = fill(text, "mpc-table", mpc_table(json.loads((ROOT / "benchmarks/results/mpc_solve.json").read_text())))
    speed = ROOT / "benchmarks/results/env_throughput_predicted.json"
    text = fill(text, "predicted-table", predicted_table(json.loads((ROOT / "benchmarks/results/predicted_map.json")
                                                                   .read_text()),
                                                        json.loads(speed.read_text()) if speed.exists() else None))
    active = ROOT / "benchmarks/results/active_sensing.json"
    if active.exists():
        text = fill(text, "active-table", active_table(json.loads(active.read_text())))
    colmap = ROOT / "benchmarks/results/colmap_compare.json"
    if colmap.exists():
        text = fill(text, "colmap-table", colmap_table(json.loads(colmap.read_text())))
    for tag, name, fn in (("robustness-table", "robustness.json", robustness_table),
                          ("processing-table", "processing_time.json", processing_table),
                          ("sensor-table", "sensor_targets.json", sensor_table)):
        path = ROOT / "benchmarks/results" / name
        if path.exists():
            text = fill(text, tag, fn(json.loads(path.read_text())))
    budget = ROOT / "benchmarks/results/map_error_budget.json"
    if budget.exists():
        text = fill(text, "error-budget", error_budget_table(json.loads(budget.read_text())))
    rig_maps = ROOT / "benchmarks/results/rig_reconstruction.json"
    if rig_maps.exists():
        text = fill(text, "rig-reconstruction", rig_reconstruction_table(json.loads(rig_maps.read_text())))
    rigs = ROOT / "benchmarks/results/env_throughput_rigs.json"
    if rigs.exists():
        text = fill(text, "rig-speed", rig_speed_table(json.loads(rigs.read_text())))
    disturbances = ROOT / "benchmarks/results/disturbance_targets.json"
    if disturbances.exists():
        text = fill(text, "disturbance-table", disturbance_table(json.loads(disturbances.read_text())))
    for tag, md in (("rl-benchmark", "baselines/results/benchmark.md"),
                    ("scaling-table", "benchmarks/results/scaling.md")):
        if (ROOT / md).exists():  # tables the benchmark wrote itself
            text = fill(text, tag, (ROOT / md).read_text().rstrip("\n"))
    atomic_write_text(readme, text)
    print("updated", readme)


if __name__ == "__main__":
    main()
