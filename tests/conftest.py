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


OPENVLA_SIZES = dict(dino_blocks=2, siglip_blocks=2, llm_layers=1, vocab=32064)  # full width, reduced depth
OPENVLA_SHARD_BYTES = 300e6  # > the largest tensor (the 263 MB embedding), < the folder: 5 shards


def _run_folder(factory: pytest.TempPathFactory):
    """A folder every process of this pytest run shares: a pytest-xdist worker's basetemp is a child of the
    controller's, a plain run's is its own."""
    base = factory.getbasetemp()
    return (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "shared"


@pytest.fixture(scope="session")
def openvla_release(fixture_writer, tmp_path_factory):
    """(folder, the writer's summary): one reduced OpenVLA-7B release (`OPENVLA_SIZES`, seed 0, ~1.2 GB of bfloat16
    in 5 shards) for the whole run, written by the first process that asks (the others wait on its lock) and removed
    when the run ends (`pytest_sessionfinish`). Read-only: a test that moves or edits it takes `linked_copy` of it."""
    import fcntl
    import json
    import shutil

    shared = _run_folder(tmp_path_factory)
    shared.mkdir(exist_ok=True)
    folder, summary = shared / "openvla-7b", shared / "openvla-7b.json"
    with open(shared / "openvla-7b.lock", "a") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
        if not summary.exists():
            partial = shared / "openvla-7b.partial"
            shutil.rmtree(partial, ignore_errors=True)  # a process killed mid-write left it
            kwargs = dict(seed=0, max_shard_bytes=OPENVLA_SHARD_BYTES, log=None, **OPENVLA_SIZES)
            written = fixture_writer.write_openvla_folder(partial, **kwargs)
            partial.rename(folder)
            summary.write_text(json.dumps(dict(written, folder=str(folder))))
    return folder, json.loads(summary.read_text())


def pytest_sessionfinish(session):
    """The run's shared folder goes when the run ends: in a plain run here, under pytest-xdist in the controller
    (after every worker), not in a worker."""
    import shutil

    if os.environ.get("PYTEST_XDIST_WORKER"):
        return
    factory = getattr(session.config, "_tmp_path_factory", None)  # pytest's own, as pytest-xdist reads it
    if factory is not None:
        shutil.rmtree(_run_folder(factory), ignore_errors=True)
