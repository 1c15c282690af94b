"""Instruction tokenization: `tiny` keeps its byte ids; the paper preset reads the LLaMA tokenizer of its OpenVLA
folder (a real byte-fallback BPE tokenizer.json built by tests/model/openvla_layout.py), with OpenVLA's prompt, up
to the LLM's context, and says when it cuts."""

import importlib.util
import logging

import pytest
import torch

from atlasvla.model.backbone import tokenize
from atlasvla.model.config import get_preset
from atlasvla.model.policy import AtlasPolicy, _warn_if_cut
from atlasvla.model.tokenizer import ByteTokenizer, LlamaTokenizer, TokenizerError, tokenizer_for

from . import openvla_layout as ov
from .conftest import make_spec


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return ov.write_openvla(tmp_path_factory.mktemp("openvla") / "openvla-7b")


@pytest.fixture(scope="module")
def policy(release):
    return AtlasPolicy.from_preset("paper", seed=0, **ov.tiny_overrides(release))


def test_tiny_tokenizes_bytes_exactly_as_before():
    text = "put the red cube in the tray"
    ids, mask = tokenizer_for(get_preset("tiny")).batch([text, "é" * 30], 48)
    row = [256] + list(text.encode()) + [257]
    assert ids[0].tolist() == row + [258] * (48 - len(row))
    assert mask[0].tolist() == [True] * len(row) + [False] * (48 - len(row))
    assert ids[1].tolist() == [256] + list(("é" * 30).encode())[:46] + [257]  # 46 bytes kept
    old_ids, old_mask = tokenize([text, "é" * 30], 48)
    assert torch.equal(ids, old_ids) and torch.equal(mask, old_mask)
    assert isinstance(tokenizer_for(get_preset("tiny")), ByteTokenizer)


def test_openvlas_prompt_is_bos_then_the_prompt_then_the_space_token(release):
    tok = LlamaTokenizer.from_folder(release, prompt="openvla")
    from tokenizers import Tokenizer

    raw = Tokenizer.from_file(str(release / "tokenizer.json"))
    ids = tok.encode("Put The Red Cube", 100)
    body = raw.encode("In: What action should the robot take to put the red cube?\nOut:", add_special_tokens=False)
    assert ids == [1] + body.ids + [259]  # <s> ... "▁"
    assert raw.id_to_token(13) == "<0x0A>" and 13 in ids  # "\n" by byte fallback, as in LLaMA-2


def test_a_long_instruction_is_read_up_to_the_llms_context(policy, caplog):
    cfg = policy.config
    assert cfg.max_text_tokens == 2048 - 256 - 256 - 1 - 4  # the LLM's context less image, world, proprio, queries
    tok = tokenizer_for(cfg)
    long = "fix the jaw " * 120  # ~ 1200 tokens: letters outside the vocabulary fall back to bytes
    n = len(tok.full_ids(long))
    assert 64 < n <= cfg.max_text_tokens
    _warn_if_cut.cache_clear()
    with caplog.at_level(logging.WARNING, logger="atlasvla.model.policy"):
        state = policy.new_state([make_spec(size=224, instruction=long)])
    assert int(state.text_mask[0].sum()) == n and not caplog.records  # all of it, and nothing said


def test_an_instruction_past_the_context_keeps_the_prompt_and_the_cut_is_logged_once(policy, caplog):
    cfg = policy.config
    tok = tokenizer_for(cfg)
    longer = "fix the jaw " * 200
    full = tok.full_ids(longer)
    assert len(full) > cfg.max_text_tokens
    _warn_if_cut.cache_clear()
    with caplog.at_level(logging.WARNING, logger="atlasvla.model.policy"):
        state = policy.new_state([make_spec(size=224, instruction=longer)])
        policy.new_state([make_spec(size=224, instruction=longer)])  # the same instruction again: said once
    kept = state.text_ids[0][state.text_mask[0]].tolist()
    assert len(kept) <= cfg.max_text_tokens and len(kept) > cfg.max_text_tokens - 8
    assert kept[0] == 1 and kept[-5:] == full[-5:]  # BOS, and the prompt's end "?\nOut:" + "▁" survive the cut
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and f"max_text_tokens {cfg.max_text_tokens}" in msgs[0] and "sees its first" in msgs[0]


def test_a_folder_without_a_readable_tokenizer_is_named(tmp_path):
    with pytest.raises(TokenizerError, match="tokenizer.json"):
        LlamaTokenizer.from_folder(tmp_path)
    if importlib.util.find_spec("sentencepiece") is None:  # without it, tokenizer.model alone is named
        (tmp_path / "tokenizer.model").write_bytes(b"\x00")
        with pytest.raises(TokenizerError, match="tokenizer.model.*sentencepiece"):
            LlamaTokenizer.from_folder(tmp_path)


def test_the_llama_tokenizer_of_a_model_without_weights_says_where_it_looks():
    with pytest.raises(TokenizerError, match="openvla_weights or backbone_weights"):
        tokenizer_for(get_preset("paper"))
    assert isinstance(tokenizer_for(get_preset("paper", tokenizer="bytes")), ByteTokenizer)


def test_a_tokenizer_larger_than_the_embedding_table_is_refused(release):
    with pytest.raises(TokenizerError, match="vocab_size"):
        tokenizer_for(get_preset("paper", **{**ov.tiny_overrides(release), "vocab_size": 300}))
