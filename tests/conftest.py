import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

import flexrig_env


@pytest.fixture
def env():
    e = flexrig_env.parallel_env()
    yield e
    e.close()


@pytest.fixture(params=["c", "python"])
def env_each_kernel(request):
    """The default env once with the compiled step kernel and once with the pure-Python step."""
    e = flexrig_env.parallel_env(step_kernel=request.param)
    yield e
    e.close()
