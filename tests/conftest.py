"""Fixtures shared by several test modules."""
import pytest


@pytest.fixture(scope="module")
def env():
    """A 64×64 PushEnv, one per test module (modules needing another env define their own)."""
    from vfmpc.sim import PushEnv

    env = PushEnv(image_size=64)
    yield env
    env.close()
