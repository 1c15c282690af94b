"""training/recipes/tiny-pick-place.sh, the recipe of the bundled checkpoint, run for real with SMOKE=1:
every collect / train / train-expert command in it runs, in order, from an empty data folder, and the checkpoint
it exports loads. One torchrun process per stage (DDP itself is covered by test_train_cli)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from atlasvla.model.policy import AtlasPolicy

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "training" / "recipes" / "tiny-pick-place.sh"
BUNDLED = ROOT / "model" / "checkpoints" / "tiny-pick-place"
SMOKE_SIZES = {"image_size", "world_capacity", "ego_len"}  # the fields SMOKE=1 shrinks


def _meta(folder: Path) -> dict:
    return json.loads((folder / "meta.json").read_text())


@pytest.mark.slow(seconds=84)
def test_the_recipe_runs_every_stage_and_exports_a_loadable_checkpoint(tmp_path):
    pytest.importorskip("pybullet")
    pytest.importorskip("h5py")
    data, runs, out = tmp_path / "data", tmp_path / "runs", tmp_path / "ckpt"
    env = dict(
        os.environ,
        SMOKE="1",
        DATA=str(data),
        RUNS=str(runs),
        OUT=str(out),
        NPROC="1",
        WORKERS="1",
        THREADS="1",
        OMP_NUM_THREADS="1",
        PYTHON=sys.executable,
        PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
    )
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    subprocess.run(["bash", str(RECIPE)], env=env, cwd=tmp_path, check=True, timeout=400)

    policy = AtlasPolicy.from_checkpoint(out)

    # the --set flags of the stages rebuild the bundled checkpoint's architecture (bar the smoke sizes)
    ours = json.loads(policy.config.to_json())
    bundled = json.loads(AtlasPolicy.from_checkpoint(BUNDLED).config.to_json())
    assert {k for k in ours if ours[k] != bundled[k]} <= SMOKE_SIZES
    assert ours["keypoints"] == 8 and ours["subgoal_cond"] and ours["subgoal_loss_weight"] == 0.3

    # the lineage, stage by stage: the stopped stages stopped at their save, the resumed ones resumed
    assert _meta(runs / "pp2-full")["step"] == 5 and "--resume" in _meta(runs / "pp2-full")["command"]
    assert _meta(runs / "pp5-ft")["step"] == 2
    assert _meta(runs / "pp6-goal-80")["step"] == 4
    assert _meta(runs / "pp7-goal")["step"] == 1
    assert _meta(runs / "pp10-expert-full-6000")["step"] == 2
    v7 = _meta(runs / "pp10-expert-full")
    assert v7["stage"] == "expert" and v7["step"] == 3 and v7["episodes"] == 4
    assert Path(v7["parent"]) == runs / "pp7-goal" and v7["command"].endswith("--resume --no-progress")
    assert not list((runs / "tiny-pick-place-v7").glob("*.pt"))
    assert _meta(runs / "tiny-pick-place-v7")["step"] == 3
    meta = _meta(out)  # v7b: the second stage again, from the v7 export, on the first demonstrations only
    assert meta["stage"] == "expert" and meta["step"] == 2 and meta["episodes"] == 2
    assert Path(meta["parent"]) == runs / "tiny-pick-place-v7"
    assert [Path(d).name for d in meta["data"]] == ["pick-place"]
    assert "--max-episodes 100" in meta["command"]
    assert not list(out.glob("*.pt"))  # shipped without the optimizer state
    for name in ("pick-place", "pick-place-dart"):
        assert json.loads((data / name / "index.json").read_text())["num_successful"] == 2
