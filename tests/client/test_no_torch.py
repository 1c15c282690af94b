"""The client distribution must never import torch (it installs beside simulators with old stacks)."""

from __future__ import annotations

import json
import subprocess
import sys

MODULES = [
    "atlasvla_client",
    "atlasvla_client.errors",
    "atlasvla_client.tensors",
    "atlasvla_client.images",
    "atlasvla_client.contract",
    "atlasvla_client.requests",
    "atlasvla_client.results",
    "atlasvla_client.retry",
    "atlasvla_client.base",
    "atlasvla_client.client",
    "atlasvla_client.aio",
    "atlasvla_client.protocol",
    "atlasvla_client.latency",
    "atlasvla_client.executor",
    "atlasvla_client.cli",
    "atlasvla_client._proto.policy_pb2",
    "atlasvla_client._proto.policy_pb2_grpc",
]

SCRIPT = """
import importlib, json, sys
mods = json.loads(sys.argv[1])
import atlasvla_client
lazy = sorted(m for m in sys.modules if m.split('.')[0] in ('grpc', 'numpy', 'google'))
for m in mods:
    importlib.import_module(m)
import atlasvla_client as pkg
for name in pkg.__all__:
    getattr(pkg, name)  # resolve every lazy export
heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchvision', 'transformers', 'atlasvla'))
print(json.dumps({"heavy": heavy, "lazy": lazy}))
"""


def test_client_imports_do_not_pull_torch() -> None:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(MODULES)], check=True, capture_output=True, text=True, timeout=120
    )
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["heavy"] == [], f"client imports pulled in: {res['heavy']}"
    # the bare package import is lazy: no grpc / numpy / protobuf at import time
    assert res["lazy"] == [], f"import atlasvla_client eagerly imported: {res['lazy']}"
