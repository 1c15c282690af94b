"""Fixtures for the service tests: the real tiny policy, real servers on loopback port 0."""

from __future__ import annotations

import pytest

from .server_helpers import make_settings


@pytest.fixture(scope="session")
def policy():
    from atlasvla.model.policy import AtlasPolicy

    return AtlasPolicy.from_preset("tiny", seed=0)


@pytest.fixture
def make_server(policy):
    """Factory: ``make_server(**settings_overrides)`` -> a started BackgroundServer (stopped at teardown)."""
    from atlasvla.server.background import BackgroundServer

    started = []

    def factory(**overrides):
        srv = BackgroundServer(make_settings(**overrides), policy=policy).start()
        started.append(srv)
        return srv

    yield factory
    for srv in started:
        srv.stop()


@pytest.fixture(scope="module")
def server(policy):
    """A shared server: batching on, metrics on a free port."""
    from atlasvla.server.background import BackgroundServer

    srv = BackgroundServer(make_settings(metrics_port=0, max_batch=8, max_batch_wait_ms=20.0), policy=policy).start()
    yield srv
    srv.stop()
