"""Deployment tests: the container image under a real Docker engine, Debian's Prometheus against a real server.

They need tools outside the Python environment (a running dockerd; prometheus and promtool). Without them the
tests skip, unless ``ATLASVLA_DEPLOY_TESTS=1`` (set by ``.ci/run``), in which case a missing tool is a failure:
CI never skips them silently.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path
from typing import Callable, Iterator, Optional

import pytest

from tests.tooling import ServeProcess, missing

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"


def wait_for(predicate: Callable[[], bool], timeout: float, what: str, interval: float = 0.2) -> float:
    """Poll ``predicate`` until true; returns the seconds it took, fails the test after ``timeout``."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)
    return time.monotonic() - t0


def health_status(target: str, timeout: float = 2.0) -> Optional[str]:
    """grpc.health.v1 status name of the whole server at ``target``; None when it does not answer."""
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(target) as channel:
        try:
            resp = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=timeout)
        except grpc.RpcError:
            return None
    return str(health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status))


@pytest.fixture(scope="session")
def docker() -> str:
    """The docker CLI, talking to a running engine."""
    exe = shutil.which("docker")
    if exe is None:
        missing("no docker CLI on PATH")
    assert exe is not None
    probe = subprocess.run([exe, "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True)
    if probe.returncode != 0:
        missing(f"no Docker engine answers: {probe.stderr.strip()}")
    return exe


@pytest.fixture(scope="session")
def prometheus_tools() -> tuple[str, str]:
    """Paths of the prometheus and promtool binaries."""
    prometheus, promtool = shutil.which("prometheus"), shutil.which("promtool")
    if prometheus is None or promtool is None:
        missing("prometheus / promtool not installed (Debian: apt-get install prometheus)")
    assert prometheus is not None and promtool is not None
    return prometheus, promtool


@pytest.fixture
def serve_process() -> Iterator[Callable[..., ServeProcess]]:
    """Factory: ``serve_process(*flags)`` -> a ready ``atlasvla serve`` subprocess, stopped at teardown."""
    started: list[ServeProcess] = []

    def factory(*args: str) -> ServeProcess:
        srv = ServeProcess("--metrics-port", "0", *args)
        started.append(srv)
        srv.wait_ready(metrics=True)
        return srv

    yield factory
    for srv in started:
        srv.stop()


def run_episode(
    target: str, steps: int, seed: int = 0, on_step: Optional[Callable[[int], None]] = None, end: bool = True
) -> int:
    """One synthetic episode through ``atlasvla_client.PolicyClient``: start, ``steps`` steps, end (unless
    ``end=False``). ``on_step(t)`` runs after each served step. Returns the steps served; every step must return a
    non-empty action chunk."""
    import numpy as np

    from atlasvla_client import PolicyClient
    from atlasvla_client.cli import SMOKE_HAND_TO_CAMERA, SMOKE_INTRINSICS, synthetic_ee_pose

    rng = np.random.default_rng(seed)
    done = 0
    with PolicyClient(target) as client:
        ep = client.start_episode("put the red cube in the tray", SMOKE_INTRINSICS, SMOKE_HAND_TO_CAMERA, seed=seed)
        for t in range(steps):
            rgb = rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
            res = client.step(ep.episode_id, t, rgb, ee_pose=synthetic_ee_pose(t), gripper=0.0)
            assert res.actions.ndim == 2 and res.actions.shape[0] > 0, f"step {t}: empty action chunk"
            done += 1
            if on_step is not None:
                on_step(t)
        if end:
            client.end_episode(ep.episode_id)
    return done
