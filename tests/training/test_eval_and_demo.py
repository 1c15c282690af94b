"""`atlasvla eval` (in-process) and `atlasvla demo` (a real server subprocess + gRPC) run closed-loop
simulator episodes end to end and report what the simulator judged."""

import json
import os
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

from atlasvla.model.policy import AtlasPolicy  # noqa: E402
from atlasvla.training.evaluate import wilson_interval  # noqa: E402

pytestmark = pytest.mark.slow(seconds=63)  # its measured seconds: tests/conftest.py starts the longest files first


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return str(AtlasPolicy.from_preset("tiny", seed=0).save(tmp_path_factory.mktemp("ck") / "tiny"))


def _env():
    return dict(os.environ, OMP_NUM_THREADS="1")


def _cli(*args, timeout=300):
    """`atlasvla ARGS` in a subprocess, output captured."""
    return subprocess.run(
        [sys.executable, "-m", "atlasvla.cli", *args], env=_env(), timeout=timeout, capture_output=True, text=True
    )


def _cli_json(out, *args):
    """`atlasvla ARGS --json OUT`, which must succeed -> (completed process, the JSON it wrote)."""
    r = _cli(*args, "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    return r, json.loads(out.read_text())


def _eval(checkpoint, out, *args):
    """`atlasvla eval --task pick-place` in a subprocess -> (completed process, the JSON it wrote)."""
    return _cli_json(out, "eval", "--task", "pick-place", "--checkpoint", checkpoint, *args)


def test_wilson_interval_brackets_the_rate():
    lo, hi = wilson_interval(30, 50)
    assert lo < 0.6 < hi and 0.45 < lo and hi < 0.75
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


def test_eval_writes_json_with_simulator_judged_outcomes(checkpoint, tmp_path):
    r, res = _eval(checkpoint, tmp_path / "eval.json", "--episodes", "2", "--max-steps", "6", "--ablate", "world")
    assert res["episodes"] == 2 and [e["seed"] for e in res["per_episode"]] == [100000, 100001]
    assert all(
        e["steps"] == 6 and e["success"] is False for e in res["per_episode"]
    )  # untrained: no success in 6 steps
    assert res["latency_ms"]["p50"] > 0 and "world" in res["policy"] and res["executor"] == "open_loop"
    assert all(e["task_state"]["name"] == "pick-place" and e["failed_early"] is False for e in res["per_episode"])
    assert "pick-place" in r.stdout
    # `atlasvla compare` reads what eval wrote: the run against itself agrees on every seed
    c = _cli("compare", str(tmp_path / "eval.json"), str(tmp_path / "eval.json"), timeout=60)
    assert c.returncode == 0 and "0 / 0, p = 1.000" in c.stdout, c.stderr


def test_eval_workers_split_the_seeds_and_merge_every_episode_once(checkpoint, tmp_path):
    r, res = _eval(
        checkpoint, tmp_path / "eval.json", "--episodes", "3", "--max-steps", "4", "--workers", "2", "--seed", "500"
    )
    assert res["workers"] == 2 and res["episodes"] == 3 and res["first_seed"] == 500
    assert [e["seed"] for e in res["per_episode"]] == [500, 501, 502]
    assert all(e["steps"] == 4 and len(e["latency_ms"]) >= 1 for e in res["per_episode"])
    assert r.stdout.count("episode ") >= 3


def test_eval_blend_executor_queries_every_open_loop_steps_and_says_so(checkpoint, tmp_path):
    _, res = _eval(
        checkpoint,
        tmp_path / "eval.json",
        "--episodes",
        "1",
        "--max-steps",
        "6",
        "--executor",
        "blend",
        "--open-loop-steps",
        "2",
    )
    assert res["executor"] == "blend-newer" and res["open_loop_steps"] == 2
    assert len(res["per_episode"][0]["latency_ms"]) == 3  # queried at steps 0, 2, 4 of 6


def test_eval_and_demo_execute_the_checkpoints_execute_steps_unless_told(tmp_path):
    ck = str(AtlasPolicy.from_preset("tiny", seed=0, execute_steps=4).save(tmp_path / "exec4"))
    _, ev = _eval(ck, tmp_path / "eval.json", "--episodes", "1", "--max-steps", "9")
    _, demo = _cli_json(tmp_path / "demo.json", "demo", "--checkpoint", ck, "--episodes", "1", "--max-steps", "9")
    for res in (ev, demo):  # in-process from the config, through the service from ServerInfo.execute_steps
        assert res["open_loop_steps"] == 4
        assert len(res["per_episode"][0]["latency_ms"]) == 3  # chunks asked at steps 0, 4 and 8
    _, told = _eval(ck, tmp_path / "told.json", "--episodes", "1", "--max-steps", "9", "--open-loop-steps", "8")
    assert told["open_loop_steps"] == 8 and len(told["per_episode"][0]["latency_ms"]) == 2


def test_demo_serves_a_checkpoint_and_runs_episodes_through_grpc(checkpoint, tmp_path):
    video, out = tmp_path / "demo.gif", tmp_path / "demo.json"
    args = ("--checkpoint", checkpoint, "--episodes", "1", "--max-steps", "5", "--video", str(video))
    r, res = _cli_json(out, "demo", *args)
    assert res["episodes"] == 1 and res["per_episode"][0]["steps"] == 5
    assert res["policy"].startswith("service ") and "untrained" not in res["policy"]
    assert video.stat().st_size > 1000 and "success rate" in r.stdout


def test_demo_runs_its_episodes_in_parallel_workers_against_one_server(checkpoint, tmp_path):
    video, out = tmp_path / "demo.gif", tmp_path / "demo.json"
    args = ("--checkpoint", checkpoint, "--episodes", "3", "--workers", "2", "--max-steps", "4", "--video", str(video))
    r, res = _cli_json(out, "demo", *args)
    assert res["workers"] == 2 and res["episodes"] == 3
    assert sorted(e["seed"] for e in res["per_episode"]) == [200000, 200001, 200002]
    assert all(e["steps"] == 4 for e in res["per_episode"])
    assert video.stat().st_size > 1000 and "95% interval" in r.stdout


def test_eval_samples_with_the_cfg_scale_it_is_given_and_records_it(checkpoint, tmp_path):
    from atlasvla.model.network import Conditions

    policy = AtlasPolicy.from_checkpoint(checkpoint)
    assert policy.config.cfg_scale == 1.5  # the checkpoint's own; the flag below overrides it
    torch.manual_seed(0)
    null = policy.model.null_conditions(1)
    cond = Conditions(torch.randn_like(null.ego), torch.randn_like(null.world))
    noise = torch.randn(1, 16, 7)
    assert not torch.allclose(policy.model.sample(cond, noise, cfg_scale=1.0), policy.model.sample(cond, noise))
    _, res = _eval(checkpoint, tmp_path / "eval.json", "--episodes", "1", "--max-steps", "2", "--cfg-scale", "1")
    assert res["cfg_scale"] == 1.0 and "cfg=1" in res["policy"] and res["noise_scale"] is None
    r = _cli("eval", "--task", "pick-place", "--target", "127.0.0.1:1", "--cfg-scale", "1", timeout=60)
    assert r.returncode != 0 and "--cfg-scale" in r.stderr
