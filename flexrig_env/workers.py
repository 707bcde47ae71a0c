"""Thread settings of a process that flies flights beside others, one per core (a benchmark's
process pool, or a training run beside another)."""

from __future__ import annotations

import os


def pool_worker_setup(workers: int) -> None:
    """A pool worker's threads: torch's inference on one thread (one observation at a time: a second
    thread only contends, and 2 threads in each of 2 workers made the PPO follower's flight 5x
    slower, 18 s against 3.3 s, with the same actions); with a worker per core, llvmpipe renders on
    one thread too (the same pixels; the cores are the workers'). Call it before the first render."""
    if workers > 1:
        os.environ["LP_NUM_THREADS"] = "1"
    try:
        import torch
    except ImportError:  # the [rl] extra absent: no learned policy to fly
        return
    torch.set_num_threads(1)
