import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from hypothesis import HealthCheck, settings

import flexrig_env

# Hypothesis profiles (tests/test_properties.py): "ci", the default, keeps the property file to a
# few seconds; "large" is what benchmarks/fuzz.py runs. HYPOTHESIS_PROFILE=large (or pytest's
# --hypothesis-profile=large) picks the large one. No deadline: a step that builds or compiles
# something the first time is slow once (PITFALLS: Hypothesis with a simulator).
_PROFILE = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
            "print_blob": True}
settings.register_profile("ci", max_examples=20, **_PROFILE)
settings.register_profile("large", max_examples=500, **_PROFILE)


def pytest_configure(config):
    if not config.getoption("hypothesis_profile", None):  # pytest's --hypothesis-profile wins
        settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))  # imported outside pytest: benchmarks/fuzz.py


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
