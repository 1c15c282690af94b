"""The LIBERO subpackage imports neither LIBERO, robosuite, MuJoCo nor torch until an env is built, so the client
and its CLI work (``--help``, results files) in any environment."""

from __future__ import annotations

import json
import subprocess
import sys

MODULES = [
    "atlasvla_client.envs.libero",
    "atlasvla_client.envs.libero.env",
    "atlasvla_client.envs.libero.actions",
    "atlasvla_client.envs.libero.bridge",
    "atlasvla_client.envs.libero.run",
    "atlasvla_client.envs.libero.cli",
]

SCRIPT = """
import importlib, json, sys
import atlasvla_client.envs.libero
bare = sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'grpc'))
for m in json.loads(sys.argv[1]):
    importlib.import_module(m)
from atlasvla_client.envs.libero.cli import _parser
_parser()
heavy = sorted({m.split('.')[0] for m in sys.modules} & {'libero', 'robosuite', 'mujoco', 'torch', 'atlasvla'})
print(json.dumps({"bare": bare, "heavy": heavy}))
"""


def test_libero_modules_import_without_libero_or_torch():
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(MODULES)], check=True, capture_output=True, text=True, timeout=120
    )
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["heavy"] == [], f"importing the LIBERO bridge pulled in {res['heavy']}"
    assert res["bare"] == [], f"import atlasvla_client.envs.libero eagerly imported {res['bare']}"
