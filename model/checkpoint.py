"""Checkpoints: a folder with safetensors weights + JSON config + JSON normalisation stats.

    CKPT/model.safetensors     weights (tensors only: no pickle, nothing executable), or for a large model
    CKPT/model-0000N-of-0000M.safetensors + model.safetensors.index.json   shards of at most SHARD_BYTES
    CKPT/config.json           AtlasConfig fields
    CKPT/normalization.json    action q01 / q99
    CKPT/meta.json             free-form training record (command, data seed, final loss, ...)
    CKPT/openvla/              a model built on OpenVLA's release: its config.json, tokenizer files and sizes
                               (`openvla.write_record`), no weights; config.json's openvla_weights is "openvla"

A checkpoint stands alone: it holds every tensor of the model, stored as the model holds them (the served
dtype: `paper` in bfloat16 where it computes in it, float32 elsewhere), and nothing else is needed to load it.
Loading validates the config and that every tensor is present with the exact shape and nothing else
is there; anything else is refused with a `CheckpointError`. It reads each tensor straight into the model's
own dtype and device (`loading`, `safetensors_io`): a model built on the meta device gets no other copy.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

from .config import INFERENCE_FIELDS, AtlasConfig, ConfigError
from .normalize import ActionStats

WEIGHTS, CONFIG, NORM, META = "model.safetensors", "config.json", "normalization.json", "meta.json"
INDEX = "model.safetensors.index.json"
RECORD_DIR = "openvla"  # the OpenVLA layout a paper checkpoint was built from (openvla.write_record)
SHARD_BYTES = 5 * 10**9  # a shard holds at most this much (as Hugging Face's "5GB"); larger models are sharded


class CheckpointError(ValueError):
    """The folder is not a valid AtlasVLA checkpoint."""


def save_checkpoint(
    folder: str | Path,
    model: torch.nn.Module,
    cfg: AtlasConfig,
    stats: ActionStats,
    meta: dict[str, Any] | None = None,
    shard_bytes: int = SHARD_BYTES,
) -> Path:
    """Write `model` as a checkpoint into `folder`, its tensors in the dtypes the model holds them. A model
    built on OpenVLA's release, or larger than `shard_bytes`, is written in shards with an index, and with
    the record of its OpenVLA layout (RECORD_DIR), so that it loads without the OpenVLA folder."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach() for k, v in model.state_dict().items()}
    total = sum(v.numel() * v.element_size() for v in state.values())
    if cfg.openvla_weights or total > shard_bytes:
        write_shards(folder, state, shard_bytes, {"format": "atlasvla", "preset": cfg.preset})
        if cfg.openvla_weights:
            from .openvla import read_folder, write_record

            src = Path(cfg.openvla_weights)
            if src.resolve() != (folder / RECORD_DIR).resolve():
                write_record(read_folder(src), folder / RECORD_DIR)
            cfg = cfg.replace(openvla_weights=RECORD_DIR)  # relative: read_config resolves it in the checkpoint
    else:
        for name in shard_names(folder):  # a single file replaces earlier shards
            (folder / name).unlink()
        (folder / INDEX).unlink(missing_ok=True)
        tmp = folder / (WEIGHTS + ".tmp")
        save_file(
            {k: v.cpu().contiguous() for k, v in state.items()},
            str(tmp),
            metadata={"format": "atlasvla", "preset": cfg.preset},
        )
        tmp.replace(folder / WEIGHTS)
    (folder / CONFIG).write_text(cfg.to_json() + "\n")
    (folder / NORM).write_text(json.dumps(stats.to_dict(), indent=2) + "\n")
    if meta is not None:
        (folder / META).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return folder


def shard_names(folder: Path) -> list[str]:
    """The shard files an index in `folder` names, in order ([] without an index)."""
    index = folder / INDEX
    if not index.is_file():
        return []
    try:
        data = json.loads(index.read_text())
        names = sorted(set(str(v) for v in data["weight_map"].values()))
    except (OSError, json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise CheckpointError(f"{index}: unreadable index: {e}") from e
    bad = [n for n in names if "/" in n or "\\" in n or not n.endswith(".safetensors")]
    if bad:
        raise CheckpointError(f"{index}: shard names {bad[:3]} are not safetensors file names in the folder")
    return names


def weight_files(folder: str | Path) -> list[Path]:
    """The checkpoint's weight files: the shards its index names, else model.safetensors; CheckpointError
    when neither is there."""
    folder = Path(folder)
    names = shard_names(folder)
    if names:
        missing = [n for n in names if not (folder / n).is_file()]
        if missing:
            raise CheckpointError(f"{folder}: shards {missing[:3]} named in {INDEX} are missing")
        return [folder / n for n in names]
    if (folder / WEIGHTS).is_file():
        return [folder / WEIGHTS]
    raise CheckpointError(f"{folder} is not a checkpoint: missing {WEIGHTS} (or {INDEX} and its shards)")


def _shard_groups(sizes: list[tuple[str, int]], shard_bytes: int) -> list[list[str]]:
    """Names in order, cut into groups of at most shard_bytes (a larger tensor alone in its group)."""
    groups: list[list[str]] = [[]]
    size = 0
    for k, n in sizes:
        if groups[-1] and size + n > shard_bytes:
            groups.append([])
            size = 0
        groups[-1].append(k)
        size += n
    return groups


def write_shards(folder: Path, state: dict[str, torch.Tensor], shard_bytes: int, metadata: dict[str, str]) -> None:
    """state as shards of at most shard_bytes (in state order; a larger tensor alone in its shard) + the index,
    each written one tensor at a time (`safetensors_io.write_safetensors`); earlier weights are removed."""
    from .safetensors_io import write_safetensors

    groups = _shard_groups([(k, v.numel() * v.element_size()) for k, v in state.items()], shard_bytes)
    old = set(shard_names(folder)) | ({WEIGHTS} if (folder / WEIGHTS).is_file() else set())
    weight_map: dict[str, str] = {}
    for i, keys in enumerate(groups, start=1):
        name = f"model-{i:05d}-of-{len(groups):05d}.safetensors"
        write_safetensors(folder / name, {k: state[k] for k in keys}, metadata)
        weight_map.update({k: name for k in keys})
        old.discard(name)
    total = sum(v.numel() * v.element_size() for v in state.values())
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    tmp = folder / (INDEX + ".tmp")
    tmp.write_text(json.dumps(index, indent=2) + "\n")
    tmp.replace(folder / INDEX)
    for name in old:
        (folder / name).unlink(missing_ok=True)


# Config fields that checkpoints written before the field existed lack, with the value those
# checkpoints were trained with (their network had no keypoint stem, no subgoal head, no subgoal
# condition, an unsupervised sigmoid depth confidence, leading DDIM spacing and independent condition
# dropout only). The dataclass defaults are the `tiny` preset's, which differ.
LEGACY_CONFIG: dict[str, Any] = {
    "keypoints": 0,
    "subgoal_loss_weight": 0.0,
    "subgoal_cond": False,
    "subgoal_final": False,
    "depth_scale_m": 0.0,
    "depth_conf_loss_weight": 0.0,
    "ddim_spacing": "leading",
    "cfg_joint_dropout": 0.0,
    # text and backbone input as before the OpenVLA loader (model/tokenizer.py, backbone.LlamaBackbone)
    "openvla_weights": "",
    "tokenizer": "bytes",
    "prompt": "raw",
    "token_order": "text_first",
    "backbone_norm_eps": 1e-5,
    # checkpoints before the field execute the whole chunk too (the bundled one was measured at 8 and 16:
    # docs/research-log.md, "Chunks executed whole")
    "execute_steps": 0,
    "noise_scale": 1.0,  # the paper's N(0, I) initial noise
}


def config_from_json(data: Any) -> AtlasConfig:
    """A checkpoint's config.json (parsed) -> AtlasConfig; fields it lacks take their LEGACY_CONFIG
    value, else the default. ConfigError on unknown fields, wrong types or invalid values."""
    if not isinstance(data, dict):
        raise ConfigError("config must be a JSON object")
    return AtlasConfig.from_dict({**{k: v for k, v in LEGACY_CONFIG.items() if k not in data}, **data})


def read_config(folder: str | Path) -> tuple[AtlasConfig, ActionStats]:
    """The config and action statistics of the checkpoint in `folder`, or CheckpointError."""
    folder = Path(folder)
    for name in (CONFIG, NORM):
        if not (folder / name).is_file():
            raise CheckpointError(f"{folder} is not a checkpoint: missing {name}")
    weight_files(folder)
    try:
        cfg = config_from_json(json.loads((folder / CONFIG).read_text()))
        stats = ActionStats.from_dict(json.loads((folder / NORM).read_text()))
    except (json.JSONDecodeError, ConfigError, ValueError) as e:
        raise CheckpointError(f"{folder}: {e}") from e
    if cfg.openvla_weights and not Path(cfg.openvla_weights).is_absolute():  # the checkpoint's own record
        cfg = cfg.replace(openvla_weights=str(folder / cfg.openvla_weights))
    return cfg, stats


def _read_weights(folder: str | Path) -> tuple[Path, dict[str, torch.Tensor]]:
    """The checkpoint's tensors (safetensors only: nothing is unpickled), or CheckpointError."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(folder) / WEIGHTS
    try:
        return path, load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: unreadable weights: {e}") from e


def load_weights(folder: str | Path, model: torch.nn.Module, device: torch.device | str = "cpu") -> str:
    """Strictly load a checkpoint's weights into `model`; returns the checkpoint id (the first 16 hex digits of
    the sha256 of its weight files' bytes, in order: for one file, that file's sha256).

    Each tensor is read straight into the dtype of the model's tensor of that name (float storage of another
    width is converted: float16 storage to a float32 model, float32 to a bfloat16 one) on `device`, and assigned
    in its place when that is on the meta device (`loading.empty_network`), else copied into it."""
    from .loading import assign
    from .safetensors_io import SafetensorsError, read_header, read_tensors

    folder = Path(folder)
    files = weight_files(folder)
    try:
        headers = [read_header(f) for f in files]
    except SafetensorsError as e:
        raise CheckpointError(f"unreadable weights: {e}") from e
    stored = {k: x for h in headers for k, x in h.entries.items()}
    own = model.state_dict(keep_vars=True)
    where = files[0] if len(files) == 1 else folder / INDEX
    missing = sorted(set(own) - set(stored))
    extra = sorted(set(stored) - set(own))
    wrong = [
        f"{k}: {stored[k].shape} != {tuple(own[k].shape)}"
        for k in own
        if k in stored and stored[k].shape != tuple(own[k].shape)
    ]
    if missing or extra or wrong:
        raise CheckpointError(
            f"{where} does not match the config: missing {missing[:5]}, unexpected {extra[:5]}, "
            f"wrong shapes {wrong[:5]}"
        )
    bad_dtype = [
        k
        for k in own
        if stored[k].dtype != own[k].dtype
        and not (stored[k].dtype.is_floating_point and own[k].dtype.is_floating_point)
    ]
    if bad_dtype:
        raise CheckpointError(f"{where}: wrong dtypes for {bad_dtype[:5]}")
    h = hashlib.sha256()
    with torch.no_grad():
        for header in headers:
            wanted: dict[str, torch.dtype | None] = {k: own[k].dtype for k in header.entries}
            try:
                for k, t in read_tensors(header, wanted, device, hasher=h):
                    if own[k].is_meta:
                        assign(model, k, t)
                    else:
                        own[k].copy_(t)
            except SafetensorsError as e:
                raise CheckpointError(f"unreadable weights: {e}") from e
    return h.hexdigest()[:16]


def load_weights_for_finetuning(folder: str | Path, model: torch.nn.Module) -> list[str]:
    """Warm start: load every tensor of a checkpoint into `model`, which may have MORE parameters
    (modules the checkpoint's config did not have, e.g. `keypoints` or the subgoal head). Every
    checkpoint tensor must exist in the model with the same shape; returns the names left at their
    initialisation."""
    path, state = _read_weights(folder)
    own = model.state_dict()
    extra = sorted(set(state) - set(own))
    wrong = [
        f"{k}: {tuple(state[k].shape)} != {tuple(own[k].shape)}"
        for k in state
        if k in own and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if extra or wrong:
        raise CheckpointError(f"{path} cannot initialise this model: unexpected {extra[:5]}, wrong shapes {wrong[:5]}")
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=False)
    return sorted(set(own) - set(state))


STORAGES = ("float16", "bfloat16", "float32", "as-stored")


def storage_dtype(storage: str, name: str, dtype: torch.dtype) -> torch.dtype:
    """The dtype tensor `name` (stored as `dtype`) is exported in: "float16" every float32 tensor in float16 (the
    shipped `tiny`); "bfloat16" the compute modules' floating tensors in bfloat16, the rest as stored (the served
    dtypes of `paper`); "float32" every floating tensor in float32; "as-stored" unchanged."""
    from .network import COMPUTE_MODULES

    if not dtype.is_floating_point or storage == "as-stored":
        return dtype
    if storage == "float16":
        return torch.float16 if dtype == torch.float32 else dtype
    if storage == "bfloat16":
        return torch.bfloat16 if name.split(".")[0] in COMPUTE_MODULES else dtype
    return torch.float32


def export_checkpoint(
    src: str | Path,
    dst: str | Path,
    storage: str | None = None,
    sampling: dict[str, Any] | None = None,
    shard_bytes: int = SHARD_BYTES,
) -> Path:
    """Copy a trained checkpoint for shipping: weights in `storage` (STORAGES; default "float16" for a
    single-file checkpoint, "bfloat16" for a sharded one), config, stats, meta, the loss curve and the
    conditioning probe log, the OpenVLA record of a paper checkpoint; never the optimizer state. A sharded
    checkpoint is copied shard by shard, one tensor at a time, into shards of at most `shard_bytes`.
    `sampling`: new values of inference-only config fields (INFERENCE_FIELDS: cfg_scale, noise_scale,
    ddim_steps, ddim_spacing, execute_steps) written into the copy's config; CheckpointError on any other
    field or an invalid value."""
    import shutil

    from .safetensors_io import SafetensorsError, read_header, read_tensors, write_safetensors

    src, dst = Path(src), Path(dst)
    cfg, _ = read_config(src)
    if dst.resolve() == src.resolve():
        raise CheckpointError(f"{dst} is the checkpoint itself: export into another folder")
    sharded = bool(shard_names(src))
    storage = storage or ("bfloat16" if sharded else "float16")
    if storage not in STORAGES:
        raise CheckpointError(f"storage must be one of {list(STORAGES)}, got {storage!r}")
    sampling = dict(sampling or {})
    other = sorted(set(sampling) - INFERENCE_FIELDS)
    if other:
        raise CheckpointError(f"{other} shape the weights; only {sorted(INFERENCE_FIELDS)} can change on export")
    try:
        new_cfg = cfg.replace(**sampling)
    except (ConfigError, TypeError, ValueError) as e:
        raise CheckpointError(f"sampling options: {e}") from e
    dst.mkdir(parents=True, exist_ok=True)
    meta = {"format": "atlasvla", "storage": storage}
    try:
        headers = [read_header(f) for f in weight_files(src)]
        if not sharded:
            h = headers[0]
            state = {
                k: t for k, t in read_tensors(h, {k: storage_dtype(storage, k, x.dtype) for k, x in h.entries.items()})
            }
            write_safetensors(dst / WEIGHTS, state, meta)
        else:
            entries = {k: x for h in headers for k, x in h.entries.items()}
            out = {k: (storage_dtype(storage, k, x.dtype), x.shape) for k, x in entries.items()}
            groups = _shard_groups(
                [(k, math.prod(s) * torch.empty((), dtype=d).element_size()) for k, (d, s) in out.items()], shard_bytes
            )
            src_of = {k: h for h in headers for k in h.entries}
            weight_map: dict[str, str] = {}
            for i, keys in enumerate(groups, start=1):
                name = f"model-{i:05d}-of-{len(groups):05d}.safetensors"

                def tensors(keys: list[str] = keys) -> Iterator[tuple[str, torch.Tensor]]:
                    for k in keys:  # one tensor in memory at a time
                        yield from read_tensors(src_of[k], {k: out[k][0]})

                write_safetensors(dst / name, tensors, meta, layout={k: out[k] for k in keys})
                weight_map.update({k: name for k in keys})
            total = sum(math.prod(s) * torch.empty((), dtype=d).element_size() for d, s in out.values())
            index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
            (dst / INDEX).write_text(json.dumps(index, indent=2) + "\n")
    except SafetensorsError as e:
        raise CheckpointError(f"unreadable weights: {e}") from e
    for name in (CONFIG, NORM, META, "loss_curve.png", "losses.json", "probe.jsonl"):
        if (src / name).is_file():
            shutil.copyfile(src / name, dst / name)
    if (src / RECORD_DIR).is_dir():
        shutil.copytree(src / RECORD_DIR, dst / RECORD_DIR, dirs_exist_ok=True)
    if sampling:
        data = json.loads((src / CONFIG).read_text())  # the source's fields as written, these replaced
        data.update({k: getattr(new_cfg, k) for k in sampling})
        (dst / CONFIG).write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return dst
