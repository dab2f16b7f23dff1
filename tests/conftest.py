"""Fixtures shared by several test modules."""
import os

import pytest

# Before any test module imports mujoco: MuJoCo picks its GL backend when it loads, and a test
# may load it before vfmpc.sim (which sets the same default).
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="module")
def env():
    """A 64×64 PushEnv, one per test module (modules needing another env define their own)."""
    from vfmpc.sim import PushEnv

    env = PushEnv(image_size=64)
    yield env
    env.close()


# load_predictor's backend "auto" compiles the model on first use (minutes, once per machine
# and checkpoint); the tests of the backends name theirs, everything else runs eager.
os.environ.setdefault("VFMPC_BACKEND", "eager")
