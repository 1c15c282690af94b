"""Suite-wide settings. Torch runs single-threaded in tests: on this 2-core machine several processes
(test servers, simulators) share the cores, and oversubscribed OpenMP threads slow torch down by
orders of magnitude. Benchmarks set their own thread counts."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")


def pytest_configure(config):
    try:
        import torch
    except ImportError:  # the client-only environment has no torch
        return
    torch.set_num_threads(1)


import pytest  # noqa: E402


def pytest_collection_modifyitems(session, config, items):
    """Files holding a `slow` test run first, the longest first (`pytest.mark.slow(seconds=N)`: the file's
    measured time on this machine; a bare `slow` counts as 0), each file's tests in their own order: `make test`
    spreads the suite over processes a file at a time, so the long files start at once instead of finishing the
    run alone (longest-first is what keeps two workers' totals even)."""
    seconds: dict = {}
    for item in items:
        for mark in item.iter_markers("slow"):
            seconds[item.path] = max(seconds.get(item.path, 0.0), float(mark.kwargs.get("seconds", 0.0)))
    # stable: the files stay whole and in order among equals
    items.sort(key=lambda item: (item.path not in seconds, -seconds.get(item.path, 0.0)))


@pytest.fixture
def make_env():
    """Factory: ``make_env(task, **kwargs)`` -> PandaTabletopEnv (real pybullet), closed at teardown."""
    pytest.importorskip("pybullet")
    from atlasvla_client.envs.pybullet.env import PandaTabletopEnv

    envs = []

    def factory(task="pick-place", **kwargs):
        env = PandaTabletopEnv(task, **kwargs)
        envs.append(env)
        return env

    yield factory
    for env in envs:
        env.close()


@pytest.fixture(scope="session")
def fixture_writer():
    """benchmarks/openvla_fixture.py as a module: the random-weight OpenVLA-7B folder writer (release layout)."""
    from tests.tooling import openvla_fixture_writer

    return openvla_fixture_writer()
