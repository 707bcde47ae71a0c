import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

import flexrig_env


@pytest.fixture
def env():
    e = flexrig_env.parallel_env()
    yield e
    e.close()
