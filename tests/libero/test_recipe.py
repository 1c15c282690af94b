"""training/recipes/libero-object.sh end to end at smoke size: collect, train with and without the world memory
(from scratch, then the action expert on cached conditions), serve each checkpoint (ONNX Runtime) and evaluate it by
the LIBERO protocol through the service."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ROOT, libero_env

pytestmark = pytest.mark.slow


def test_the_libero_recipe_collects_trains_both_variants_and_evaluates_them_through_the_service(
    libero_python: str, tmp_path: Path
) -> None:
    work = tmp_path / "run"
    env = dict(libero_env(), SMOKE="1", LIBERO_PYTHON=libero_python, VENV=str(Path(sys.executable).parent.parent))
    proc = subprocess.run(
        ["bash", str(ROOT / "training/recipes/libero-object.sh"), str(work)],
        capture_output=True,
        text=True,
        env=env,
        stdin=subprocess.DEVNULL,
        timeout=900,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert len(list((work / "data").glob("episode_*.h5"))) == 2
    for variant in ("full", "noworld"):
        scratch = json.loads((work / "runs" / f"{variant}-scratch" / "meta.json").read_text())
        meta = json.loads((work / "runs" / variant / "meta.json").read_text())
        assert scratch["step"] == 2 and meta["step"] == 2
        assert meta["stage"] == "expert" and meta["parent"] == str(work / "runs" / f"{variant}-scratch")
        cfg = json.loads((work / "runs" / variant / "config.json").read_text())
        assert cfg["no_world"] is (variant == "noworld")
        shipped = json.loads((work / "ship" / variant / "config.json").read_text())  # what the service sampled with
        assert (shipped["cfg_scale"], shipped["noise_scale"]) == (1.0, 0.5) and cfg["cfg_scale"] == 1.5
        # served as the service ships: ONNX Runtime over an export of the shipped checkpoint
        onnx = json.loads((work / "onnx" / variant / "manifest.json").read_text())
        assert onnx["checkpoint_id"] in (work / f"serve-{variant}.log").read_text()
        assert "runtime onnx" in (work / f"serve-{variant}.log").read_text()
        res = json.loads((work / f"eval-{variant}.json").read_text())
        assert res["suite"] == "libero_object" and res["protocol"]["max_steps"] == 5
        assert [(e["task_id"], e["init_state"], e["steps"]) for e in res["episodes"]] == [(0, 0, 5)]
