"""Shared by the tests that need tools outside the Python environment (dockerd, prometheus, nginx) and the
`atlasvla serve` subprocesses they put behind them.

Without the tool such a test skips, unless ``ATLASVLA_DEPLOY_TESTS=1`` (set by ``.ci/run``): then a missing tool is
a failure, so CI never skips them silently.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading

import pytest

REQUIRED = os.environ.get("ATLASVLA_DEPLOY_TESTS") == "1"


def missing(reason: str) -> None:
    """Skip the test, or fail it when the deployment tests are required (``ATLASVLA_DEPLOY_TESTS=1``)."""
    if REQUIRED:
        pytest.fail(f"ATLASVLA_DEPLOY_TESTS=1 but {reason}", pytrace=False)
    pytest.skip(reason)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for tools that cannot bind port 0 themselves)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServeProcess:
    """``atlasvla serve --host 127.0.0.1 --port 0 ARGS`` in a subprocess of this environment; its output is
    read on a thread for the bound port (``port``, ``target``), the metrics port and the ready line."""

    def __init__(self, *args: str, name: str = "serve") -> None:
        self.name = name
        cmd = [sys.executable, "-m", "atlasvla.cli", "serve", "--host", "127.0.0.1", "--port", "0", *args]
        env = dict(os.environ, OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        self.target = ""
        self.port = 0
        self.metrics_port = 0
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, name=f"{name}-output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if "atlasvla serve: listening on " in line:
                self.target = line.rsplit(" ", 1)[1].strip()
                self.port = int(self.target.rsplit(":", 1)[1])
            elif "atlasvla serve: metrics on http://" in line:
                self.metrics_port = int(line.rsplit(":", 1)[1].split("/", 1)[0])
            elif "atlasvla serve: ready" in line:
                self._ready.set()
        self._ready.set()

    def wait_ready(self, timeout: float = 120.0, metrics: bool = False) -> None:
        """Fail the test unless the server said ready (and, with ``metrics``, where /metrics is) in time."""
        ok = self._ready.wait(timeout) and self.proc.poll() is None and self.port and (self.metrics_port or not metrics)
        if not ok:
            output = "\n".join(self.lines[-30:])
            pytest.fail(f"{self.name} did not become ready:\n{output}")

    def kill(self) -> None:
        """SIGKILL: the server dies with its episodes, as in a crash or a lost node."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self, timeout: float = 60.0) -> int:
        """SIGTERM (the server drains), SIGKILL after ``timeout``; the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._reader.join(10)
        return int(self.proc.returncode)


def openvla_fixture_writer():
    """benchmarks/openvla_fixture.py as a module (loaded once): the writer of random-weight OpenVLA-7B folders in
    the release's layout, and the release's config.json (`config_json`)."""
    import importlib.util
    from pathlib import Path

    name = "openvla_fixture"
    if name in sys.modules:
        return sys.modules[name]
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "openvla_fixture.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def linked_copy(src, dst):
    """A copy of the folder `src` at `dst` made of hard links (instant, no disk): `dst` can be moved or deleted
    without touching `src`; its files must not be written in place."""
    from pathlib import Path

    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True)
    for path in src.iterdir():
        if not path.is_file():
            raise ValueError(f"linked_copy copies a flat folder of files; {path} is not a file")
        os.link(path, dst / path.name)
    return dst
