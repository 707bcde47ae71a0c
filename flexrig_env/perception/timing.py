"""Where the perception's time goes, stage by stage: whether the pipeline would keep up on-line.

:class:`StageTimes` collects the seconds of each stage of each frame (``with times.stage("tracking"):``)
and summarises them per stage: the median and the 99th percentile against the budget the stage
runs under: the camera period for what every frame does (rendering, tracking), the interval
between keyframes for what a keyframe does (matching, two-view geometry, block matching, bundle
adjustment, the map merge), which a real rig would run beside the tracking.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import numpy as np

FRAME_STAGES = ("render", "tracking")
KEYFRAME_STAGES = ("matching", "two_view", "block_matching", "adjustment", "map_merge")


class StageTimes:
    """Seconds per stage, one sample per frame (or keyframe) that ran the stage."""

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = {}
        self._frame: dict[str, float] = {}
        self.keyframe_frames: list[int] = []  # the frame number of each keyframe

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - start)

    def add(self, name: str, seconds: float) -> None:
        """``seconds`` more of ``name`` in the frame under way."""
        self._frame[name] = self._frame.get(name, 0.0) + seconds

    def end_frame(self, keyframe: int | None = None) -> None:
        """Close the frame; ``keyframe``: its frame number when it made a keyframe."""
        for name, seconds in self._frame.items():
            self.samples.setdefault(name, []).append(seconds)
        work = [s for name, s in self._frame.items() if name in KEYFRAME_STAGES]
        if work:
            self.samples.setdefault("keyframe_total", []).append(sum(work))
        per_frame = [s for name, s in self._frame.items() if name in FRAME_STAGES]
        if per_frame:
            self.samples.setdefault("frame_total", []).append(sum(per_frame))
        if keyframe is not None:
            self.keyframe_frames.append(int(keyframe))
        self._frame = {}

    def summary(self, camera_period: float) -> dict:
        """Per stage: samples, median and p99 (ms), and the budget (ms) they are held to: the
        camera period for the frame stages, the median keyframe interval for the keyframe stages."""
        gaps = np.diff(self.keyframe_frames) * camera_period
        interval = float(np.median(gaps)) if len(gaps) else None
        out: dict = {"camera_period_ms": 1000 * camera_period,
                     "keyframe_interval_ms": None if interval is None else 1000 * interval, "stages": {}}
        for name, values in self.samples.items():
            v = np.asarray(values)
            frame = name in FRAME_STAGES or name == "frame_total"
            budget = 1000 * camera_period if frame else (None if interval is None else 1000 * interval)
            p99 = float(np.percentile(v, 99)) * 1000
            out["stages"][name] = {"samples": len(v), "median_ms": float(np.median(v)) * 1000, "p99_ms": p99,
                                   "budget_ms": budget, "within_budget": None if budget is None else p99 <= budget}
        return out
