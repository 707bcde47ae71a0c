"""flexrig_env.workers.map_tasks: a benchmark's grid as Ray tasks, or in turn without Ray."""

from __future__ import annotations

import os
import sys

import pytest

from flexrig_env.workers import map_tasks, ray_env_vars


def _square(x: int) -> int:
    return x * x


def test_one_worker_runs_the_jobs_here_in_order():
    seen = []
    assert list(map_tasks(lambda x: seen.append(x) or -x, [3, 1, 2], workers=1)) == [-3, -1, -2]
    assert seen == [3, 1, 2]
    with pytest.raises(ValueError, match="workers = 0"):
        list(map_tasks(_square, [1], workers=0))


def test_paths_go_in_front_of_the_workers_pythonpath(monkeypatch):
    monkeypatch.setenv("PYTHONPATH", "/existing")
    assert ray_env_vars(["/a", "/b"])["PYTHONPATH"].split(":") == ["/a", "/b", "/existing"]
    monkeypatch.delenv("PYTHONPATH")
    assert "PYTHONPATH" not in ray_env_vars()


@pytest.mark.slow
def test_ray_tasks_give_the_results_in_job_order_and_import_the_scripts_modules(tmp_path, monkeypatch):
    pytest.importorskip("ray", reason="Ray is the optional [ray] extra (CI installs it)")
    (tmp_path / "sibling_module.py").write_text("def cube(x):\n    return x ** 3\n\n"
                                                "def fail(x):\n    raise RuntimeError(f'job {x} fails')\n\n"
                                                "def threads(x):\n    import os\n\n"
                                                "    return os.environ.get('LP_NUM_THREADS')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)  # the workers inherit this process's variables
    import sibling_module  # importable here; the workers find it only through paths=

    before = {key: os.environ.get(key) for key in ray_env_vars([tmp_path])}
    assert "PYTHONPATH" in before
    assert list(map_tasks(sibling_module.cube, range(6), workers=2, paths=[tmp_path])) == [0, 1, 8, 27, 64, 125]
    # the workers' variables were this process's only while the local Ray started (they inherit them)
    assert {key: os.environ.get(key) for key in before} == before
    # a worker per core renders on one thread (pool_worker_setup ran in the worker, not here)
    assert list(map_tasks(sibling_module.threads, [0, 1], workers=2, paths=[tmp_path])) == ["1", "1"]
    with pytest.raises(RuntimeError, match="job 1 fails"):
        list(map_tasks(sibling_module.fail, [1], workers=2, retries=0, paths=[tmp_path]))
    sys.modules.pop("sibling_module", None)


def test_a_pool_workers_torch_runs_on_one_thread_imported_before_or_after_the_setup():
    pytest.importorskip("torch", reason="torch is the optional [rl] extra (CI installs it)")
    import subprocess

    probe = ("import os, sys\nfrom flexrig_env.workers import pool_worker_setup\n{before}pool_worker_setup(2)\n"
             "imported = 'torch' in sys.modules\nimport torch\n"
             "print(torch.get_num_threads(), os.environ.get('LP_NUM_THREADS'), imported)")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "LP_NUM_THREADS")}
    for before, imported in (("", "False"), ("import torch\n", "True")):  # the setup imports no torch
        out = subprocess.run([sys.executable, "-c", probe.format(before=before)], env=env, capture_output=True,
                             text=True, check=True).stdout.split()
        assert out == ["1", "1", imported], (before, out)
