"""Fleet tests: Debian's nginx, with the shipped ``deploy/nginx/atlasvla.conf``, in front of real ``atlasvla serve``
replicas on loopback.

nginx is a tool outside the Python environment (Debian: ``apt-get install nginx``). Without it the tests skip,
unless ``ATLASVLA_DEPLOY_TESTS=1`` (set by ``.ci/run``), in which case a missing nginx is a failure.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np
import pytest

from tests.tooling import ServeProcess, free_port, missing

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
NGINX_CONF = DEPLOY / "nginx" / "atlasvla.conf"
#: The listen line of the shipped proxy config; the tests bind 127.0.0.1 on a free port instead.
SHIPPED_LISTEN = "listen 8080 http2;"
SERVICE_PREFIX = "/atlasvla.v1.PolicyService/"

# Frames the fleet's robots send (the model resizes them to its own input size).
H, W = 48, 64
INTRINSICS = {"fx": 60.0, "fy": 60.0, "cx": W / 2, "cy": H / 2, "width": W, "height": H}


def accepts(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def hand_to_camera() -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.05, 0.04]
    return T


def ee_pose(step: int) -> np.ndarray:
    """A rigid end-effector pose, moving a little per step, camera pointing down."""
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = [0.4 + 0.01 * step, 0.0, 0.3]
    return T


def frame(seed: int, step: int) -> np.ndarray:
    rng = np.random.default_rng(seed * 10007 + step)
    base = rng.integers(0, 256, size=(H // 8, W // 8, 3), dtype=np.uint8)
    return np.kron(base, np.ones((8, 8, 1), dtype=np.uint8))


class Replica(ServeProcess):
    """One ``atlasvla serve --preset tiny`` replica in a subprocess on 127.0.0.1 (port 0, metrics off)."""

    def __init__(self, name: str, *extra: str) -> None:
        flags = ("--preset", "tiny", "--metrics-port", "-1", "--replica-name", name, "--threads", "1", *extra)
        super().__init__(*flags, name=name)


def proxy_config(listen_port: int) -> str:
    """The shipped ``atlasvla.conf`` with its listen line bound to ``127.0.0.1:listen_port``."""
    text = NGINX_CONF.read_text(encoding="utf-8")
    assert text.count(SHIPPED_LISTEN) == 1, f"{NGINX_CONF} no longer has exactly one '{SHIPPED_LISTEN}'"
    return text.replace(SHIPPED_LISTEN, f"listen 127.0.0.1:{listen_port} http2;")


class Proxy:
    """nginx in the foreground with the shipped config, its own prefix under ``workdir`` and the replicas file
    listing ``upstreams`` (``host:port``); the access log (one JSON line per call) goes to ``access.log``."""

    def __init__(self, nginx: str, workdir: Path, upstreams: Sequence[str]) -> None:
        self.nginx = nginx
        self.prefix = workdir / "nginx"
        self.prefix.mkdir(parents=True, exist_ok=True)
        # max_fails=1 (nginx's default, written out): one refused connection takes a replica off the ring for
        # fail_timeout; its robots go to the next replica on the ring meanwhile.
        servers = "".join(f"server {u} max_fails=1 fail_timeout=10s;\n" for u in upstreams)
        (self.prefix / "atlasvla-replicas.conf").write_text(servers, encoding="utf-8")
        self.access_log = self.prefix / "access.log"
        self.error_log = self.prefix / "error.log"
        self.proc: Optional[subprocess.Popen[bytes]] = None
        self.port = 0
        for _ in range(5):  # another process may take the free port before nginx binds it
            port = free_port()
            (self.prefix / "nginx.conf").write_text(proxy_config(port), encoding="utf-8")
            if self._start(port):
                return
        pytest.fail(f"nginx did not start:\n{self.error_log.read_text(errors='replace')[-3000:]}")

    def _start(self, port: int) -> bool:
        cmd = [self.nginx, "-p", f"{self.prefix}/", "-c", str(self.prefix / "nginx.conf"), "-e", "stderr"]
        cmd += ["-g", "daemon off;"]
        with open(self.access_log, "ab") as out, open(self.error_log, "ab") as err:
            proc = subprocess.Popen(cmd, stdout=out, stderr=err)
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                return False
            if accepts(port):
                self.proc, self.port = proc, port
                return True
            time.sleep(0.05)
        proc.kill()
        proc.wait(10)
        return False

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def calls(self) -> list[dict[str, Any]]:
        """The access log's entries of PolicyService calls, in order of completion."""
        entries = []
        for line in self.access_log.read_text(encoding="utf-8").splitlines():
            if line.strip():
                entry = json.loads(line)
                if str(entry.get("method", "")).startswith(SERVICE_PREFIX):
                    entries.append(entry)
        return entries

    def settled_calls(self, expected_at_least: int, timeout: float = 10.0) -> list[dict[str, Any]]:
        """The access log once it has at least ``expected_at_least`` entries and stopped growing (nginx writes
        an entry when a call ends, just after the client sees the end)."""
        deadline = time.monotonic() + timeout
        last = -1
        while True:
            calls = self.calls()
            if len(calls) >= expected_at_least and len(calls) == last:
                return calls
            if time.monotonic() > deadline:
                return calls
            last = len(calls)
            time.sleep(0.3)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGQUIT)  # graceful: finish open calls, then exit
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


@pytest.fixture(scope="session")
def nginx_binary() -> str:
    exe = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if Path(p).exists()), None)
    if exe is None:
        missing("nginx is not installed (Debian: apt-get install nginx)")
    assert exe is not None
    return exe


@pytest.fixture
def replicas() -> Iterator[Callable[..., list[Replica]]]:
    """Factory: ``replicas(n)`` -> ``n`` ready replicas named ``replica-0`` ..., stopped at teardown."""
    started: list[Replica] = []

    def factory(n: int, *extra: str) -> list[Replica]:
        batch = [Replica(f"replica-{i}", *extra) for i in range(n)]
        started.extend(batch)
        for r in batch:
            r.wait_ready()
        return batch

    yield factory
    for r in started:
        r.stop()


@pytest.fixture
def proxy(nginx_binary: str, tmp_path: Path) -> Iterator[Callable[[Sequence[str]], Proxy]]:
    """Factory: ``proxy(["127.0.0.1:PORT", ...])`` -> a running nginx routing proxy, stopped at teardown."""
    started: list[Proxy] = []

    def factory(upstreams: Sequence[str]) -> Proxy:
        p = Proxy(nginx_binary, tmp_path, upstreams)
        started.append(p)
        return p

    yield factory
    for p in started:
        p.stop()
