"""ONNX export of the per-step parts and the ORT-backed policy: parity with torch, determinism, refusals."""

import json
import shutil

import numpy as np
import pytest
import torch

from atlasvla.model.network import Conditions
from atlasvla.model.onnx_export import (
    INT8_PARTS,
    LOCK,
    MANIFEST,
    PARTS,
    OnnxExportError,
    export_onnx,
    read_manifest,
)
from atlasvla.model.onnx_runtime import attach_onnx, describe, runtime_of, with_runtime
from atlasvla.model.policy import DEFAULT_CHECKPOINT, AtlasPolicy

from .conftest import make_obs, make_spec

pytestmark = pytest.mark.slow(seconds=105)  # its measured seconds: tests/conftest.py starts the longest files first


@pytest.fixture(scope="module")
def policy():
    return AtlasPolicy.default()


@pytest.fixture(scope="module")
def exported(policy, tmp_path_factory):
    return export_onnx(policy, tmp_path_factory.mktemp("onnx"))


def _assert_same_memory(a, b):
    wa, wb = a.memory.world, b.memory.world
    assert torch.equal(wa.key, wb.key)
    assert torch.equal(wa.last_seen, wb.last_seen)
    assert torch.equal(wa.anchored, wb.anchored)
    for name in ("feat", "weight", "centroid"):
        torch.testing.assert_close(getattr(wa, name), getattr(wb, name), atol=1e-4, rtol=1e-4)
    ea, eb = a.memory.ego, b.memory.ego
    torch.testing.assert_close(ea.entries, eb.entries, atol=1e-4, rtol=1e-4)
    assert torch.equal(ea.count, eb.count)
    torch.testing.assert_close(ea.time, eb.time)


def test_export_writes_every_part_and_a_manifest_naming_the_checkpoint(policy, exported):
    manifest = read_manifest(exported)
    assert manifest["checkpoint_id"] == policy.checkpoint_id
    assert manifest["config"] == policy.config.to_dict()
    assert sorted(manifest["parts"]) == sorted(PARTS)
    assert all((exported / f"{p}.onnx").is_file() for p in PARTS)


@pytest.mark.parametrize("batch", [1, 3])
def test_onnx_steps_match_torch_for_the_same_noise(policy, exported, batch):
    onnx_policy = attach_onnx(policy, exported)
    assert runtime_of(onnx_policy) == "onnx" and runtime_of(policy) == "torch"  # the torch policy is untouched
    assert onnx_policy.model is policy.model  # a runtime by composition: the same network, its own parts in ORT
    specs = [make_spec(seed=i + 1, instruction="put the red cube in the tray"[: 10 + 6 * i]) for i in range(batch)]
    s_torch, s_onnx = policy.new_state(specs), onnx_policy.new_state(specs)
    rng = np.random.default_rng(batch)
    for t in range(4):
        # the last episode sends no depth: its depth comes from the learned head on the ORT vision tokens
        obs = [make_obs(rng, t, depth=(i < batch - 1 or batch == 1)) for i in range(batch)]
        sample = t != 2  # one memory-only step (no DDIM) on the way
        a, b = policy.step(s_torch, obs, sample=sample), onnx_policy.step(s_onnx, obs, sample=sample)
        assert a.actions.shape == b.actions.shape
        np.testing.assert_allclose(b.actions, a.actions, atol=1e-4, rtol=0)
        _assert_same_memory(a.state, b.state)
        s_torch, s_onnx = a.state, b.state


def test_steps_with_and_without_sensor_depth_run_perception_as_one_graph(policy, exported):
    onnx_policy = attach_onnx(policy, exported)
    parts = {name: onnx_policy.runtime.sessions[name] for name in ("perception", "perception_mixed")}
    calls = []
    runs = {name: p.session.run for name, p in parts.items()}
    for name, p in parts.items():  # records which graph each step ran
        p.session.run = lambda *a, _n=name, **k: (calls.append(_n), runs[_n](*a, **k))[1]
    try:
        specs = [make_spec(seed=1), make_spec(seed=2, instruction="stack the blocks")]
        s_torch, s_onnx = policy.new_state(specs), onnx_policy.new_state(specs)
        rng = np.random.default_rng(5)
        for t in range(3):
            obs = [make_obs(rng, t, depth=t != 2), make_obs(rng, t, depth=t == 0)]  # both, one, neither sent depth
            a, b = policy.step(s_torch, obs), onnx_policy.step(s_onnx, obs)
            np.testing.assert_allclose(b.actions, a.actions, atol=1e-4, rtol=0)
            _assert_same_memory(a.state, b.state)
            s_torch, s_onnx = a.state, b.state
    finally:
        for name, p in parts.items():
            p.session.run = runs[name]
    assert calls == ["perception", "perception_mixed", "perception_mixed"]  # the depth head is in the mixed graph
    assert "has_depth" in parts["perception_mixed"].inputs and "has_depth" not in parts["perception"].inputs
    assert {"perception", "perception_mixed"} <= set(describe(onnx_policy)["parts"])


@pytest.mark.parametrize(
    "overrides",
    [{"no_world": True, "use_proprio_token": False}, {"subgoal_cond": False, "keypoints": 0, "no_ego": True}],
)
def test_optional_inputs_of_other_configs_export_and_match(overrides, tmp_path):
    policy = AtlasPolicy.from_preset("tiny", seed=3, **overrides)  # untrained: random weights, same graphs
    onnx_policy = attach_onnx(policy, export_onnx(policy, tmp_path))
    specs = [make_spec(seed=1), make_spec(seed=2, instruction="stack")]
    s_torch, s_onnx = policy.new_state(specs), onnx_policy.new_state(specs)
    rng = np.random.default_rng(0)
    for t in range(3):  # step 1: one episode sends no depth
        obs = [make_obs(rng, t), make_obs(rng, t, depth=t != 1)]
        a, b = policy.step(s_torch, obs), onnx_policy.step(s_onnx, obs)
        np.testing.assert_allclose(b.actions, a.actions, atol=1e-4, rtol=0)
        _assert_same_memory(a.state, b.state)
        s_torch, s_onnx = a.state, b.state


def test_other_ddim_settings_use_the_denoiser_part(policy, exported):
    onnx_policy = attach_onnx(policy, exported, parts=("denoiser",))
    assert {*describe(onnx_policy)["parts"]} == {"denoiser"}
    g = torch.Generator().manual_seed(0)
    c = policy.config
    cond = Conditions(*(torch.randn(3, c.ego_queries, c.d_model, generator=g) for _ in range(2)))
    noise = torch.randn(3, c.chunk_len, c.action_dim, generator=g)
    for steps, scale in ((None, None), (5, 2.0)):
        a = policy.model.sample(cond, noise, steps, scale)
        b = onnx_policy.runtime.sample(cond, noise, steps, scale)
        torch.testing.assert_close(b, a, atol=1e-4, rtol=0)


def test_export_is_deterministic_and_runtime_selection(policy, exported, tmp_path):
    assert with_runtime(policy, "torch") is policy
    with pytest.raises(ValueError, match="runtime"):
        with_runtime(policy, "tensorrt", exported)
    fresh = with_runtime(policy, "onnx", tmp_path / "fresh", threads=2)  # an empty folder gets an export first
    assert runtime_of(fresh) == "onnx"
    assert {p["threads"] for p in describe(fresh)["parts"].values()} == {2}
    for f in sorted(p.name for p in exported.iterdir()):
        assert (tmp_path / "fresh" / f).read_bytes() == (exported / f).read_bytes(), f


def test_processes_starting_together_export_once_and_the_others_wait_for_it(policy, exported, tmp_path):
    """attach_onnx(export_if_missing=True) on a folder another process is exporting into (it holds the export
    lock) waits, writes nothing, and then serves that process's files as they are."""
    import fcntl
    import threading
    import time

    folder = tmp_path / "shared"
    folder.mkdir()
    result: dict = {}

    def attach() -> None:
        try:
            result["policy"] = attach_onnx(policy, folder, export_if_missing=True)
        except BaseException as e:  # reported by the assertions below
            result["error"] = e

    with open(folder / LOCK, "a") as held:  # the other process, mid-export
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        waiter = threading.Thread(target=attach)
        waiter.start()
        time.sleep(1.0)
        assert waiter.is_alive(), result
        assert sorted(p.name for p in folder.iterdir()) == [LOCK]  # it waited instead of exporting beside us
        for f in exported.iterdir():  # our export finishes: the parts, then the manifest
            shutil.copy2(f, folder / f.name)
        written = {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in folder.iterdir() if f.name != LOCK}
    waiter.join(timeout=120)
    assert not waiter.is_alive() and "error" not in result, result
    assert runtime_of(result["policy"]) == "onnx"
    now = {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in folder.iterdir() if f.name != LOCK}
    assert now == written  # nothing exported again, nothing replaced


def test_an_export_of_another_checkpoint_or_config_is_refused(exported):
    with pytest.raises(OnnxExportError, match="checkpoint"):
        attach_onnx(AtlasPolicy.from_preset("tiny"), exported)
    ablated = AtlasPolicy.from_checkpoint(DEFAULT_CHECKPOINT, ablations=["world_cond"])  # same weights
    with pytest.raises(OnnxExportError, match="config"):
        attach_onnx(ablated, exported)


def test_an_incomplete_or_altered_export_is_refused(policy, exported, tmp_path):
    folder = shutil.copytree(exported, tmp_path / "copy")
    data = bytearray((folder / "denoiser.onnx").read_bytes())
    data[-1] ^= 1
    (folder / "denoiser.onnx").write_bytes(bytes(data))
    with pytest.raises(OnnxExportError, match="sha256"):
        attach_onnx(policy, folder)
    manifest = json.loads((folder / MANIFEST).read_text())
    (folder / MANIFEST).unlink()
    with pytest.raises(OnnxExportError, match="manifest"):
        attach_onnx(policy, folder)
    manifest["format"] = "something-else"
    (folder / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(OnnxExportError, match="manifest"):
        attach_onnx(policy, folder)


def test_a_single_episodes_chunk_is_sampled_by_the_batch_one_graph(policy, exported):
    onnx_policy = attach_onnx(policy, exported)
    assert read_manifest(exported)["parts"]["sampler_1"]["batch"] == 1
    calls: dict[str, list[int]] = {"sampler": [], "sampler_1": []}
    parts = {name: onnx_policy.runtime.sessions[name] for name in ("sampler", "sampler_1")}
    runs = {name: p.session.run for name, p in parts.items()}
    for name, p in parts.items():
        p.session.run = lambda *a, _n=name, **k: (calls[_n].append(1), runs[_n](*a, **k))[1]
    try:
        g = torch.Generator().manual_seed(1)
        c = policy.config
        for batch in (1, 2, 1):
            cond = Conditions(*(torch.randn(batch, c.ego_queries, c.d_model, generator=g) for _ in range(2)))
            noise = torch.randn(batch, c.chunk_len, c.action_dim, generator=g)
            torch.testing.assert_close(onnx_policy.runtime.parts.sample(cond, noise), policy.model.sample(cond, noise),
                                       atol=1e-4, rtol=0)  # fmt: skip
    finally:
        for name, p in parts.items():
            p.session.run = runs[name]
    assert len(calls["sampler_1"]) == 2 and len(calls["sampler"]) == 1
    assert {"sampler", "sampler_1"} <= set(describe(onnx_policy)["parts"])


def test_the_sampler_graphs_hold_the_folded_cross_attentions_as_float32_constants(exported):
    import onnx

    for part in ("sampler", "sampler_1"):
        graph = onnx.load(exported / f"{part}.onnx").graph
        assert not [n for n in graph.node if n.op_type == "Einsum"], part  # the fold is not recomputed per load
        types = {i.data_type for i in graph.initializer}
        constants = [a.t for n in graph.node if n.op_type == "Constant" for a in n.attribute if a.name == "value"]
        types |= {t.data_type for t in constants}
        assert onnx.TensorProto.DOUBLE not in types, part


def test_the_dit_gelu_is_one_node_and_the_world_retrieval_uses_plain_matmuls(policy, exported):
    import onnx

    c = policy.config
    for part in ("sampler", "sampler_1"):
        ops = [n.op_type for n in onnx.load(exported / f"{part}.onnx").graph.node]
        # one Gelu per FFN of every block at every DDIM step; a decomposed tanh GELU would show Sigmoids
        assert ops.count("Gelu") >= c.dit_depth * c.ddim_steps, part
        assert ops.count("Sigmoid") < c.dit_depth * c.ddim_steps, part
    ops = [n.op_type for n in onnx.load(exported / "world_retrieval.onnx").graph.node]
    assert "Einsum" not in ops
    assert ops.count("MatMul") >= 4 * c.world_retrieval_layers  # the absorbed form's four products per layer


@pytest.fixture(scope="module")
def exported_int8(policy, tmp_path_factory):
    return export_onnx(policy, tmp_path_factory.mktemp("onnx-int8"), precision="int8")


def test_an_int8_export_quantizes_the_vision_and_backbone_blocks_only(exported, exported_int8):
    import onnx

    manifest = read_manifest(exported_int8)
    assert manifest["precision"] == "int8" and read_manifest(exported)["precision"] == "float32"
    assert {p for p, e in manifest["parts"].items() if e["precision"] == "int8"} == set(INT8_PARTS)
    for part in INT8_PARTS:
        nodes = onnx.load(exported_int8 / f"{part}.onnx").graph.node
        quantized = [n.name for n in nodes if n.op_type == "MatMulInteger"]
        assert quantized and all(q.startswith(("/vision/", "/backbone/", "/blocks.")) for q in quantized), part
        float_gemms = [n.name for n in nodes if n.op_type in ("MatMul", "Gemm")]
        assert not [n for n in float_gemms if "/blocks." in n and "/attn/MatMul" not in n], part  # weights all int8
    for part in set(PARTS) - set(INT8_PARTS):  # the retrievals and the action expert: the float32 graphs, unchanged
        assert (exported_int8 / f"{part}.onnx").read_bytes() == (exported / f"{part}.onnx").read_bytes(), part


def test_int8_perception_stays_within_a_percent_of_float32(policy, exported, exported_int8):
    f32, i8 = attach_onnx(policy, exported, precision="float32"), attach_onnx(policy, exported_int8, precision="int8")
    assert describe(i8)["precision"] == "int8" and describe(f32)["precision"] == "float32"
    specs = [make_spec(seed=1), make_spec(seed=2, instruction="stack the blocks")]
    sa, sb = f32.new_state(specs), i8.new_state(specs)
    rng = np.random.default_rng(0)
    for t in range(4):
        obs = [make_obs(rng, t), make_obs(rng, t, depth=False)]  # sensor depth, and the learned head's
        a, b = f32.step(sa, obs), i8.step(sb, obs)
        ea, eb = a.state.memory.ego.entries, b.state.memory.ego.entries
        rel = float((ea - eb).norm() / ea.norm())
        assert 1e-5 < rel < 0.02, (t, rel)  # quantized, and close
        wa, wb = a.state.memory.world, b.state.memory.world
        assert torch.equal(wa.key[0], wb.key[0])  # sensor depth: the same voxels (geometry is float32)
        np.testing.assert_allclose(b.actions[..., :6], a.actions[..., :6], atol=0.02, rtol=0)
        sa, sb = a.state, b.state


def test_an_export_of_the_other_precision_is_refused(policy, exported, exported_int8, tmp_path):
    with pytest.raises(OnnxExportError, match="float32, int8 was asked"):
        attach_onnx(policy, exported, precision="int8")
    with pytest.raises(OnnxExportError, match="int8, float32 was asked"):
        attach_onnx(policy, exported_int8, precision="float32")
    assert runtime_of(attach_onnx(policy, exported_int8)) == "onnx"  # None takes what the folder holds
    with pytest.raises(ValueError, match="precision"):
        attach_onnx(policy, exported, precision="float16")
    with pytest.raises(OnnxExportError, match="precision"):
        export_onnx(policy, tmp_path / "x", precision="float16")
    assert not (tmp_path / "x").exists()
    old = shutil.copytree(exported, tmp_path / "old")  # an export made before the field: float32
    manifest = json.loads((old / MANIFEST).read_text())
    del manifest["precision"]
    (old / MANIFEST).write_text(json.dumps(manifest))
    assert read_manifest(old)["precision"] == "float32"
    assert runtime_of(attach_onnx(policy, old, precision="float32")) == "onnx"


def test_an_int8_export_is_deterministic_and_made_by_the_command_line(policy, exported_int8, tmp_path, capsys):
    from atlasvla.model import onnx_export

    with pytest.raises(SystemExit) as done:
        onnx_export.main(["--out", str(tmp_path / "cli"), "--precision", "int8"])
    assert done.value.code == 0 and "(int8)" in capsys.readouterr().out
    for f in sorted(p.name for p in exported_int8.iterdir()):
        assert (tmp_path / "cli" / f).read_bytes() == (exported_int8 / f).read_bytes(), f
