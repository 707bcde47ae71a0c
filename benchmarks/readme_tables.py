"""Write the README's benchmark tables from the JSON the benchmarks wrote (so that every figure in
the README comes from a rerunnable command): ``python benchmarks/readme_tables.py``.

Fills the blocks between ``<!-- sfm-table -->`` / ``<!-- /sfm-table -->`` and
``<!-- sfm-study -->`` / ``<!-- /sfm-study -->`` from ``benchmarks/results/reconstruction.json``.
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
    cols = [("default", "default (fused rotation, no ICP)"), ("paper", "paper's Algorithms 1-2 (images, ICP)")]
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
        row("completeness: seen 25 cm cells holding a point within 5 cm",
            lambda f: f"{f['completeness_of_seen_cells']:.2f} of {f['cells_seen']:,}",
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
    return "\n".join(lines) + f"\n\nThe other two configurations: {others}."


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
    atomic_write_text(readme, text)
    print("updated", readme)


if __name__ == "__main__":
    main()
