"""training/recipes/libero-object.sh (training/stages.py) at smoke size, the way the run goes across sessions: one
working folder collects and trains the from-scratch stage, whose weights land in OUTPUTS (the repository, here a
temporary one); a fresh working folder, as on the next session's machine, re-collects (the actions' hash checked
against the record), trains the action expert on the committed weights, ships it, serves it (ONNX Runtime) and
evaluates it by the LIBERO protocol through the service. (The variant without the world memory runs the same stage
functions with `--ablate world`: `test_the_staged_run_names_its_stages_and_outputs_per_variant`.)"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from .conftest import ROOT, libero_env

pytestmark = pytest.mark.slow(seconds=120)


def _recipe(work: Path, stage: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(ROOT / "training/recipes/libero-object.sh"), str(work), stage],
        capture_output=True,
        text=True,
        env=env,
        stdin=subprocess.DEVNULL,
        timeout=900,
        cwd=ROOT,
    )


def test_the_staged_libero_run_goes_on_in_a_fresh_working_folder_from_what_it_committed(
    libero_python: str, tmp_path: Path
) -> None:
    outputs = tmp_path / "repo"
    env = dict(
        libero_env(),
        SMOKE="1",
        NPROC="1",  # one training process: the other test worker has the other core (DDP: tests/training)
        OUTPUTS=str(outputs),
        LIBERO_PYTHON=libero_python,
        VENV=str(Path(sys.executable).parent.parent),
    )
    first = _recipe(tmp_path / "session1", "train-full", env)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    record_path = outputs / "training/recipes/libero-object-stages/stages.json"
    run = json.loads(record_path.read_text())["run"]
    digest = run["data"]["actions_sha256"]
    assert run["data"]["episodes"] == 1 and len(digest) == 64
    train = run["stages"]["train-full"]
    assert train["done"] and train["step"] == 2 and train["sessions"][0]["resumed_from"] == "fresh"
    committed = outputs / "training/recipes/libero-object-stages/full-scratch"
    assert json.loads((committed / "meta.json").read_text())["step"] == 2

    second = _recipe(tmp_path / "session2", "all", dict(env, VARIANTS="full"))  # nothing of session1's folder
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    rec = json.loads(record_path.read_text())["run"]
    assert rec["data"]["actions_sha256"] == digest  # the re-collection gave the same demonstrations
    assert len(rec["stages"]["collect"]["sessions"]) == 2 and len(rec["stages"]["train-full"]["sessions"]) == 1
    for variant, ship in (("full", "model/checkpoints/libero-object"),):
        meta = json.loads((outputs / ship / "meta.json").read_text())
        assert meta["stage"] == "expert" and meta["step"] == 2
        assert meta["parent"] == str(outputs / f"training/recipes/libero-object-stages/{variant}-scratch")
        shipped = json.loads((outputs / ship / "config.json").read_text())  # what the service sampled with
        assert (shipped["cfg_scale"], shipped["noise_scale"]) == (1.0, 0.5)
        assert shipped["no_world"] is (variant == "noworld")
        log = (tmp_path / "session2" / f"serve-{variant}.log").read_text()
        onnx = json.loads((tmp_path / "session2" / "onnx" / variant / "manifest.json").read_text())
        assert onnx["checkpoint_id"] in log and "runtime onnx" in log
        res = json.loads((outputs / f"benchmarks/results/libero_object_{variant}.json").read_text())
        assert res["suite"] == "libero_object" and res["protocol"]["max_steps"] == 5
        assert [(e["task_id"], e["init_state"], e["steps"]) for e in res["episodes"]] == [(0, 0, 5)]
        assert rec["stages"][f"eval-{variant}"]["done"] and rec["stages"][f"eval-{variant}"]["episodes"] == 1
    readme = (outputs / "model/checkpoints/libero-object/README.md").read_text()  # the shipped model's card
    assert digest in readme and "benchmarks/results/libero_object_full.json" in readme
    assert re.search(r"\*\*[01] / 1\*\* \(", readme) and "2 of 2 steps" in readme
    status = _recipe(tmp_path / "session2", "status", dict(env, VARIANTS="full"))
    assert status.returncode == 0 and "todo" not in status.stdout and "done  eval-full" in status.stdout

    # demonstrations that are not the recorded ones are refused before anything trains on them
    episode = sorted((tmp_path / "session2" / "data").glob("episode_*.h5"))[0]
    with h5py.File(episode, "r+") as f:
        f["actions"][0, 0] += 0.01
    (committed / "meta.json").write_text(json.dumps({"step": 1}))  # so that train-full has work left
    tampered = _recipe(tmp_path / "session2", "train-full", env)
    assert tampered.returncode != 0 and f"is not the recorded {digest}" in tampered.stderr


def test_the_staged_run_names_its_stages_and_outputs_per_variant(tmp_path: Path) -> None:
    from atlasvla.training.stages import Plan, run_stage

    plan = Plan.from_env(tmp_path / "work", {"OUTPUTS": str(tmp_path / "repo")})
    assert plan.stage_names() == [
        "collect", "train-full", "expert-full", "eval-full", "train-noworld", "expert-noworld", "eval-noworld"
    ]  # fmt: skip
    assert (plan.scratch_steps, plan.expert_steps, plan.tasks, plan.per_task) == (600, 4000, list(range(10)), 50)
    stages = tmp_path / "repo/training/recipes/libero-object-stages"
    assert (
        plan.scratch_commit("noworld") == stages / "noworld-scratch" and plan.shipped("noworld") == stages / "noworld"
    )
    assert plan.shipped("full") == tmp_path / "repo/model/checkpoints/libero-object"
    assert plan.record == stages / "stages.json"
    with pytest.raises(SystemExit, match="no stage 'train-other'"):
        run_stage(plan, "train-other", None)
    with pytest.raises(SystemExit, match="VARIANTS: full and/or noworld"):
        Plan.from_env(tmp_path, {"VARIANTS": "full world"})
    # a stage that needs an earlier one says which, before any work
    with pytest.raises(SystemExit, match="train-noworld is not done"):
        run_stage(plan, "expert-noworld", None)
