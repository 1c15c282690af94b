"""The benchmark fixture writer (benchmarks/openvla_fixture.py): a random-weight OpenVLA-7B folder in the release's
layout. Written here at reduced depth (2 blocks per tower, 1 LLaMA layer) but full widths and the full vocabulary,
in shards of at most 300 MB (~1.2 GB, written once a run by tests/conftest.py and removed after it); the full-size
layout is checked from its plan (names, shapes, shard cuts, index and headers) without writing 15 GB."""

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save as safetensors_save

from atlasvla.model.config import get_preset
from atlasvla.model.hf_adapters import AdapterError
from atlasvla.model.openvla import INDEX, read_folder
from atlasvla.model.tokenizer import LlamaTokenizer, tokenizer_for
from tests.conftest import OPENVLA_SHARD_BYTES as MAX_SHARD  # 5 shards of the reduced release
from tests.conftest import OPENVLA_SIZES as SIZES

ROOT = Path(__file__).resolve().parents[2]
PROMPT = "In: What action should the robot take to put the red cube in the tray?\nOut:"

# sha256 of the release's files (ModelCloud/GPTQModel gptqmodel/models/ports/openvla/PROVENANCE.json): the index and
# the three shards' JSON headers depend only on names, shapes, order and the shard cuts; the small tokenizer files
# only on the token ids.
RELEASE_SHA256 = {
    INDEX: "b3a4516f74a609422002e265e542c23ddf11e54c2b781e1c0d4e23e5181f3fd0",
    "model-00001-of-00003.safetensors": "fe637d09b57fe6f5550d0c90107272fda1f79a057fafc9473134325117fa3984",
    "model-00002-of-00003.safetensors": "393f827e3a640e4e1e786fb09f53be72fd19ad3520af8bb3a01b8013edc1eb37",
    "model-00003-of-00003.safetensors": "68c8506d484f455f28490981ddae5f5ac1b026b0a2a0c89cf54755b9c2a87c0c",
    "added_tokens.json": "ab43123267b190cb7990bc9f2ae4ad32dcb7ed029fb0fccb1b4e062c6f54a2a1",
    "special_tokens_map.json": "cb90ee5cf5793aa444039af9795b00db59d3fef8942e7eca9cf1990bab370d61",
    "tokenizer_config.json": "f5f1d3ed015ebb71cf11686ff00bc8e0c25957bbf3952f95312cecc9b168fbea",
}


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(scope="module")
def fx(fixture_writer):
    return fixture_writer


@pytest.fixture(scope="module")
def written(openvla_release):
    """(folder, summary) of `write_openvla_folder(seed=0, max_shard_bytes=MAX_SHARD, **SIZES)`: the run's reduced
    release, which tests/conftest.py writes once for these tests and the paper-size ones."""
    return openvla_release


def shard_headers(folder: Path) -> dict[str, dict]:
    out = {}
    for path in sorted(folder.glob("model-*.safetensors")):
        with open(path, "rb") as f:
            n = int.from_bytes(f.read(8), "little")
            out[path.name] = json.loads(f.read(n))
    return out


def tensor_hashes(folder: Path) -> dict[str, str]:
    out = {}
    for path in sorted(folder.glob("model-*.safetensors")):
        with safe_open(str(path), framework="pt") as f:
            for k in f.keys():
                out[k] = sha256(f.get_tensor(k).view(torch.int16).numpy().tobytes())
    return out


# ---- the full-size layout, from the plan ------------------------------------------------------------------


def test_the_full_size_plan_is_the_releases_inventory_and_shard_cuts(fx):
    tensors = fx.tensor_plan()
    assert len(tensors) == fx.RELEASE_TENSORS == 982
    assert sum(fx.nbytes(s) for _, s in tensors) == fx.RELEASE_BYTES == 15_082_474_368
    shards = fx.plan_shards(tensors, 7e9)
    assert len(shards) == 3
    assert [k for k, _ in shards[0][:3]] == [
        "vision_backbone.featurizer.cls_token",
        "vision_backbone.featurizer.reg_token",
        "vision_backbone.featurizer.pos_embed",
    ]
    assert shards[0][-1][0] == "language_model.model.layers.12.mlp.gate_proj.weight"  # the release's first cut
    assert shards[1][0][0] == "language_model.model.layers.12.mlp.up_proj.weight"
    assert tensors[-1][0] == "language_model.lm_head.weight" and shards[2][-1] == tensors[-1]
    assert all(sum(fx.nbytes(s) for _, s in shard) <= 7e9 for shard in shards)


def test_the_full_size_index_and_shard_headers_are_byte_identical_to_the_releases(fx):
    tensors = fx.tensor_plan()
    shards = fx.plan_shards(tensors, fx.RELEASE_SHARD_BYTES)
    names = [fx.shard_name(i, len(shards)) for i in range(1, len(shards) + 1)]
    weight_map = {k: n for n, shard in zip(names, shards) for k, _ in shard}
    index = {"metadata": {"total_size": fx.RELEASE_BYTES}, "weight_map": dict(sorted(weight_map.items()))}
    assert sha256((json.dumps(index, indent=2, sort_keys=True) + "\n").encode()) == RELEASE_SHA256[INDEX]
    for name, shard in zip(names, shards):
        head, _ = fx.shard_header(shard)
        assert int.from_bytes(head[:8], "little") == len(head) - 8 and len(head) % 8 == 0
        assert sha256(head[8:]) == RELEASE_SHA256[name], name


def test_the_default_text_config_holds_only_the_releases_four_fields(fx):
    assert fx.config_json(32000, 32064)["text_config"] == {
        "model_type": "llama",
        "pad_token_id": 32000,
        "torch_dtype": "bfloat16",
        "vocab_size": 32064,
    }


# ---- a reduced folder, written ------------------------------------------------------------------------------


def test_the_fixture_folder_passes_the_loaders_strict_check(fx, written):
    folder, summary = written
    ov = read_folder(folder)  # every name and shape as the inventory, index == shards, config fields
    inv, _ = ov.inventory()
    assert ov.shapes == inv
    assert [t.depth for t in ov.towers] == [2, 2] and [t.width for t in ov.towers] == [1024, 1152]
    assert (ov.llm.layers, ov.llm.hidden, ov.llm.intermediate, ov.llm.vocab) == (1, 4096, 11008, 32064)
    assert summary["tensors"] == len(inv) and summary["shards"] == 5
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["text_config"] == {
        "model_type": "llama",
        "num_hidden_layers": 1,
        "pad_token_id": 32000,
        "torch_dtype": "bfloat16",
        "vocab_size": 32064,
    }
    assert cfg["pad_token_id"] == 32000 and cfg["pad_to_multiple_of"] == 64


def test_the_index_names_each_tensors_shard_and_the_total_is_the_tensor_bytes(fx, written):
    folder, summary = written
    index = json.loads((folder / INDEX).read_text())
    assert list(index["weight_map"]) == sorted(index["weight_map"])
    seen = {}
    total = 0
    for name, header in shard_headers(folder).items():
        for k, info in header.items():
            if k == "__metadata__":
                assert info == {"format": "pt"}
                continue
            assert info["dtype"] == "BF16"
            seen[k] = name
            total += info["data_offsets"][1] - info["data_offsets"][0]
    assert seen == index["weight_map"]
    assert index["metadata"]["total_size"] == total == summary["bytes"]


def test_every_shard_is_within_the_limit_and_cut_where_save_pretrained_cuts(fx, written):
    folder, summary = written
    shards = [(h, set(h) - {"__metadata__"}) for h in shard_headers(folder).values()]
    sizes = [sum(v["data_offsets"][1] - v["data_offsets"][0] for k, v in h.items() if k in n) for h, n in shards]
    assert sizes == summary["shard_bytes"] and all(s <= MAX_SHARD for s in sizes)
    order = fx.tensor_plan(**SIZES)
    planned = fx.plan_shards(order, MAX_SHARD)
    assert [{k for k, _ in p} for p in planned] == [n for _, n in shards]
    for shard, nxt in zip(planned, planned[1:]):  # each cut: the next tensor would have passed the limit
        assert sum(fx.nbytes(s) for _, s in shard) + fx.nbytes(nxt[0][1]) > MAX_SHARD
    for path in sorted(folder.glob("model-*.safetensors")):  # header + data, nothing else in the file
        with open(path, "rb") as f:
            head = 8 + int.from_bytes(f.read(8), "little")
        assert path.stat().st_size == head + sizes[int(path.name[6:11]) - 1]


def test_the_streamed_shards_hold_the_seeded_tensors(fx, written):
    folder, _ = written
    index = json.loads((folder / INDEX).read_text())["weight_map"]
    sample = [
        "vision_backbone.featurizer.blocks.1.ls2.scale_factor",
        "vision_backbone.featurizer.blocks.0.norm1.weight",
        "vision_backbone.fused_featurizer.attn_pool.kv.bias",
        "projector.fc2.weight",
        "language_model.model.embed_tokens.weight",  # several chunks
        "language_model.model.layers.0.mlp.down_proj.weight",
        "language_model.lm_head.weight",
    ]
    shapes = dict(fx.tensor_plan(**SIZES))
    for name in sample:
        with safe_open(str(folder / index[name]), framework="pt") as f:
            stored = f.get_tensor(name)
        again = fx.random_tensor(name, shapes[name], 0)
        assert stored.dtype == torch.bfloat16 and torch.equal(stored.view(torch.int16), again.view(torch.int16)), name
    with safe_open(str(folder / index[sample[0]]), framework="pt") as f:
        scale = f.get_tensor(sample[0]).float()
        norm = f.get_tensor(sample[1]).float()
    assert abs(scale.mean() - 0.5) < 0.02 and abs(norm.mean() - 1.0) < 0.02
    weight = fx.random_tensor("projector.fc2.weight", shapes["projector.fc2.weight"], 0).float()
    assert abs(weight.std() - 0.02) < 1e-3 and torch.isfinite(weight).all()


def test_a_streamed_shard_is_byte_identical_to_what_safetensors_writes(fx, written):
    folder, _ = written
    path = min(folder.glob("model-*.safetensors"), key=lambda p: p.stat().st_size)  # 4 tensors, 90 MB
    with safe_open(str(path), framework="pt") as f:
        names = list(f.keys())
    shapes = dict(fx.tensor_plan(**SIZES))
    tensors = {k: fx.random_tensor(k, shapes[k], 0) for k in names}
    assert path.read_bytes() == safetensors_save(tensors, metadata={"format": "pt"})


def test_the_same_seed_gives_identical_bytes_whatever_the_layout_and_threads(fx, written, tmp_path):
    small = dict(dino_blocks=1, siglip_blocks=1, llm_layers=0, vocab=fx.MIN_BASE + 64)  # ~250 MB
    cmd = [sys.executable, str(ROOT / "benchmarks" / "openvla_fixture.py"), "--out", str(tmp_path / "a")]
    cmd += ["--dino-blocks", "1", "--siglip-blocks", "1", "--llm-layers", "0", "--vocab", str(small["vocab"])]
    proc = subprocess.run(cmd + ["--workers", "1"], capture_output=True, text=True, timeout=300)  # the command line
    assert proc.returncode == 0, proc.stderr[-2000:]
    one = json.loads(proc.stdout)  # one line: the summary
    assert "model-00001-of-00001.safetensors" in proc.stderr and one["workers"] == 1
    hashes = tensor_hashes(tmp_path / "a")
    files = {p.name: p.read_bytes() for p in (tmp_path / "a").iterdir() if not p.name.startswith("model-")}
    shutil.rmtree(tmp_path / "a")
    two = fx.write_openvla_folder(tmp_path / "b", seed=0, max_shard_bytes=50e6, workers=2, log=None, **small)
    assert (one["shards"], two["shards"]) == (1, 5) and one["bytes"] == two["bytes"]
    assert tensor_hashes(tmp_path / "b") == hashes
    for name, data in files.items():
        if name != fx.INDEX and name != fx.MARKER:
            assert (tmp_path / "b" / name).read_bytes() == data, name
    shutil.rmtree(tmp_path / "b")
    big = tensor_hashes(written[0])  # another depth, vocabulary and shard layout: the shared tensors agree
    shared = [k for k in hashes if k in big and "embed_tokens" not in k and "lm_head" not in k]
    assert len(shared) > 30 and all(big[k] == hashes[k] for k in shared)
    other = fx.random_tensor("projector.fc3.weight", (4096, 4096), 1)
    assert not torch.equal(other, fx.random_tensor("projector.fc3.weight", (4096, 4096), 0))


# ---- the tokenizer ------------------------------------------------------------------------------------------------


def test_the_fixture_tokenizer_reads_as_llamas_with_pad_32000(fx, written):
    folder, summary = written
    tok = LlamaTokenizer.from_folder(folder, prompt="openvla")
    assert tok.pad_id == 32000 == summary["pad_id"] and tok.vocab_size == 32001 and tok.bos_id == 1
    ids = tok.full_ids("Put the red cube in the tray")
    assert ids[0] == 1 and all(0 <= i < 32000 for i in ids) and ids[-1] == tok.space_id == 259
    assert 13 in ids  # "\n" by byte fallback, as LLaMA-2
    from tokenizers import Tokenizer

    raw = Tokenizer.from_file(str(folder / "tokenizer.json"))
    assert raw.get_vocab_size(with_added_tokens=False) == 32000
    pieces = raw.encode(PROMPT, add_special_tokens=False).tokens
    assert {"▁robot", "▁action", "▁tray", "Out"} <= set(pieces)
    assert raw.decode(ids[1:-1]) == PROMPT
    assert raw.encode(PROMPT).ids == ids[:-1]  # the post-processor adds <s> as LLaMA-2's does
    assert [raw.id_to_token(i) for i in (0, 1, 2, 3, 258, 259)] == ["<unk>", "<s>", "</s>", "<0x00>", "<0xFF>", "▁"]
    assert tokenizer_for(get_preset("paper", openvla_weights=str(folder))).pad_id == 32000  # fits vocab 32064


def test_every_merge_joins_two_entries_into_an_entry(fx, written):
    model = json.loads((written[0] / "tokenizer.json").read_text())["model"]
    vocab, merges = model["vocab"], model["merges"]
    assert sorted(vocab.values()) == list(range(32000)) and len(merges) > 31000
    for merge in merges:
        left, right = merge if isinstance(merge, list) else merge.split(" ")
        assert left in vocab and right in vocab and left + right in vocab


def test_the_small_tokenizer_files_are_byte_identical_to_the_releases(written):
    for name in ("added_tokens.json", "special_tokens_map.json", "tokenizer_config.json"):
        assert sha256((written[0] / name).read_bytes()) == RELEASE_SHA256[name], name


def test_a_smaller_vocabulary_keeps_pad_below_it(fx, tmp_path):
    for vocab in (fx.MIN_BASE + 64, 1024, 32001):
        folder = tmp_path / str(vocab)
        folder.mkdir()
        pad = fx.build_tokenizer(folder, vocab)
        assert pad == min(32000, vocab - 64) < vocab
        assert LlamaTokenizer.from_folder(folder).vocab_size == pad + 1
    with pytest.raises(fx.FixtureError, match="vocab must be >="):
        fx.base_vocab(fx.MIN_BASE + 63)


# ---- refusals ---------------------------------------------------------------------------------------------------


def test_a_disk_without_room_exits_nonzero_before_writing(fx, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(fx.shutil, "disk_usage", lambda _p: SimpleNamespace(total=10**12, used=10**12, free=10**6))
    out = tmp_path / "full"
    assert fx.main(["--out", str(out), "--llm-layers", "1", "--dino-blocks", "1", "--siglip-blocks", "1"]) == 2
    err = capsys.readouterr().err
    assert "not enough disk space" in err and "GB" in err
    assert not any(out.glob("model-*")) and not (out / INDEX).exists()
    with pytest.raises(AdapterError):
        read_folder(out)


def test_a_folder_that_is_not_a_fixture_is_not_overwritten(fx, tmp_path):
    (tmp_path / "weights.bin").write_bytes(b"precious")
    with pytest.raises(fx.FixtureError, match="not empty"):
        fx.write_openvla_folder(tmp_path, dino_blocks=1, siglip_blocks=1, llm_layers=0, vocab=1024, log=None)
    assert (tmp_path / "weights.bin").read_bytes() == b"precious" and not (tmp_path / "config.json").exists()
