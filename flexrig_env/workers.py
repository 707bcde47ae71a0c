"""Flights beside others, one per core: the thread settings of such a process, and Ray tasks for a benchmark's grid.

``flexrig sweep`` and the project's multi-episode benchmarks run their flights as Ray tasks of one
CPU (locally on all cores, or on a running cluster by address), or one after another in the calling
process; nothing here schedules on its own. :func:`map_tasks` is the benchmarks' form (a function
over a list of jobs, results in job order), :func:`ray_env_vars` what every Ray worker is given.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any


def pool_worker_setup(workers: int) -> None:
    """A pool worker's threads: torch's inference on one thread (one observation at a time: a second
    thread only contends, and 2 threads in each of 2 workers made the PPO follower's flight 5x
    slower, 18 s against 3.3 s, with the same actions); with a worker per core, llvmpipe renders on
    one thread too (the same pixels; the cores are the workers'). Call it before the first render.
    torch is not imported for it (a slow import, in every worker, where most flights fly no learned
    policy): imported later, it takes its thread count from ``OMP_NUM_THREADS``."""
    if workers > 1:
        os.environ["LP_NUM_THREADS"] = "1"
    torch = sys.modules.get("torch")
    if torch is None:
        os.environ["OMP_NUM_THREADS"] = "1"
    else:
        torch.set_num_threads(1)


def ray_env_vars(paths: Sequence[str] = ()) -> dict[str, str]:
    """The variables a Ray worker needs from this process (workers do not inherit what was set after
    Ray's start): the renderer, the step kernel's cache and compiler (:mod:`flexrig_env.native`),
    and ``paths`` in front of ``PYTHONPATH`` (a script's sibling modules, e.g. ``benchmarks/``)."""
    out = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    for key in ("FLEXRIG_CACHE", "CC"):
        if key in os.environ:
            out[key] = os.environ[key]
    if paths:
        out["PYTHONPATH"] = os.pathsep.join([*map(str, paths), *filter(None, [os.environ.get("PYTHONPATH")])])
    return out


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """``values`` set in this process's environment for the block, then put back as they were."""
    before = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in before.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def start_ray(workers: int | None, address: str | None, paths: Sequence[str] = ()) -> None:
    """Ray for a sweep or a benchmark: a local one of ``workers`` CPUs, or the cluster at ``address``."""
    import ray

    variables, options = ray_env_vars(paths), dict(include_dashboard=False, log_to_driver=False,
                                                   configure_logging=False)
    if address:  # the cluster's workers were started elsewhere, by `ray start`: the variables go with the tasks
        ray.init(address=address, runtime_env={"env_vars": variables}, **options)
        return
    # A local Ray's raylet and the workers it starts at once inherit this process's environment,
    # so the variables are set there for the start: a runtime_env would leave those workers idle
    # and start workers of its own for the first tasks (seconds more per sweep on 2 cores).
    # "local": a Ray of its own even where `ray start` left a cluster running (Ray would join that one).
    with _environment(variables):
        ray.init(address="local", num_cpus=workers, **options)


def _set_up_and_call(fn: Callable[..., Any], workers: int, *args: Any) -> Any:
    pool_worker_setup(workers)
    return fn(*args)


def remote_task(fn: Callable[..., Any], workers: int, address: str | None, retries: int) -> Callable[..., Any]:
    """``fn`` as a Ray task of one CPU (retried ``retries`` times on an exception or a lost worker)
    whose worker first sets its threads for a core of its own (:func:`pool_worker_setup`): call
    the result with ``fn``'s arguments to submit it, and ``ray.get`` its answer. Ray must be started."""
    import ray

    task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=True)(_set_up_and_call)
    # on a cluster (or all of a machine's cores) too, a task per CPU: one thread each
    per_core = workers if address is None and workers else 2
    return lambda *args: task.remote(fn, per_core, *args)


def map_tasks(fn: Callable[[Any], Any], jobs: Iterable[Any], workers: int = 1, address: str | None = None,
              retries: int = 1, paths: Sequence[str] = ()) -> Iterator[Any]:
    """``fn(job)`` for every job, yielded in the jobs' order: in this process when ``workers == 1``
    and no ``address`` is given (no Ray needed), else each job a Ray task of one CPU (retried
    ``retries`` times on an exception or a lost worker), on a local Ray of ``workers`` CPUs or on
    the cluster at ``address``. ``fn`` must be importable or picklable by value in the workers;
    ``paths`` are put on their ``PYTHONPATH`` (a script's own directory, for its sibling modules).
    A job that fails on every attempt raises here, as it would in the loop."""
    jobs = list(jobs)
    if workers < 1:
        raise ValueError(f"workers = {workers!r}: expected an integer >= 1")
    if workers == 1 and address is None:
        pool_worker_setup(1)
        yield from map(fn, jobs)
        return
    try:
        import ray
    except ImportError:
        raise ValueError("more than one worker, or a cluster address, needs Ray: pip install 'flexrig-env[ray]' "
                         "(or one worker, to fly the jobs one at a time here)") from None
    start_ray(workers, address, paths)
    try:
        submit = remote_task(fn, workers, address, retries)
        refs = [submit(job) for job in jobs]
        for ref in refs:
            yield ray.get(ref)
    finally:
        ray.shutdown()

