"""A process that uses the client can fork children while a channel is busy: gRPC's fork support, whose handlers
sometimes kill such a child before it execs (grpc/grpc#43055), is off once ``atlasvla_client`` is imported, unless
the caller set it. Real forks (``preexec_fn``, as imageio-ffmpeg's video writer spawns ffmpeg) beside real RPCs to a
real gRPC server on loopback port 0."""

from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = """
import os, subprocess, sys, threading
from concurrent import futures
import atlasvla_client  # first, as a program using the client imports it
import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

server = grpc.server(futures.ThreadPoolExecutor(2))
health_pb2_grpc.add_HealthServicer_to_server(health.HealthServicer(), server)
port = server.add_insecure_port("127.0.0.1:0")
server.start()
stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(f"127.0.0.1:{port}"))
stub.Check(health_pb2.HealthCheckRequest(), timeout=10)  # connected before the forks start
stop = threading.Event()
calls = [1]

def busy():
    while not stop.is_set():
        stub.Check(health_pb2.HealthCheckRequest(), timeout=10)
        calls[0] += 1

thread = threading.Thread(target=busy)
thread.start()
failed = 0
for _ in range(int(sys.argv[1])):
    child = subprocess.run(["cat"], input=b"x" * 65536, capture_output=True, preexec_fn=os.setpgrp)
    failed += child.returncode != 0 or len(child.stdout) != 65536
stop.set()
thread.join()
server.stop(0)
print(os.environ.get("GRPC_ENABLE_FORK_SUPPORT"), calls[0], failed)
"""


def _run(forks: int, env: dict) -> tuple[str, int, int]:
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(forks)], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    setting, calls, failed = proc.stdout.split()
    return setting, int(calls), int(failed)


def test_children_forked_while_a_channel_is_busy_all_exec():
    env = {k: v for k, v in os.environ.items() if k != "GRPC_ENABLE_FORK_SUPPORT"}
    setting, calls, failed = _run(400, env)
    assert setting == "false"
    assert calls > 100  # the channel was busy throughout the forks
    assert failed == 0  # with gRPC's fork handlers on, 2-8 of 400 children died before exec on this machine


def test_a_fork_support_setting_of_the_caller_is_kept():
    setting, calls, _ = _run(0, dict(os.environ, GRPC_ENABLE_FORK_SUPPORT="true"))
    assert setting == "true" and calls > 0
