"""The `paper` preset at full width and reduced depth, on the product path: OpenVLA's release layout with 2 blocks
per tower and 1 LLaMA layer (benchmarks/openvla_fixture.py, ~1.2 GB of bfloat16, written once a run by
tests/conftest.py), built on the meta device and loaded shard by shard into bfloat16, saved as a standalone sharded
checkpoint, exported, and loaded again without the OpenVLA folder. The full-size run is
benchmarks/bench_paper_cpu.py (docs/research-log.md)."""

import json
import shutil

import numpy as np
import pytest
import torch

from atlasvla.model.checkpoint import INDEX, RECORD_DIR, export_checkpoint, read_config
from atlasvla.model.network import COMPUTE_MODULES
from atlasvla.model.openvla import RECORD, our_name
from atlasvla.model.policy import AtlasPolicy
from atlasvla.model.safetensors_io import read_header, read_tensors
from tests.tooling import linked_copy

from .conftest import make_obs, make_spec

pytestmark = pytest.mark.slow(seconds=103)


@pytest.fixture(scope="module")
def release(openvla_release, tmp_path_factory):
    """The run's reduced release (tests/conftest.py), as links of our own: a test below moves it."""
    folder = linked_copy(openvla_release[0], tmp_path_factory.mktemp("paper") / "openvla-7b")
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def policy(release):
    return AtlasPolicy.from_preset("paper", seed=0, precision="bfloat16", openvla_weights=str(release))


def _steps(policy, n=2):
    rng = np.random.default_rng(0)
    state = policy.new_state([make_spec(1, size=224)])
    outs = []
    with torch.inference_mode():
        for t in range(n):
            out = policy.step(state, [make_obs(rng, t, size=224)])
            state = out.state
            outs.append(out)
    return outs


def test_openvla_weights_load_into_bfloat16_as_stored_with_our_modules_in_bfloat16_and_float32(release, policy):
    state = policy.model.state_dict()
    index = json.loads((release / INDEX).read_text())["weight_map"]
    used = {k for k in index if not k.startswith("language_model.lm_head")}  # the LM head decodes no tokens here
    seen = 0
    for shard in sorted(set(index.values())):
        header = read_header(release / shard)
        for name, t in read_tensors(header, {k: None for k in header.entries if k in used}):
            ours = our_name(name)
            if ours in state:
                assert state[ours].dtype == torch.bfloat16 and torch.equal(state[ours], t), name  # bit for bit
                seen += 1
    assert seen == sum(k.split(".")[0] in ("vision", "vis_proj", "backbone") for k in state)
    for name, t in state.items():
        if t.is_floating_point():
            want = torch.bfloat16 if name.split(".")[0] in COMPUTE_MODULES else torch.float32
            assert t.dtype == want, name
    assert not any(t.is_meta for t in state.values())
    assert policy.precision == "bfloat16"


def test_a_paper_step_at_full_width_gives_a_finite_chunk_with_float32_memories(policy):
    out = _steps(policy, 2)[-1]
    assert out.actions.shape == (1, 16, 7) and np.isfinite(out.actions).all()
    world, ego = out.state.memory.world, out.state.memory.ego
    assert world.feat.dtype == torch.float32 and world.feat.shape[-1] == 4096
    assert ego.entries.dtype == torch.float32 and world.centroid.dtype == torch.float32
    assert int(out.world_tokens[0]) > 0 and int(out.ego_entries[0]) == 2


def test_a_saved_paper_checkpoint_is_sharded_and_loads_alone_with_the_same_actions(release, policy, tmp_path):
    ckpt = policy.save(tmp_path / "ckpt")  # shards of at most 5 GB: one at this size
    names = sorted(p.name for p in ckpt.glob("model-*.safetensors"))
    assert names and not (ckpt / "model.safetensors").exists() and (ckpt / INDEX).is_file()
    assert json.loads((ckpt / "config.json").read_text())["openvla_weights"] == RECORD_DIR
    record = ckpt / RECORD_DIR
    assert (
        (record / RECORD).is_file() and (record / "tokenizer.json").is_file() and not list(record.glob("*.safetensors"))
    )
    total = sum(x.nbytes for n in names for x in read_header(ckpt / n).entries.values())
    assert total == policy.weight_bytes  # every tensor, stored as served

    want = _steps(policy)  # before the move: `policy` reads its tokenizer from the OpenVLA folder
    moved = tmp_path / "elsewhere"
    shutil.move(str(release), moved)  # the checkpoint must not need the OpenVLA folder
    try:
        again = AtlasPolicy.from_checkpoint(ckpt, precision="bfloat16")
        a, b = policy.model.state_dict(), again.model.state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
        for x, y in zip(want, _steps(again)):
            np.testing.assert_array_equal(x.actions, y.actions)
        cfg, _ = read_config(ckpt)
        assert cfg.openvla_weights == str(ckpt / RECORD_DIR)
        del again, b  # one reloaded copy at a time (~4 GB each)

        small = export_checkpoint(ckpt, tmp_path / "shipped", shard_bytes=400_000_000)  # bfloat16, in shards
        shards = sorted(small.glob("model-*.safetensors"))
        assert len(shards) >= 3 and all(p.stat().st_size <= 400_000_000 + 1_000_000 for p in shards)
        seen = set()  # already in the served dtypes: exported unchanged, tensor by tensor (read from the shards)
        for shard in shards:
            header = read_header(shard)
            for name, t in read_tensors(header, {k: None for k in header.entries}):
                assert t.dtype == a[name].dtype and torch.equal(t, a[name]), name
                seen.add(name)
        assert seen == set(a)
    finally:
        shutil.move(str(moved), release)


def test_a_paper_checkpoint_missing_a_shard_is_refused_by_name(policy, tmp_path):
    from atlasvla.model.checkpoint import CheckpointError, write_shards

    folder = tmp_path / "ckpt"
    folder.mkdir()
    state = {k: v for k, v in list(policy.model.state_dict().items())[:40]}
    write_shards(folder, state, 50_000_000, {"format": "atlasvla"})
    shards = sorted(folder.glob("model-*.safetensors"))
    assert len(shards) >= 2
    (folder / "config.json").write_text(policy.config.to_json())
    (folder / "normalization.json").write_text(json.dumps(policy.stats.to_dict()))
    shards[-1].unlink()
    with pytest.raises(CheckpointError, match=shards[-1].name):
        read_config(folder)
