"""The GPU check (benchmarks/gpu_check.sh, benchmarks/bench_gpu.py) on the CPU: the paper preset counted on the
meta device, bf16 through every module of `tiny` (and its LLaMA-shaped backbone), and the check's dry run, whose
JSON carries the fields the GPU run reports."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from atlasvla.model.config import get_preset
from atlasvla.model.network import COMPUTE_MODULES

ROOT = Path(__file__).resolve().parents[2]
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_gpu", ROOT / "benchmarks" / "bench_gpu.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_gpu"] = module  # torch.compile looks compiled functions' modules up by name
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("bench_gpu", None)


def test_paper_preset_is_counted_on_the_meta_device(bench):
    counts = bench.meta_parameters(get_preset("paper"))
    assert 8.5e9 < counts["total"] < 9.5e9  # 8.9 B
    assert 6.5e9 < counts["backbone"] < 7.0e9  # LLaMA-2 7B without its output head
    assert 0.2e9 < counts["action_dit"] < 0.5e9


def run_episode(bench, policy, depth: bool, steps: int = 3):
    episodes = bench.Episodes(2, policy.config.image_size, no_depth=not depth)
    state = policy.new_state(episodes.specs())
    with torch.inference_mode():
        for t in range(steps):
            out = policy.step(state, episodes.observations(t))
            state = out.state
    return out


@pytest.mark.parametrize(
    "overrides, depth",
    [({}, True), ({}, False), ({"backbone": "llama2"}, False)],
    ids=["tiny-sensor-depth", "tiny-depth-head", "tiny-llama-backbone"],
)
def test_bf16_runs_every_module_with_float32_geometry_and_memories(bench, overrides, depth):
    cfg = get_preset("tiny", **overrides)
    policy = bench.build_policy(cfg, CPU, torch.bfloat16)  # the product path: AtlasPolicy.from_config
    model = policy.model
    for name, child in model.named_children():
        dtypes = {p.dtype for p in child.parameters()}
        assert dtypes <= ({torch.bfloat16} if name in COMPUTE_MODULES else {torch.float32}), name
    ran: set[str] = set()
    for name, child in model.named_children():
        for m in child.modules():
            m.register_forward_hook(lambda *_, name=name: ran.add(name))

    out = run_episode(bench, policy, depth)

    assert out.actions.shape == (2, cfg.chunk_len, 7) and np.isfinite(out.actions).all()
    expected = {n for n, c in model.named_children() if any(True for _ in c.parameters())}
    if depth:
        expected.discard("depth_head")  # sensor depth for every frame: the head does not run at inference
    expected.discard("denoiser")  # the DDIM loop calls its methods, not the module (the dit part is timed below)
    assert expected <= ran, f"modules that did not run: {expected - ran}"
    world, ego = out.state.memory.world, out.state.memory.ego
    assert world.feat.dtype == world.centroid.dtype == world.weight.dtype == ego.entries.dtype == torch.float32

    if depth:  # geometry ran in float32: the same voxels as the float32 network's (they depend on geometry only)
        ref = run_episode(bench, bench.build_policy(cfg, CPU, torch.float32), depth)
        assert torch.equal(world.key, ref.state.memory.world.key)
        assert torch.allclose(world.centroid, ref.state.memory.world.centroid)


def check_result(r: dict, variants: list[str], batches: list[int], dtype: str) -> None:
    assert r["preset"] == "tiny" and r["dtype"] == dtype and r["device"]["type"] == "cpu"
    assert r["parameter_dtypes"] == sorted({dtype, "float32"})  # the compute modules in dtype, the rest float32
    assert r["meta_parameters"] == r["parameters"] and r["parameters"]["total"] > 0
    assert r["ddim_steps"] == 10 and r["cfg_scale"] > 1.0
    assert [(row["variant"], row["batch"]) for row in r["rows"]] == [(v, b) for v in variants for b in batches]
    for row in r["rows"]:
        assert "error" not in row
        assert set(row["step_ms"]) == {"p50_ms", "p90_ms", "p99_ms", "mean_ms", "max_ms"}
        assert 0 < row["step_ms_p50"] <= row["step_ms_p90"]
        assert row["step_ms_per_episode"] == pytest.approx(row["step_ms_p50"] / row["batch"])
        parts = row["parts_ms"]
        for p in ("vision", "depth", "memory", "backbone", "retrieval", "dit", "preprocess", "other", "step"):
            assert p in parts
        for p in ("vision", "memory", "backbone", "retrieval", "dit"):
            assert parts[p] > 0, p
        assert parts["dit"] < parts["step"]
        assert row["actions_finite"] is True
        assert len(row["world_tokens_at_end"]) == row["batch"] and min(row["world_tokens_at_end"]) > 0
        if row["variant"] == "compiled":
            assert row["compiled"] == "denoise" and row["compile_s"] >= 0
            assert row["dynamo"]["graph_breaks"] == 0
            assert row["max_abs_pose_action_diff_vs_eager"] < 1e-3  # the eager backend: the same kernels
            assert row["gripper_agreement_vs_eager"] == 1.0
    t = r["target"]
    assert t["step_ms_1ep"] == 40.0 and t["best_step_ms_1ep"] > 0 and isinstance(t["met"], bool)


@pytest.mark.slow
def test_dry_run_through_the_script(tmp_path):
    out = tmp_path / "gpu_check.json"
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [str(ROOT / "benchmarks" / "gpu_check.sh"), "--dry-run", "--json", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    r = json.loads(out.read_text())
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == r  # the printed JSON is the written one
    assert "p50 ms" in proc.stdout and "target: <= 40 ms" in proc.stdout
    check_result(r, ["eager", "compiled"], [1, 2], "bfloat16")


def test_float32_on_the_cpu(bench, tmp_path):
    out = tmp_path / "fp32.json"
    args = ["--device", "cpu", "--preset", "tiny", "--dtype", "float32", "--batch", "1", "--variants", "eager"]
    args += ["--warmup-steps", "2", "--repeats", "3", "--part-repeats", "2", "--no-depth", "--json", str(out)]
    assert bench.main(args) == 0
    r = json.loads(out.read_text())
    check_result(r, ["eager"], [1], "float32")
    assert r["sensor_depth"] is False and r["rows"][0]["parts_ms"]["depth"] > 0  # the depth head ran
