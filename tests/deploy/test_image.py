"""The server image as its users run it: built from the Dockerfile on a locally made base image, started with
``--read-only`` on the host network, probed, used by the host's client, scraped and stopped with SIGTERM."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
import urllib.request
import uuid
from typing import Iterator

import pytest

from tests.tooling import free_port, missing

from .conftest import ROOT, health_status, run_episode, wait_for

pytestmark = [pytest.mark.slow(seconds=145), pytest.mark.timeout(1200)]

TAG = "atlasvla-server:test"
LOCAL_BASE = "atlasvla-base:bookworm-py311"
DRAIN_DELAY_S = 2.0  # the image's ATLASVLA_DRAIN_DELAY_S
DRAIN_GRACE_S = 5.0  # the image's ATLASVLA_DRAIN_GRACE_S
STOP_TIMEOUT_S = 30  # docker stop -t: SIGKILL after this


def _docker(docker: str, *args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([docker, *args], capture_output=True, text=True, check=check, timeout=timeout)


@pytest.fixture(scope="module")
def image(docker: str) -> str:
    """The image built by scripts/build_image.py (wheels on a loopback index) on $ATLASVLA_BASE_IMAGE, default the
    local base image of scripts/local_base_image.sh (made here if missing: needs root and debootstrap)."""
    base = os.environ.get("ATLASVLA_BASE_IMAGE", LOCAL_BASE)
    present = _docker(docker, "image", "inspect", base, check=False).returncode == 0
    if not present and base == LOCAL_BASE and (os.geteuid() != 0 or shutil.which("debootstrap") is None):
        missing(f"no base image {base}, and making it needs root and debootstrap (or set ATLASVLA_BASE_IMAGE)")
    if not present and base == LOCAL_BASE:
        subprocess.run([str(ROOT / "scripts" / "local_base_image.sh"), base], check=True, timeout=900)
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "build_image.py"), "--tag", TAG, "--base-image", base],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=1100,
    )
    if done.returncode != 0:
        pytest.fail(f"image build failed ({done.returncode}):\n{done.stdout[-6000:]}")
    size = int(_docker(docker, "image", "inspect", "-f", "{{.Size}}", TAG).stdout.strip())
    print(f"\n[deploy] {TAG}: built in {time.monotonic() - t0:.0f} s, {size / 1e6:.0f} MB")
    return TAG


class Container:
    def __init__(self, docker: str, name: str, port: int, metrics_port: int) -> None:
        self.docker, self.name, self.port, self.metrics_port = docker, name, port, metrics_port
        self.target = f"127.0.0.1:{port}"
        self.serving_after_s = 0.0

    def inspect(self, fmt: str) -> str:
        return _docker(self.docker, "inspect", "-f", fmt, self.name).stdout.strip()

    def running(self) -> bool:
        return self.inspect("{{.State.Running}}") == "true"

    def exec(self, *cmd: str) -> subprocess.CompletedProcess[str]:
        return _docker(self.docker, "exec", self.name, *cmd, check=False)

    def logs(self) -> str:
        out = _docker(self.docker, "logs", self.name, check=False)
        return out.stdout + out.stderr


@pytest.fixture(scope="module")
def container(docker: str, image: str) -> Iterator[Container]:
    """The image running with no arguments (the bundled checkpoint), read-only root, /tmp a tmpfs."""
    port, metrics_port = free_port(), free_port()
    c = Container(docker, f"atlasvla-test-{uuid.uuid4().hex[:8]}", port, metrics_port)
    t0 = time.monotonic()
    _docker(
        docker, "run", "--detach", "--name", c.name, "--network", "host", "--read-only", "--tmpfs", "/tmp",
        "-e", "ATLASVLA_HOST=127.0.0.1", "-e", f"ATLASVLA_PORT={port}", "-e", f"ATLASVLA_METRICS_PORT={metrics_port}",
        "--health-interval", "2s", image,
    )  # fmt: skip
    try:
        wait_for(lambda: health_status(c.target) == "SERVING" or not c.running(), 180, "SERVING")
        assert c.running(), f"the container exited:\n{c.logs()}"
        c.serving_after_s = time.monotonic() - t0
        print(f"\n[deploy] container SERVING {c.serving_after_s:.1f} s after it was started (host network)")
        yield c
    finally:
        _docker(docker, "rm", "--force", c.name, check=False)


def test_serves_and_reports_healthy(container: Container) -> None:
    assert health_status(container.target) == "SERVING"
    wait_for(lambda: container.inspect("{{.State.Health.Status}}") == "healthy", 60, "docker health 'healthy'")


def test_runs_as_non_root_without_training_extras(container: Container) -> None:
    uid = container.exec("id", "-u")
    assert uid.returncode == 0 and uid.stdout.strip() not in ("", "0"), uid
    assert container.inspect("{{.Config.User}}").split(":")[0] not in ("", "0", "root")
    extras = "import importlib.util as u; print([m for m in ('h5py', 'tqdm', 'matplotlib') if u.find_spec(m)])"
    probe = container.exec("python", "-c", extras)
    assert probe.returncode == 0 and probe.stdout.strip() == "[]", probe
    written = container.exec("touch", "/opt/atlasvla/probe")
    assert written.returncode != 0 and "Read-only file system" in written.stderr, written


def test_the_build_stage_keeps_a_tag_and_was_built_without_virtual_environments_or_staged_weights(
    docker: str, image: str
) -> None:
    """A tagged build stage keeps torch's and the dependencies' layers through `docker image prune` (the next
    build's cache); .dockerignore keeps the venvs (GBs) and the staged LIBERO run's weights out of the context."""
    stage = f"{image}-build"
    assert _docker(docker, "image", "inspect", stage, check=False).returncode == 0, f"no build stage tag {stage}"
    listing = _docker(
        docker, "run", "--rm", "--network", "host", "--entrypoint", "ls", stage, "-a", "/src", "/src/training/recipes"
    )
    names = set(listing.stdout.split())
    assert {"model", "server", "client", "training", "libero-object.sh"} <= names, listing.stdout
    assert not {n for n in names if n.startswith(".venv") or n.endswith("-stages")}, listing.stdout


def test_client_episode_and_metrics(container: Container) -> None:
    from atlasvla_client import PolicyClient

    with PolicyClient(container.target) as client:
        info = client.server_info()
    assert info.checkpoint_id, "the image must serve the bundled checkpoint"
    # the image ships int8 and float32 ONNX exports of the bundled checkpoint and serves the int8 one by default
    assert "runtime auto: onnx, int8" in container.logs(), container.logs()[-3000:]
    assert (info.runtime, info.precision) == ("onnx", "int8")
    f32 = "from atlasvla.model.onnx_export import read_manifest as r; print(r('/opt/atlasvla/onnx/bundled')"
    f32 += "['precision'])"
    probe = container.exec("python", "-c", f32)
    assert probe.returncode == 0 and probe.stdout.strip() == "float32", probe  # ATLASVLA_PRECISION=float32 + its dir
    assert run_episode(container.target, steps=6, seed=3) == 6

    url = f"http://127.0.0.1:{container.metrics_port}/metrics"
    with urllib.request.urlopen(url, timeout=10) as resp:
        text = resp.read().decode()
    samples = {
        line.split(" ")[0]: float(line.split(" ")[1]) for line in text.splitlines() if line and not line.startswith("#")
    }
    assert samples["atlasvla_serving"] == 1.0
    assert samples["atlasvla_steps_total"] >= 6
    assert samples["atlasvla_episodes_started_total"] >= 1
    assert samples["atlasvla_step_latency_seconds_count"] >= 6


def test_sigterm_drains_and_exits_zero(container: Container) -> None:
    """``docker stop``: the live episode keeps stepping through the drain delay, is then cut with an RPC error,
    and the process exits 0 well inside the stop timeout (no SIGKILL)."""
    from atlasvla_client import PolicyError

    step_times: list[float] = []
    outcome: list[BaseException] = []

    def robot() -> None:
        try:
            run_episode(container.target, steps=100_000, seed=5, on_step=lambda t: step_times.append(time.monotonic()))
        except BaseException as exc:  # recorded: the drain must end the episode with an RPC error
            outcome.append(exc)

    thread = threading.Thread(target=robot, name="robot", daemon=True)
    thread.start()
    wait_for(lambda: len(step_times) >= 3, 60, "the episode stepping")
    t0 = time.monotonic()
    _docker(container.docker, "stop", "--time", str(STOP_TIMEOUT_S), container.name, timeout=STOP_TIMEOUT_S + 30)
    drain_s = time.monotonic() - t0
    thread.join(60)
    print(f"\n[deploy] docker stop returned after {drain_s:.1f} s (drain delay {DRAIN_DELAY_S:g} s)")

    assert container.inspect("{{.State.ExitCode}}") == "0", container.logs()[-3000:]
    assert container.inspect("{{.State.OOMKilled}}") == "false"
    assert DRAIN_DELAY_S <= drain_s < DRAIN_DELAY_S + DRAIN_GRACE_S + 5, drain_s
    logs = container.logs()
    assert "SIGTERM received, draining" in logs and "atlasvla serve: stopped" in logs, logs[-3000:]
    assert sum(t > t0 + 0.5 for t in step_times) >= 1, "no step served during the drain delay"
    assert not thread.is_alive() and len(outcome) == 1 and isinstance(outcome[0], PolicyError), outcome
