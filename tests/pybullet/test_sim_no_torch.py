"""The simulator bridge ships in the torch-free client; dataset/collect import no torch either."""

from __future__ import annotations

import json
import subprocess
import sys

MODULES = [
    "atlasvla_client.envs.pybullet",
    "atlasvla_client.envs.pybullet.env",
    "atlasvla_client.envs.pybullet.tasks",
    "atlasvla_client.envs.pybullet.expert",
    "atlasvla_client.envs.pybullet.bridge",
    "atlasvla_client.envs.pybullet.video",
    "atlasvla_client.envs.pybullet.geometry",
    "atlasvla_client.envs.pybullet.bench",
    "atlasvla.training.dataset",
    "atlasvla.training.collect",
]

SCRIPT = """
import importlib, json, sys
for m in json.loads(sys.argv[1]):
    importlib.import_module(m)
print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchvision', 'transformers'))))
"""


def test_sim_and_dataset_imports_do_not_pull_torch():
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(MODULES)], check=True, capture_output=True, text=True, timeout=120
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
