"""Fixtures for the simulator tests (real pybullet, no mocks)."""
from __future__ import annotations

import pytest

pytest.importorskip("pybullet")


@pytest.fixture
def make_env():
    """Factory: ``make_env(task, **kwargs)`` -> PandaTabletopEnv, closed at teardown."""
    from atlasvla_client.sim.env import PandaTabletopEnv

    envs = []

    def factory(task="pick-place", **kwargs):
        env = PandaTabletopEnv(task, **kwargs)
        envs.append(env)
        return env

    yield factory
    for env in envs:
        env.close()
