"""Join the SB3 progress logs of training stages that start from one another into one learning
curve, the steps counted across the stages (a ``stage`` column says which):

    python baselines/join_progress.py OUT.csv runs/train/<stage1>/progress.csv runs/train/<stage2>/progress.csv ...

The shipped take-off follower's curve joins its five stages, the robust one's stages 1-3 and its own
(``baselines/checkpoints/README.md``).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from flexrig_env.runs import atomic_write_text

STEPS = "time/total_timesteps"


def join(paths: list[Path]) -> tuple[list[dict], int]:
    """The rows of every log in order, each with its ``stage`` (1, 2, ...) and its steps offset by
    the stages before; and the steps of all."""
    rows, offset = [], 0
    for stage, path in enumerate(paths, 1):
        with open(path, newline="") as fh:
            logged = list(csv.DictReader(fh))
        if not logged or STEPS not in logged[0]:
            raise ValueError(f"{path}: not an SB3 progress log (no {STEPS!r} column)")
        for row in logged:
            rows.append({**row, "stage": str(stage), STEPS: str(int(float(row[STEPS])) + offset)})
        offset += max(int(float(row[STEPS])) for row in logged)
    return rows, offset


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("logs", type=Path, nargs="+")
    args = parser.parse_args(argv)
    missing = [str(p) for p in args.logs if not p.is_file()]
    if missing:
        parser.error(f"no such progress log: {', '.join(missing)}")
    try:
        rows, steps = join(args.logs)
    except ValueError as err:
        parser.error(str(err))
    fields = ["stage"] + sorted({k for row in rows for k in row if k != "stage"})
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(args.out, text.getvalue())
    print(f"{len(rows)} rows of {len(args.logs)} stages, {steps} steps: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
