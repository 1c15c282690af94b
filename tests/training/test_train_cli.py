"""`atlasvla train` on a real on-disk dataset: one process, resume, and torchrun with 2 processes (gloo)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from atlasvla.model.policy import AtlasPolicy

from .test_training import write_synthetic_dataset

pytestmark = pytest.mark.slow(seconds=54)  # its measured seconds: tests/conftest.py starts the longest files first

TINY = ["--set", "image_size=64", "--set", "world_capacity=256", "--set", "ego_len=4"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    write_synthetic_dataset(d, 3, T=8)
    return d


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    return env


def _train_args(dataset, out, loss_steps: int, *args: str) -> list[str]:
    """The flags of a small `atlasvla train` run on ``dataset`` into ``out`` (2 episodes a batch, one thread, the
    TINY config), then ``args``."""
    return [
        "--data",
        str(dataset),
        "--out",
        str(out),
        "--batch",
        "2",
        "--loss-steps",
        str(loss_steps),
        "--threads",
        "1",
        "--no-progress",
        *TINY,
        *args,
    ]


def test_torchrun_with_two_processes_trains_and_its_checkpoint_loads(dataset, tmp_path):
    # patch 8 -> 64 tokens per frame: the world memory outgrows the threshold of the absorbed
    # retrieval attention (whose key biases get no gradient), which DDP must be told about.
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "atlasvla.training.train",
        *_train_args(dataset, out, 3, "--steps", "3", "--diffusion-repeats", "2", "--set", "patch_size=8"),
    ]
    r = subprocess.run(cmd, env=_env(), timeout=400, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((out / "meta.json").read_text())
    assert meta["world_size"] == 2 and meta["step"] == 3 and meta["diffusion_repeats"] == 2
    assert meta["command"].startswith("torchrun --standalone --nproc-per-node 2 -m atlasvla.training.train --data ")
    AtlasPolicy.from_checkpoint(out)
    probe = [json.loads(line) for line in (out / "probe.jsonl").read_text().splitlines()]
    assert probe[-1]["step"] == 3 and probe[-1]["demo_std_y"] > 0


def test_the_train_options_parse_into_typed_configs_with_the_documented_defaults():
    import argparse
    import dataclasses

    from atlasvla.training.config import ExpertTrainConfig, TrainConfig, add_expert_arguments, add_train_arguments

    p = argparse.ArgumentParser()
    add_train_arguments(p)
    tc = TrainConfig.from_args(p.parse_args(["--data", "a", "--data", "b", "--out", "o", "--set", "image_size=64"]))
    assert tc == TrainConfig(data=("a", "b"), out="o", overrides=("image_size=64",))
    assert (tc.steps, tc.batch, tc.lr, tc.warmup, tc.save_every, tc.threads) == (400, 8, 5e-4, 20, 100, 2)
    assert tc.progress and not tc.resume and tc.init_from == ""
    with pytest.raises(dataclasses.FrozenInstanceError):
        tc.steps = 3  # type: ignore[misc]  # frozen: the assignment must fail
    p = argparse.ArgumentParser()
    add_expert_arguments(p)
    ec = ExpertTrainConfig.from_args(
        p.parse_args(["--init-from", "ck", "--data", "d", "--out", "o", "--no-subgoal", "--no-progress"])
    )
    assert ec == ExpertTrainConfig(init_from="ck", data=("d",), out="o", train_subgoal=False, progress=False)
    assert (ec.steps, ec.batch, ec.lr, ec.warmup, ec.save_every, ec.cache_batch) == (3000, 256, 3e-4, 50, 500, 16)


def test_the_learning_rate_warms_up_linearly_then_decays_to_a_tenth_by_cosine():
    from atlasvla.training.loop import lr_at

    assert lr_at(0, 100, 1.0, 10) == pytest.approx(0.1) and lr_at(9, 100, 1.0, 10) == pytest.approx(1.0)
    assert lr_at(10, 100, 1.0, 10) == pytest.approx(1.0)
    assert lr_at(55, 100, 1.0, 10) == pytest.approx(0.55)  # half way through the cosine: 0.1 + 0.45
    assert lr_at(100, 100, 1.0, 10) == pytest.approx(0.1) and lr_at(500, 100, 1.0, 10) == pytest.approx(0.1)


def test_save_every_zero_saves_only_at_the_end():
    from atlasvla.training.loop import is_save_step

    assert [s for s in range(1, 11) if is_save_step(s, 0, 10)] == [10]
    assert [s for s in range(1, 11) if is_save_step(s, 4, 10)] == [4, 8, 10]


def test_train_with_save_every_zero_writes_its_checkpoint_at_the_end(dataset, tmp_path):
    out = tmp_path / "ck"
    cmd = [sys.executable, "-m", "atlasvla.cli", "train", *_train_args(dataset, out, 2, "--save-every", "0")]
    subprocess.run(cmd + ["--steps", "2"], check=True, env=_env(), timeout=300)
    assert json.loads((out / "meta.json").read_text())["step"] == 2


def test_a_run_without_progress_bar_logs_a_json_line_at_start_and_after_each_save(dataset, tmp_path):
    out = tmp_path / "ck"
    cmd = [sys.executable, "-m", "atlasvla.cli", "train", *_train_args(dataset, out, 2, "--save-every", "2")]
    proc = subprocess.run(cmd + ["--steps", "3"], env=_env(), timeout=300, capture_output=True, text=True, check=True)
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith('{"event"')]
    assert [(x["event"], x["step"], x["steps"]) for x in lines] == [("start", 0, 3), ("saved", 2, 3), ("saved", 3, 3)]
    assert lines[0]["episodes"] == 3 and lines[0]["load_s"] >= 0
    assert all(np.isfinite(x["loss"]) and x["s_per_step"] > 0 and x["out"] == str(out) for x in lines[1:])
    resumed = subprocess.run(
        cmd + ["--steps", "4", "--resume"], env=_env(), timeout=300, capture_output=True, text=True, check=True
    )
    first = json.loads(next(x for x in resumed.stdout.splitlines() if x.startswith('{"event"')))
    assert (first["event"], first["step"]) == ("start", 3)


def test_a_warm_start_keeps_its_checkpoints_action_range_unless_told_to_take_the_datas(tmp_path):
    """A warm start on another task (LIBERO from the pick-place checkpoint): by default the checkpoint's q01 / q99,
    which would clip wider actions; `--stats-from-data` normalises by the new data's."""
    import argparse

    from atlasvla.model.checkpoint import read_config
    from atlasvla.model.normalize import ActionStats
    from atlasvla.model.policy import DEFAULT_CHECKPOINT
    from atlasvla.training.config import TrainConfig, add_train_arguments
    from atlasvla.training.train import _model_config

    rng = np.random.default_rng(0)
    actions = rng.normal(0.0, 0.3, (400, 7))  # ten times the checkpoint's translation range
    actions[:, 6] = rng.integers(0, 2, 400)
    p = argparse.ArgumentParser()
    add_train_arguments(p)
    argv = ["--data", "d", "--out", str(tmp_path / "o"), "--init-from", str(DEFAULT_CHECKPOINT)]
    kept = _model_config(TrainConfig.from_args(p.parse_args(argv)), False, lambda: actions)[1]
    assert kept == read_config(DEFAULT_CHECKPOINT)[1]
    tc = TrainConfig.from_args(p.parse_args(argv + ["--stats-from-data"]))
    assert tc.stats_from_data
    taken = _model_config(tc, False, lambda: actions)[1]
    assert taken == ActionStats.from_actions(actions) and taken.q99[0] > 5 * kept.q99[0]


def test_a_time_bound_run_ends_at_a_save_point_and_goes_on_from_its_exported_weights_then_resumes(dataset, tmp_path):
    """`atlasvla train` writes a loadable checkpoint and resumes, also the way a training stage spans sessions
    (training/stages.py): `--stop-after-minutes` ends at a save point, the float16 export is all that is kept,
    `--init-from EXPORT --start-step N` continues the schedule from it, and `--resume` its own train state."""
    first, export, second = tmp_path / "a", tmp_path / "kept", tmp_path / "b"
    base = [sys.executable, "-m", "atlasvla.cli", "train"]
    r = subprocess.run(
        base + _train_args(dataset, first, 2, "--steps", "6", "--save-every", "2", "--stop-after-minutes", "0.001"),
        check=True,
        env=_env(),
        timeout=300,
        capture_output=True,
        text=True,
    )
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["stopped_for_time"] and summary["step"] == 2  # the first save point: the next one would be late
    meta = json.loads((first / "meta.json").read_text())
    assert meta["step"] == 2 and np.isfinite(meta["final_loss"]) and "restarted_at" not in meta
    assert meta["command"].startswith("atlasvla train --data ")
    assert (first / "loss_curve.png").stat().st_size > 1000
    subprocess.run([sys.executable, "-m", "atlasvla.cli", "export", str(first), str(export)], check=True, env=_env())
    cont = _train_args(dataset, second, 2, "--steps", "6", "--save-every", "2", "--warmup", "2")
    cont += ["--init-from", str(export), "--start-step", "2"]
    subprocess.run(base + cont[:-4] + ["--steps", "4"] + cont[-4:], check=True, env=_env(), timeout=300)
    meta = json.loads((second / "meta.json").read_text())
    assert meta["step"] == 4 and meta["restarted_at"] == 2 and meta["restarted_from"] == str(export)
    losses = json.loads((second / "losses.json").read_text())
    assert losses[:2] == json.loads((first / "losses.json").read_text()) and len(losses) == 4
    subprocess.run(base + cont + ["--resume"], check=True, env=_env(), timeout=300)  # its own train state now
    meta = json.loads((second / "meta.json").read_text())
    assert meta["step"] == 6 and meta["restarted_at"] == 2
    assert len(json.loads((second / "losses.json").read_text())) == 6
    p = AtlasPolicy.from_checkpoint(second)
    assert p.config.image_size == 64 and p.stats.q99[0] > p.stats.q01[0]


def test_a_continuation_needs_weights_to_start_from_and_a_step_inside_the_run(tmp_path):
    from atlasvla.training.config import TrainConfig
    from atlasvla.training.train import train

    with pytest.raises(SystemExit, match="give --init-from"):
        train(TrainConfig(data=("d",), out=str(tmp_path / "o"), steps=6, start_step=2))
    with pytest.raises(SystemExit, match=r"--start-step must be in \[0, --steps\)"):
        train(TrainConfig(data=("d",), out=str(tmp_path / "o"), steps=6, start_step=6, init_from="ck"))


def test_a_continued_run_warms_up_to_the_schedule_it_left():
    from atlasvla.training.loop import lr_at, rewarmed_lr_at

    assert rewarmed_lr_at(50, 50, 100, 1.0, 10) == pytest.approx(lr_at(50, 100, 1.0, 10) / 10)
    assert rewarmed_lr_at(54, 50, 100, 1.0, 10) == pytest.approx(lr_at(54, 100, 1.0, 10) / 2)
    assert rewarmed_lr_at(59, 50, 100, 1.0, 10) == pytest.approx(lr_at(59, 100, 1.0, 10))
    assert rewarmed_lr_at(80, 50, 100, 1.0, 10) == lr_at(80, 100, 1.0, 10)
