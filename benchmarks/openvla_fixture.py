"""A full-size OpenVLA-7B folder in the published release layout, with random weights, for benchmarks.

    python benchmarks/openvla_fixture.py --out DIR [--seed 0] [--dino-blocks 24] [--siglip-blocks 27]
        [--llm-layers 32] [--vocab 32064] [--max-shard-gb 7] [--workers N]

Progress goes to stderr, a one-line JSON summary to stdout; exit 2 with a message when the disk lacks room, the
sizes are invalid, or DIR is neither new, empty nor a previous fixture (a fixture folder holds `.openvla_fixture.json`
and may be rewritten; the index is written last, so a folder whose write was cut off is refused by the loader).

The defaults are the release (`openvla/openvla-7b`, ../shared/reference/openvla/FACTS.md): 982 bfloat16 tensors,
15,082,474,368 bytes, in `model-0000{1,2,3}-of-00003.safetensors` + `model.safetensors.index.json`, with the
release's config.json fields and tokenizer files. Reduced depths (tower blocks, LLaMA layers) and a smaller
vocabulary give a smaller folder of the same layout; the widths are always the release's.

What is the release's and what is not:

- Tensor names and shapes: `atlasvla.model.openvla.inventory`, in the order the release's `save_pretrained`
  walked them (module registration: vision_backbone -> projector -> language_model, lm_head last; inside a timm
  block norm1, attn, ls1, norm2, mlp, ls2; inside a LLaMA layer q, k, v, o, gate, up, down, the two norms).
- Shards: cut as transformers 4.40's `shard_checkpoint` cuts with `max_shard_size="7GB"` (7 * 10^9 bytes of
  tensor data, headers not counted): a tensor opens a new shard when it would take the current one past the
  limit. For the defaults that gives the release's 3 shards: cuts after layer 12's `mlp.gate_proj` and after
  layer 29's `mlp.up_proj`. The default index is byte-identical to the release's (sha256 b3a4516f...), and so are
  the three shard headers (the sha256 in GPTQModel's PROVENANCE.json; tests/model/test_openvla_fixture.py).
- Each shard is what `safetensors.torch.save_file(..., metadata={"format": "pt"})` writes: an 8-byte
  little-endian header length, the compact JSON header (`__metadata__` first, then the tensors in data order,
  i.e. sorted by name) padded with spaces to a multiple of 8, then the tensors' bytes. It is written streaming:
  the header is computed from the shapes, then the tensors' bytes in 16 MiB chunks drawn by a few threads just
  ahead of the writer, so memory holds a few chunks (~100-300 MB with torch), never a tensor or a shard.
- added_tokens.json, special_tokens_map.json and tokenizer_config.json are byte-identical to the release's (their
  published sizes 21 / 552 / 1192 bytes and sha256 match). config.json has the release's fields, with one
  made-up `norm_stats` dataset (the real statistics were not seen). tokenizer.json is a LLaMA-2-like byte-fallback
  BPE built here with `tokenizers`: `<unk>` 0, `<s>` 1, `</s>` 2, `<0x00>`..`<0xFF>` 3..258 (so "\\n" is 13),
  "▁" 259 (LLaMA-2 has it at 29871), real merges up to 32000 entries, `<PAD>` 32000. Not LLaMA-2's merges.
- Weights are random (see `distribution`), each 16 MiB chunk of a tensor from a generator seeded by (seed, tensor
  name, chunk index): the same seed gives the same bytes whatever the folder's other sizes, the shard layout, the
  order of writing or the number of threads; `random_tensor` regenerates any one tensor.

`write_openvla_folder` is the entry point for code; importing this module does nothing.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import os
import re
import shutil
import struct
import sys
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import torch

from atlasvla.model.openvla import INDEX, PAPER_LLM, PAPER_TOWERS, inventory

RELEASE = dict(dino_blocks=24, siglip_blocks=27, llm_layers=32, vocab=32064)
RELEASE_TENSORS, RELEASE_BYTES = 982, 15_082_474_368
RELEASE_SHARD_BYTES = 7e9  # the converter's max_shard_size="7GB" (transformers: 7 * 10**9)
BASE_VOCAB, PAD_MULTIPLE = 32000, 64  # LLaMA-2's vocabulary; <PAD> = 32000 and the embedding padded to 32064
LLAMA_LAYERS = 32  # LlamaConfig's default num_hidden_layers, left out of the release's text_config
OPENVLA_PROMPT = "In: What action should the robot take to put the red cube in the tray?\nOut:"
MARKER = ".openvla_fixture.json"  # written first: a folder holding it is a fixture a later run may overwrite
SHARD_RE = re.compile(r"model-\d{5}-of-\d{5}\.safetensors(\.partial)?$")
TOKENIZER_FILES = ("tokenizer.json", "added_tokens.json", "special_tokens_map.json", "tokenizer_config.json")
OWN_FILES = ("config.json", "generation_config.json", INDEX, MARKER) + TOKENIZER_FILES
BF16 = 2  # bytes per element

Shape = tuple[int, ...]
Log = Callable[[str], None]


class FixtureError(RuntimeError):
    """The folder cannot be written as asked (arguments, disk space, a folder that is not ours)."""


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---- tensors: names, order, shards --------------------------------------------------------------------

# The order of a timm ViT block's and a HF LLaMA decoder layer's tensors in their state_dict (registration order),
# which `inventory` does not keep; everything outside the blocks is in registration order there already.
_BLOCK_ORDER = (
    "norm1.weight",
    "norm1.bias",
    "attn.qkv.weight",
    "attn.qkv.bias",
    "attn.proj.weight",
    "attn.proj.bias",
    "ls1.scale_factor",
    "norm2.weight",
    "norm2.bias",
    "mlp.fc1.weight",
    "mlp.fc1.bias",
    "mlp.fc2.weight",
    "mlp.fc2.bias",
    "ls2.scale_factor",
)
_LAYER_ORDER = (
    "self_attn.q_proj.weight",
    "self_attn.k_proj.weight",
    "self_attn.v_proj.weight",
    "self_attn.o_proj.weight",
    "mlp.gate_proj.weight",
    "mlp.up_proj.weight",
    "mlp.down_proj.weight",
    "input_layernorm.weight",
    "post_attention_layernorm.weight",
)
_IN_BLOCK = re.compile(r"^(.*\.(blocks|layers)\.\d+\.)(.+)$")


def specs(dino_blocks: int, siglip_blocks: int, llm_layers: int, vocab: int) -> tuple[tuple, Any]:
    """The release's towers and LLaMA with these depths and vocabulary (widths unchanged)."""
    for name, n, low in (("dino_blocks", dino_blocks, 1), ("siglip_blocks", siglip_blocks, 1)):
        if n < low:
            raise FixtureError(f"{name} must be >= {low}, got {n}")
    if llm_layers < 0:
        raise FixtureError(f"llm_layers must be >= 0, got {llm_layers}")
    dino, siglip = PAPER_TOWERS
    towers = (replace(dino, depth=dino_blocks), replace(siglip, depth=siglip_blocks))
    return towers, replace(PAPER_LLM, layers=llm_layers, vocab=vocab)


def release_order(inv: dict[str, Shape]) -> list[tuple[str, Shape]]:
    """`inventory`'s tensors in the release's (state_dict) order: each block's / layer's tensors re-ranked."""
    out: list[tuple[str, Shape]] = []
    group: list[tuple[str, Shape]] = []
    group_prefix = ""

    def flush() -> None:
        table = _BLOCK_ORDER if ".blocks." in group_prefix else _LAYER_ORDER
        out.extend(sorted(group, key=lambda kv: table.index(kv[0][len(group_prefix) :])))
        group.clear()

    for name, shape in inv.items():
        m = _IN_BLOCK.match(name)
        prefix = m.group(1) if m else ""
        if group and prefix != group_prefix:
            flush()
        if m:
            group_prefix = prefix
            group.append((name, shape))
        else:
            out.append((name, shape))
    if group:
        flush()
    assert [k for k, _ in sorted(out)] == sorted(inv), "release_order lost or duplicated a tensor"
    return out


def tensor_plan(
    dino_blocks: int = 24, siglip_blocks: int = 27, llm_layers: int = 32, vocab: int = 32064
) -> list[tuple[str, Shape]]:
    """Every tensor (name, shape) of a folder of these sizes, in the release's order."""
    towers, llm = specs(dino_blocks, siglip_blocks, llm_layers, vocab)
    inv, _ = inventory(towers, llm)
    return release_order(inv)


def numel(shape: Shape) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


def nbytes(shape: Shape) -> int:
    return BF16 * numel(shape)


def plan_shards(tensors: list[tuple[str, Shape]], max_shard_bytes: float) -> list[list[tuple[str, Shape]]]:
    """transformers' `shard_checkpoint`: in order, a tensor starts a new shard when it would take the current one
    (if not empty) past max_shard_bytes of tensor data. A tensor larger than the limit gets a shard of its own."""
    if max_shard_bytes <= 0:
        raise FixtureError(f"max_shard_bytes must be > 0, got {max_shard_bytes}")
    shards: list[list[tuple[str, Shape]]] = [[]]
    size = 0
    for name, shape in tensors:
        n = nbytes(shape)
        if shards[-1] and size + n > max_shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append((name, shape))
        size += n
    return shards


def shard_name(i: int, n: int) -> str:
    return f"model-{i:05d}-of-{n:05d}.safetensors"


# ---- random weights -----------------------------------------------------------------------------------------

_NORM_WEIGHT = re.compile(r"(^|\.)(norm\d?|\w*layernorm)\.weight$")
CHUNK = 1 << 23  # elements per independently seeded piece of a tensor (16 MiB of bfloat16)


def tensor_seed(seed: int, name: str, chunk: int = 0) -> int:
    """A 63-bit generator seed for one chunk of tensor `name`: independent of the tensor's place in the folder, the
    folder's other sizes, the order of writing and the number of threads."""
    return int.from_bytes(hashlib.sha256(f"{seed}/{name}/{chunk}".encode()).digest()[:8], "little") >> 1


def distribution(name: str) -> tuple[float, float]:
    """(mean, std) of the normal distribution tensor `name` is drawn from.

    Norm weights ~ 1 +- 0.1 and DINOv2's LayerScale `scale_factor` ~ 0.5 +- 0.1 (large enough that each block
    shows; the trained 1e-5 init would hide them); everything else (linear and conv weights, biases, embeddings,
    positions, class / register / latent tokens) N(0, 0.02): the std timm and Hugging Face (LlamaConfig's
    initializer_range) initialise these models with. With pre-norm blocks that keeps the networks numerically
    sane at full size: a 4096-wide projection of a normed input has std ~ 0.02 * sqrt(4096) ~ 1.3, each layer
    adds a few units to the residual stream, so 32 LLaMA layers end well inside bfloat16's range (no inf / nan),
    where a wider std (e.g. the tiny test writer's 0.08) compounds through the SwiGLU MLPs."""
    if name.endswith("scale_factor"):
        return 0.5, 0.1
    if _NORM_WEIGHT.search(name):
        return 1.0, 0.1
    return 0.0, 0.02


def chunk_count(shape: Shape) -> int:
    return -(-numel(shape) // CHUNK)


def random_chunk(name: str, shape: Shape, seed: int, j: int) -> torch.Tensor:
    """Elements [j * CHUNK, (j + 1) * CHUNK) of the flattened tensor `name`, bfloat16, from their own generator."""
    n = min(CHUNK, numel(shape) - j * CHUNK)
    mean, std = distribution(name)
    g = torch.Generator().manual_seed(tensor_seed(seed, name, j))
    return torch.empty(n, dtype=torch.bfloat16).normal_(mean, std, generator=g)


def random_tensor(name: str, shape: Shape, seed: int) -> torch.Tensor:
    """The fixture's bfloat16 tensor `name` (the same for the same seed, name and shape): its chunks in order."""
    parts = [random_chunk(name, shape, seed, j) for j in range(chunk_count(shape))]
    return (torch.cat(parts) if parts else torch.empty(0, dtype=torch.bfloat16)).view(shape)


# ---- safetensors, streaming ---------------------------------------------------------------------------------


def shard_header(entries: list[tuple[str, Shape]]) -> tuple[bytes, list[tuple[str, Shape]]]:
    """(the file's first bytes: 8-byte length + padded JSON header, the tensors in data order), as safetensors
    writes them: data sorted by name (one dtype), header JSON compact with `__metadata__` first."""
    order = sorted(entries)
    header: dict[str, Any] = {"__metadata__": {"format": "pt"}}
    offset = 0
    for name, shape in order:
        n = nbytes(shape)
        header[name] = {"dtype": "BF16", "shape": list(shape), "data_offsets": [offset, offset + n]}
        offset += n
    raw = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    raw += b" " * (-len(raw) % 8)
    return struct.pack("<Q", len(raw)) + raw, order


def write_shard(
    path: Path,
    entries: list[tuple[str, Shape]],
    seed: int,
    pool: ThreadPoolExecutor,
    ahead: int = 4,
    log: Log | None = None,
) -> int:
    """Write one shard streaming (to `path`.partial, renamed when complete); returns its tensor bytes.

    The header first, from the shapes; then the tensors' chunks, drawn by `pool` at most `ahead` chunks ahead of
    the writer (torch releases the GIL while it draws) and written in order: memory holds `ahead` chunks of 16 MiB,
    never a shard."""
    if sys.byteorder != "little":
        raise FixtureError("safetensors stores little-endian data; this writer assumes a little-endian machine")
    head, order = shard_header(entries)
    jobs = iter([(name, shape, j) for name, shape in order for j in range(chunk_count(shape))])
    pending: deque[Future[torch.Tensor]] = deque()

    def submit() -> None:
        job = next(jobs, None)
        if job is not None:
            pending.append(pool.submit(random_chunk, job[0], job[1], seed, job[2]))

    total, done, last = sum(nbytes(s) for _, s in order), 0, time.monotonic()
    tmp = path.with_name(path.name + ".partial")
    try:
        with open(tmp, "wb") as f:
            f.write(head)
            for _ in range(max(1, ahead)):
                submit()
            while pending:
                t = pending.popleft().result()
                submit()
                f.write(t.view(torch.int16).numpy().data)  # the bf16 bytes as they are (numpy has no bfloat16)
                done += 2 * t.numel()
                if log is not None and time.monotonic() - last > 10:
                    last = time.monotonic()
                    log(f"  {path.name}: {done / 1e9:.2f} / {total / 1e9:.2f} GB")
    except BaseException:
        for fut in pending:
            fut.cancel()
        tmp.unlink(missing_ok=True)
        raise
    assert done == total, (done, total)
    os.replace(tmp, path)
    return total


# ---- tokenizer ------------------------------------------------------------------------------------------------

# LLaMA-2's pieces are "▁" + word: OPENVLA_PROMPT's words first ("Out" follows its "\n" and has no "▁"), then
# common English and manipulation words, then synthesized "▁" + lowercase letter strings, shortest first, until the
# vocabulary is full.
PROMPT_WORDS = ["▁In", "▁What", "▁action", "▁should", "▁the", "▁robot", "▁take", "▁to", "▁put", "▁red", "▁cube"]
PROMPT_WORDS += ["▁in", "▁tray", "Out"]
COMMON_WORDS = """
the of and to a in is it you that he was for on are with as his they be at one have this from or had by not word
but what some we can out other were all there when up use your how said an each she which do their time if will
way about many then them write would like so these her long make thing see him two has look more day could go come
did number sound no most people my over know water than call first who may down side been now find any new work
part get place made live where after back little only round man year came show every good me give our under name
very through just form sentence great think say help low line differ turn cause much mean before move right boy
old too same tell does set three want air well also play small end large spell add even land here must big high
such follow act why ask men change went light kind off need house picture try us again animal point mother world
near build self earth father head stand own page should country found answer school grow study still learn plant
cover food sun four between state keep eye never last let thought city tree cross farm hard start might story saw
far sea draw left late run while press close night real life few north open seem together next white children
begin got walk example ease paper group always music those both mark often letter until mile river car feet care
second book carry took science eat room friend began idea fish mountain stop once base hear horse cut sure watch
color face wood main enough plain girl usual young ready above ever list though feel talk bird soon body dog
family direct pose leave song measure door product black short numeral class wind question happen complete ship
area half rock order fire south problem piece told knew pass since top whole king space heard best hour better
true during hundred five remember step early hold west ground interest reach fast verb sing listen six table travel
less morning ten simple several vowel toward war lay against pattern slow center love person money serve appear
road map rain rule govern pull cold notice voice unit power town fine certain fly fall lead cry dark machine note
wait plan figure star box noun field rest correct able pound done beauty drive stood contain front teach week final
gave green oh quick develop ocean warm free minute strong special mind behind clear tail produce fact street inch
multiply nothing course stay wheel full force blue object decide surface deep moon island foot system busy test
record boat common gold possible plane stead dry wonder laugh thousand ago ran check game shape equate hot miss
brought heat snow tire bring yes distant fill east paint language among grand ball yet wave drop heart am present
heavy dance engine position arm wide sail material size vary settle speak weight general ice matter circle pair
include divide syllable felt perhaps pick sudden count square reason length represent art subject region energy
hunt probable bed brother egg ride cell believe fraction forest sit race window store summer train sleep prove lone
leg exercise wall catch mount wish sky board joy winter sat written wild instrument kept glass grass cow job edge
sign visit past soft fun bright gas weather month million bear finish happy hope flower clothe strange gone jump
baby eight village meet root buy raise solve metal whether push seven paragraph third shall held hair describe cook
floor either result burn hill safe cat century consider type law bit coast copy phrase silent tall sand soil roll
temperature finger industry value fight lie beat excite natural view sense ear else quite broke case middle kill
son lake moment scale loud spring observe child straight consonant nation dictionary milk speed method organ pay
age section dress cloud surprise quiet stone tiny climb cool design poor lot experiment bottom key iron single
stick flat twenty skin smile crease hole trade melody trip office receive row mouth exact symbol die least trouble
shout except wrote seed tone join suggest clean break lady yard rise bad blow oil blood touch grew cent mix team
wire cost lost brown wear garden equal sent choose fell fit flow fair bank collect save control decimal gentle
woman captain practice separate difficult doctor please protect noon whose locate ring character insect caught
period indicate radio spoke atom human history effect electric expect crop modern element hit student corner party
supply bone rail imagine provide agree thus capital chair danger fruit rich thick soldier process operate guess
necessary sharp wing create neighbor wash bat rather crowd corn compare poem string bell depend meat rub tube famous
dollar stream fear sight thin triangle planet hurry chief colony clock mine tie enter major fresh search send yellow
gun allow print dead spot desert suit current lift rose continue block chart hat sell success company subtract
event particular deal swim term opposite wife shoe shoulder spread arrange camp invent cotton born determine quart
nine truck noise level chance gather shop stretch throw shine property column molecule select wrong gray repeat
require broad prepare salt nose plural anger claim continent oxygen sugar death pretty skill women season solution
magnet silver thank branch match suffix especially fig afraid huge sister steel discuss forward similar guide
experience score apple bought led pitch coat mass card band rope slip win dream evening condition feed tool total
basic smell valley nor double seat arrive master track parent shore division sheet substance favor connect post
spend chord fat glad original share station dad bread charge proper bar offer segment slave duck instant market
degree populate chick dear enemy reply drink occur support speech nature range steam motion path liquid log meant
quotient teeth shell neck gripper grasp grab release drawer cabinet bowl plate cup mug bottle jar lid shelf stove
sink microwave basket bin pot pan spoon fork knife towel sponge block brick cylinder sphere cone purple orange pink
""".split()


MIN_BASE = 3 + 256 + 1 + 94  # specials, bytes, "▁", printable ASCII


def base_vocab(vocab_size: int) -> int:
    """The tokenizer's entries before <PAD> for an embedding of vocab_size rows: LLaMA-2's 32000, or fewer so that
    <PAD> = vocab_size - pad_to_multiple_of, as in the release (32000 = 32064 - 64)."""
    if vocab_size < MIN_BASE + PAD_MULTIPLE:
        raise FixtureError(
            f"vocab must be >= {MIN_BASE + PAD_MULTIPLE} (a tokenizer of {MIN_BASE} specials, bytes and characters, "
            f"then <PAD>, padded by {PAD_MULTIPLE}), got {vocab_size}"
        )
    return min(BASE_VOCAB, vocab_size - PAD_MULTIPLE)


def tokenizer_vocab(size: int) -> tuple[dict[str, int], list[tuple[str, str]]]:
    """A LLaMA-2-like BPE vocabulary of exactly `size` entries (ids 0..size-1) and its merges, each merge's parts
    and result in the vocabulary. FixtureError if `size` cannot hold the specials, bytes and characters."""
    vocab: dict[str, int] = {"<unk>": 0, "<s>": 1, "</s>": 2}
    vocab.update({f"<0x{b:02X}>": 3 + b for b in range(256)})
    vocab["▁"] = len(vocab)  # 259
    for c in map(chr, range(0x21, 0x7F)):  # printable ASCII; anything else falls back to bytes
        vocab[c] = len(vocab)
    assert len(vocab) == MIN_BASE
    if size < len(vocab):
        raise FixtureError(f"a tokenizer needs at least {len(vocab)} entries (specials, bytes, characters)")
    merges: list[tuple[str, str]] = []

    def add(word: str) -> bool:
        for i in range(1, len(word)):
            if word[: i + 1] in vocab:
                continue
            if len(vocab) >= size:
                return False
            merges.append((word[:i], word[i]))
            vocab[word[: i + 1]] = len(vocab)
        return True

    words = itertools.chain(PROMPT_WORDS, ("▁" + w for w in COMMON_WORDS))
    letters = "abcdefghijklmnopqrstuvwxyz"
    synthesized = ("▁" + "".join(p) for n in itertools.count(1) for p in itertools.product(letters, repeat=n))
    for word in itertools.chain(words, synthesized):
        if not add(word):
            break
    return vocab, merges


def _added_token(content: str, special: bool | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {"content": content, "lstrip": False, "normalized": False, "rstrip": False}
    d["single_word"] = False
    if special is not None:
        d["special"] = special
    return d


def _hf_json(obj: Any) -> str:
    """How transformers writes a tokenizer's small JSON files (byte-identical to the release's)."""
    return json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def build_tokenizer(folder: Path, vocab_size: int) -> int:
    """tokenizer.json (byte-fallback BPE, LLaMA-2's normalizer, post-processor and decoder) and the release's
    added_tokens.json, special_tokens_map.json, tokenizer_config.json in `folder`; returns the <PAD> id.

    The base vocabulary is `base_vocab(vocab_size)` entries."""
    from tokenizers import AddedToken, Tokenizer, decoders, normalizers, processors
    from tokenizers.models import BPE

    base = base_vocab(vocab_size)
    vocab, merges = tokenizer_vocab(base)
    tok = Tokenizer(BPE(vocab=vocab, merges=merges, unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("▁"), normalizers.Replace(" ", "▁")])
    tok.post_processor = processors.TemplateProcessing(
        single="<s>:0 $A:0", pair="<s>:0 $A:0 <s>:1 $B:1", special_tokens=[("<s>", 1)]
    )
    tok.decoder = decoders.Sequence(
        [decoders.Replace("▁", " "), decoders.ByteFallback(), decoders.Fuse(), decoders.Strip(" ", 1, 0)]
    )
    tok.add_special_tokens([AddedToken(t, normalized=False, special=True) for t in ("<unk>", "<s>", "</s>")])
    tok.add_special_tokens([AddedToken("<PAD>", normalized=False, special=True)])
    pad = tok.token_to_id("<PAD>")
    assert pad == base < vocab_size, (pad, base, vocab_size)  # <PAD> follows the base vocabulary
    tok.save(str(folder / "tokenizer.json"))
    (folder / "added_tokens.json").write_text(_hf_json({"<PAD>": pad}))
    specials = dict(bos_token="<s>", eos_token="</s>", pad_token="<PAD>", unk_token="<unk>")
    (folder / "special_tokens_map.json").write_text(_hf_json({k: _added_token(v) for k, v in specials.items()}))
    decoder = {str(i): _added_token(c, True) for i, c in ((0, "<unk>"), (1, "<s>"), (2, "</s>"), (pad, "<PAD>"))}
    tokenizer_config = {
        "add_bos_token": True,
        "add_eos_token": False,
        "added_tokens_decoder": decoder,
        "auto_map": {"AutoProcessor": "processing_prismatic.PrismaticProcessor"},
        "clean_up_tokenization_spaces": False,
        "legacy": False,
        "model_max_length": 2048,
        "padding_side": "right",
        "processor_class": "PrismaticProcessor",
        "sp_model_kwargs": {},
        "tokenizer_class": "LlamaTokenizer",
        "use_default_system_prompt": False,
        **specials,
    }
    (folder / "tokenizer_config.json").write_text(_hf_json(tokenizer_config))
    return pad


# ---- config ---------------------------------------------------------------------------------------------------


def config_json(pad: int, vocab: int, llm_layers: int = LLAMA_LAYERS) -> dict[str, Any]:
    """The release's config.json. text_config holds what the release's holds (HF drops LlamaConfig defaults, i.e.
    Llama-2-7B's sizes) and num_hidden_layers only when the layer count differs from 32."""
    text_config: dict[str, Any] = {"model_type": "llama", "pad_token_id": pad, "torch_dtype": "bfloat16"}
    text_config["vocab_size"] = vocab
    if llm_layers != LLAMA_LAYERS:
        text_config["num_hidden_layers"] = llm_layers
    q = [-1.0, -1.0, -1.0, -0.5, -0.5, -0.5, 0.0]  # made up: the release's statistics were not seen
    return {
        "arch_specifier": "no-align+fused-gelu-mlp",
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {
            "AutoConfig": "configuration_prismatic.OpenVLAConfig",
            "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction",
        },
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive",
        "image_sizes": [224, 224],
        "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048,
        "model_type": "openvla",
        "n_action_bins": 256,
        "norm_stats": {
            "bridge_orig": {
                "action": {
                    "mean": [0.0] * 6 + [0.5],
                    "std": [0.01] * 6 + [0.5],
                    "max": [1.0] * 7,
                    "min": [-1.0] * 6 + [0.0],
                    "q01": q,
                    "q99": [-v for v in q[:6]] + [1.0],
                    "mask": [True] * 6 + [False],
                },
                "proprio": {k: [0.0] * 7 for k in ("mean", "std", "max", "min", "q01", "q99")},
                "num_transitions": 2135463,
                "num_trajectories": 60064,
            }
        },
        "output_projector_states": False,
        "pad_to_multiple_of": PAD_MULTIPLE,
        "pad_token_id": pad,
        "text_config": text_config,
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None],
        "torch_dtype": "bfloat16",
        "transformers_version": "4.40.1",
        "use_fused_vision_backbone": True,
        "vision_backbone_id": "dinosiglip-vit-so-224px",
    }


def generation_config_json(pad: int) -> dict[str, Any]:
    """What transformers 4.40.1's GenerationConfig.from_model_config writes (the release's file was not seen)."""
    return {
        "_from_model_config": True,
        "bos_token_id": 1,
        "eos_token_id": 2,
        "pad_token_id": pad,
        "transformers_version": "4.40.1",
    }


# ---- the folder -------------------------------------------------------------------------------------------------


def _prepare(folder: Path, shard_names: set[str], need: int) -> None:
    """Make `folder` ready: refuse one that holds anything but a previous fixture, drop a previous fixture's
    shards of another layout, and check the disk has room for `need` bytes (what will be overwritten counts)."""
    folder.mkdir(parents=True, exist_ok=True)
    present = {p.name: p for p in folder.iterdir()}
    if present and MARKER not in present:
        raise FixtureError(
            f"{folder} is not empty and holds no fixture ({MARKER}): refusing to write into it (pick an empty or "
            "new folder)"
        )
    foreign = sorted(n for n in present if n not in OWN_FILES and not SHARD_RE.match(n))
    if foreign:
        raise FixtureError(f"{folder} holds files this fixture did not write: {foreign[:5]}")
    stale = [p for name, p in present.items() if SHARD_RE.match(name) and name not in shard_names]
    reclaimed = sum(p.stat().st_size for name, p in present.items() if SHARD_RE.match(name))
    free = shutil.disk_usage(folder).free
    margin = 64 * 2**20
    if free + reclaimed < need + margin:
        raise FixtureError(
            f"not enough disk space in {folder}: the folder needs {need / 1e9:.2f} GB (+ {margin / 1e9:.2f} GB "
            f"margin) and {(free + reclaimed) / 1e9:.2f} GB is free"
        )
    for p in stale:
        p.unlink()


def write_openvla_folder(
    folder: str | Path,
    *,
    dino_blocks: int = 24,
    siglip_blocks: int = 27,
    llm_layers: int = 32,
    vocab: int = 32064,
    seed: int = 0,
    max_shard_bytes: float = RELEASE_SHARD_BYTES,
    workers: int | None = None,
    log: Log | None = _stderr,
) -> dict[str, Any]:
    """Write an OpenVLA folder of these sizes with random bfloat16 weights (defaults: the release, 15.1 GB).

    Returns {"folder", "tensors", "bytes" (tensor data, = the index's total_size), "shards", "shard_bytes",
    "pad_id", "seed", "workers", "seconds", "gb_per_s"}; `workers` threads draw the weights (default: the CPU
    count; the bytes do not depend on it), `log` gets the progress lines (None: silent). FixtureError (before
    anything is written) for bad sizes, a folder that is neither empty nor a previous fixture, or a disk without
    room."""
    t0 = time.monotonic()
    folder = Path(folder)
    workers = workers or min(32, os.cpu_count() or 1)  # threads drawing the weights (the bytes do not depend on it)
    say: Log = log or (lambda _msg: None)
    base_vocab(vocab)  # refuses a vocabulary too small for the tokenizer before anything is written
    tensors = tensor_plan(dino_blocks, siglip_blocks, llm_layers, vocab)
    shards = plan_shards(tensors, max_shard_bytes)
    names = [shard_name(i, len(shards)) for i in range(1, len(shards) + 1)]
    heads = [len(shard_header(s)[0]) for s in shards]
    total = sum(nbytes(s) for _, s in tensors)
    _prepare(folder, set(names), total + sum(heads) + 8 * 2**20)
    args = dict(dino_blocks=dino_blocks, siglip_blocks=siglip_blocks, llm_layers=llm_layers, vocab=vocab)
    (folder / MARKER).write_text(json.dumps({**args, "seed": seed, "max_shard_bytes": max_shard_bytes}) + "\n")
    (folder / INDEX).unlink(missing_ok=True)  # written last: until then loaders refuse the folder
    say(
        f"writing {folder}: {len(tensors)} tensors, {total / 1e9:.2f} GB of bfloat16 in {len(shards)} shard(s) "
        f"(max {max_shard_bytes / 1e9:g} GB), seed {seed}"
    )
    pad = build_tokenizer(folder, vocab)
    config = config_json(pad, vocab, llm_layers)
    (folder / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    generation = json.dumps(generation_config_json(pad), indent=2, sort_keys=True) + "\n"
    (folder / "generation_config.json").write_text(generation)
    weight_map: dict[str, str] = {}
    shard_bytes: list[int] = []
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="openvla-fixture") as pool:
        for name, entries in zip(names, shards):
            t1 = time.monotonic()
            n = write_shard(folder / name, entries, seed, pool, workers + 2, say)
            shard_bytes.append(n)
            weight_map.update((k, name) for k, _ in entries)
            dt = max(time.monotonic() - t1, 1e-9)
            say(f"  {name}: {len(entries)} tensors, {n / 1e9:.2f} GB in {dt:.1f} s ({n / 1e9 / dt:.2f} GB/s)")
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    (folder / INDEX).write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
    seconds = time.monotonic() - t0
    summary = {
        "folder": str(folder),
        "tensors": len(tensors),
        "bytes": total,
        "shards": len(shards),
        "shard_bytes": shard_bytes,
        "pad_id": pad,
        "seed": seed,
        "workers": workers,
        "seconds": round(seconds, 3),
        "gb_per_s": round(total / 1e9 / max(seconds, 1e-9), 3),
    }
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="the folder to write (new, empty, or a previous fixture)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dino-blocks", type=int, default=RELEASE["dino_blocks"])
    p.add_argument("--siglip-blocks", type=int, default=RELEASE["siglip_blocks"])
    p.add_argument("--llm-layers", type=int, default=RELEASE["llm_layers"])
    p.add_argument("--vocab", type=int, default=RELEASE["vocab"])
    p.add_argument("--max-shard-gb", type=float, default=RELEASE_SHARD_BYTES / 1e9, help="10^9 bytes, as HF's GB")
    p.add_argument("--workers", type=int, default=None, help="threads drawing weights (default: the CPU count)")
    a = p.parse_args(argv)
    try:
        summary = write_openvla_folder(
            a.out,
            dino_blocks=a.dino_blocks,
            siglip_blocks=a.siglip_blocks,
            llm_layers=a.llm_layers,
            vocab=a.vocab,
            seed=a.seed,
            max_shard_bytes=a.max_shard_gb * 1e9,
            workers=a.workers,
        )
    except FixtureError as e:
        print(f"openvla_fixture: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
