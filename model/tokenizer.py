"""Instruction text -> token ids for the backbone (config fields `tokenizer`, `prompt`, `max_text_tokens`).

- `ByteTokenizer` (`tiny`): UTF-8 bytes b -> id b, BOS / EOS / PAD = 256 / 257 / 258. The text keeps at most
  `max_text_tokens - 2` bytes (BOS and EOS take two).
- `LlamaTokenizer` (`paper`): the LLaMA-2 SentencePiece vocabulary of a local weights folder
  (`openvla_weights`, else `backbone_weights`), read from `tokenizer.json` with the `tokenizers` package, or from
  `tokenizer.model` with `sentencepiece` when that is installed. Ids as LLaMA has them: `<unk>` 0, `<s>` 1,
  `</s>` 2, byte fallback `<0x00>`.. at 3.., OpenVLA's `<PAD>` 32000. The sequence is `<s>` + the prompt; no `</s>`
  (OpenVLA's inference input has none either).

Prompts (`prompt`): "raw" is the instruction as given; "openvla" is OpenVLA's
`In: What action should the robot take to {instruction.lower()}?\\nOut:` followed by the "▁" token, which
OpenVLA's `predict_action` appends when the prompt does not already end with it (training saw "Out: " there).

A text longer than `max_text_tokens` keeps the template and as much of the instruction as fits; `cut_message`
says what was dropped (the policy logs it). Ids are padded to exactly `max_text_tokens` columns so that the
states of episodes tokenized apart stack into one batch; the backbone trims columns no row uses.
"""

from __future__ import annotations

import functools
import json
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, Callable

import torch

from .config import AtlasConfig

BOS, EOS, PAD = 256, 257, 258  # the byte tokenizer's specials

OPENVLA_PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model")


class TokenizerError(ValueError):
    """No tokenizer could be read for a config, or it does not fit the model's vocabulary."""


def apply_prompt(instruction: str, prompt: str) -> str:
    """The text the tokenizer encodes for `instruction` under the config's `prompt`."""
    if prompt == "raw":
        return instruction
    if prompt == "openvla":
        return OPENVLA_PROMPT.format(instruction=instruction.lower())
    raise TokenizerError(f"unknown prompt {prompt!r}; choose 'raw' or 'openvla'")


class TextTokenizer(ABC):
    """Instruction -> ids (at most `max_len`, specials included); batched and padded by `batch`."""

    pad_id: int
    vocab_size: int  # ids it can produce are < vocab_size

    def __init__(self, prompt: str = "raw") -> None:
        apply_prompt("", prompt)  # refuses an unknown prompt now
        self.prompt = prompt

    @abstractmethod
    def full_ids(self, instruction: str) -> list[int]:
        """Every id of the instruction's prompt, specials included, uncut."""

    @abstractmethod
    def encode(self, instruction: str, max_len: int) -> list[int]:
        """The ids the model reads: `full_ids`, cut to `max_len` if longer (see the module docstring)."""

    @abstractmethod
    def cut_message(self, instruction: str, max_len: int) -> str | None:
        """None if the instruction fits in `max_len` tokens, else one line on what the model sees of it."""

    def batch(self, instructions: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (ids int64 [B, max_len] padded with `pad_id`, mask bool [B, max_len], True on real tokens)."""
        ids = torch.full((len(instructions), max_len), self.pad_id, dtype=torch.long)
        mask = torch.zeros(len(instructions), max_len, dtype=torch.bool)
        for i, text in enumerate(instructions):
            row = self.encode(text, max_len)
            ids[i, : len(row)] = torch.tensor(row, dtype=torch.long)
            mask[i, : len(row)] = True
        return ids, mask


class ByteTokenizer(TextTokenizer):
    """UTF-8 bytes + BOS/EOS; the ids and the cut of `tiny` (see the module docstring)."""

    pad_id = PAD
    vocab_size = 259

    @staticmethod
    def text_limit(max_len: int) -> int:
        """How many UTF-8 bytes of the prompt fit in max_len tokens (BOS and EOS take two)."""
        return max_len - 2

    def full_ids(self, instruction: str) -> list[int]:
        return [BOS] + list(apply_prompt(instruction, self.prompt).encode("utf-8")) + [EOS]

    def encode(self, instruction: str, max_len: int) -> list[int]:
        raw = apply_prompt(instruction, self.prompt).encode("utf-8")
        return [BOS] + list(raw[: self.text_limit(max_len)]) + [EOS]

    def cut_message(self, instruction: str, max_len: int) -> str | None:
        raw, limit = apply_prompt(instruction, self.prompt).encode("utf-8"), self.text_limit(max_len)
        if len(raw) <= limit:
            return None
        return (
            f"instruction of {len(raw)} bytes is longer than this model reads (max_text_tokens {max_len}: "
            f"{limit} bytes); it sees only {raw[:limit].decode('utf-8', 'ignore')!r}"
        )


class LlamaTokenizer(TextTokenizer):
    """LLaMA-2's vocabulary from a local folder (`from_folder`); `<s>` + prompt, cut inside the instruction."""

    def __init__(
        self,
        encode_fn: Callable[[str], list[int]],
        token_id: Callable[[str], int | None],
        vocab_size: int,
        prompt: str = "raw",
        source: str = "",
    ) -> None:
        super().__init__(prompt)
        self._encode = encode_fn
        self.source = source
        self.vocab_size = vocab_size
        bos = token_id("<s>")
        if bos is None:
            raise TokenizerError(f"{source}: the vocabulary has no '<s>' token")
        self.bos_id = bos
        pad = token_id("<PAD>")
        self.pad_id = pad if pad is not None else (token_id("<unk>") or 0)  # masked out: any valid id
        self.space_id = token_id("▁")  # U+2581, OpenVLA's trailing "▁" (29871 in LLaMA-2)
        if prompt == "openvla" and self.space_id is None:
            raise TokenizerError(f"{source}: the vocabulary has no '▁' token, which OpenVLA's prompt ends with")

    @classmethod
    def from_folder(cls, folder: str | Path, prompt: str = "raw") -> "LlamaTokenizer":
        """`folder`/tokenizer.json (tokenizers), else `folder`/tokenizer.model (sentencepiece, if installed)."""
        folder = Path(folder)
        tj, tm = folder / "tokenizer.json", folder / "tokenizer.model"
        if tj.is_file():
            from tokenizers import Tokenizer

            tok = Tokenizer.from_file(str(tj))
            return cls(
                lambda s: list(tok.encode(s, add_special_tokens=False).ids),
                tok.token_to_id,
                tok.get_vocab_size(with_added_tokens=True),
                prompt,
                str(tj),
            )
        if tm.is_file():
            try:
                import sentencepiece
            except ImportError as e:
                raise TokenizerError(
                    f"{folder} has tokenizer.model but no tokenizer.json; reading it needs the sentencepiece "
                    "package (pip install sentencepiece), or put the folder's tokenizer.json beside it"
                ) from e
            sp = sentencepiece.SentencePieceProcessor(model_file=str(tm))
            added = _added_tokens(folder)
            n = int(sp.get_piece_size())

            def piece(p: str) -> int | None:
                if p in added:
                    return added[p]
                i = int(sp.piece_to_id(p))
                return None if i == sp.unk_id() and p != "<unk>" else i

            return cls(
                lambda s: [int(i) for i in sp.encode(s)],
                piece,
                max([n] + [i + 1 for i in added.values()]),
                prompt,
                str(tm),
            )
        raise TokenizerError(f"{folder} has neither {TOKENIZER_FILES[0]} nor {TOKENIZER_FILES[1]}")

    def _ids(self, instruction: str) -> list[int]:
        ids = [self.bos_id] + self._encode(apply_prompt(instruction, self.prompt))
        if self.prompt == "openvla" and self.space_id is not None and ids[-1] != self.space_id:
            ids.append(self.space_id)
        return ids

    def full_ids(self, instruction: str) -> list[int]:
        return self._ids(instruction)

    def _kept_chars(self, instruction: str, max_len: int) -> int:
        """The longest prefix of the instruction (in characters) whose prompt fits in max_len tokens."""
        lo, hi = 0, len(instruction)  # ids(prefix of lo chars) fits (or lo = 0); the whole does not
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if len(self._ids(instruction[:mid])) <= max_len:
                lo = mid
            else:
                hi = mid - 1
        return lo

    def encode(self, instruction: str, max_len: int) -> list[int]:
        ids = self._ids(instruction)
        if len(ids) <= max_len:
            return ids
        ids = self._ids(instruction[: self._kept_chars(instruction, max_len)])
        return ids[:max_len]  # only a template longer than the context itself is cut here

    def cut_message(self, instruction: str, max_len: int) -> str | None:
        n = len(self._ids(instruction))
        if n <= max_len:
            return None
        kept = instruction[: self._kept_chars(instruction, max_len)]
        return (
            f"instruction of {len(instruction)} characters is {n} tokens with its prompt, longer than this model "
            f"reads (max_text_tokens {max_len}); it sees its first {len(kept)} characters, up to ...{kept[-40:]!r}"
        )


def _added_tokens(folder: Path) -> dict[str, int]:
    """added_tokens.json of a Hugging Face tokenizer folder ({} if absent), e.g. OpenVLA's {"<PAD>": 32000}."""
    path = folder / "added_tokens.json"
    if not path.is_file():
        return {}
    data: Any = json.loads(path.read_text())
    return {str(k): int(v) for k, v in data.items()} if isinstance(data, dict) else {}


def tokenizer_folder(cfg: AtlasConfig) -> str:
    """Where a "llama" tokenizer's files are: `openvla_weights`, else `backbone_weights` ("" if neither)."""
    return cfg.openvla_weights or cfg.backbone_weights


def tokenizer_for(cfg: AtlasConfig) -> TextTokenizer:
    """The tokenizer `cfg` names (cached per folder and prompt). TokenizerError if its files are missing or its
    ids do not fit the embedding table (`vocab_size`)."""
    return _cached(cfg.tokenizer, cfg.prompt, tokenizer_folder(cfg) if cfg.tokenizer == "llama" else "", cfg.vocab_size)


@functools.lru_cache(maxsize=16)
def _cached(kind: str, prompt: str, folder: str, vocab_size: int) -> TextTokenizer:
    tok: TextTokenizer
    if kind == "bytes":
        tok = ByteTokenizer(prompt)
    elif kind == "llama":
        if not folder:
            raise TokenizerError(
                "tokenizer 'llama' reads tokenizer.json (or tokenizer.model) from openvla_weights or "
                "backbone_weights, and neither is set (a model with random weights can use tokenizer=bytes)"
            )
        tok = LlamaTokenizer.from_folder(folder, prompt)
    else:
        raise TokenizerError(f"unknown tokenizer {kind!r}; choose 'bytes' or 'llama'")
    if tok.vocab_size > vocab_size:
        raise TokenizerError(f"the tokenizer has {tok.vocab_size} ids but the model's vocab_size is {vocab_size}")
    return tok
