"""Checkpoints: a folder with safetensors weights + JSON config + JSON normalisation stats.

    CKPT/model.safetensors     weights (tensors only: no pickle, nothing executable)
    CKPT/config.json           AtlasConfig fields
    CKPT/normalization.json    action q01 / q99
    CKPT/meta.json             free-form training record (command, data seed, final loss, ...)

Loading validates the config and that every tensor is present with the exact shape and nothing else
is there; anything else is refused with a `CheckpointError`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from .config import INFERENCE_FIELDS, AtlasConfig, ConfigError
from .normalize import ActionStats

WEIGHTS, CONFIG, NORM, META = "model.safetensors", "config.json", "normalization.json", "meta.json"


class CheckpointError(ValueError):
    """The folder is not a valid AtlasVLA checkpoint."""


def save_checkpoint(
    folder: str | Path, model: torch.nn.Module, cfg: AtlasConfig, stats: ActionStats, meta: dict[str, Any] | None = None
) -> Path:
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tmp = folder / (WEIGHTS + ".tmp")
    save_file(state, str(tmp), metadata={"format": "atlasvla", "preset": cfg.preset})
    tmp.replace(folder / WEIGHTS)
    (folder / CONFIG).write_text(cfg.to_json() + "\n")
    (folder / NORM).write_text(json.dumps(stats.to_dict(), indent=2) + "\n")
    if meta is not None:
        (folder / META).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return folder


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
    for name in (WEIGHTS, CONFIG, NORM):
        if not (folder / name).is_file():
            raise CheckpointError(f"{folder} is not a checkpoint: missing {name}")
    try:
        cfg = config_from_json(json.loads((folder / CONFIG).read_text()))
        stats = ActionStats.from_dict(json.loads((folder / NORM).read_text()))
    except (json.JSONDecodeError, ConfigError, ValueError) as e:
        raise CheckpointError(f"{folder}: {e}") from e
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


def load_weights(folder: str | Path, model: torch.nn.Module) -> str:
    """Strictly load weights into `model`; returns the checkpoint id (sha256 prefix of the weights)."""
    path, state = _read_weights(folder)
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    wrong = [
        f"{k}: {tuple(state[k].shape)} != {tuple(own[k].shape)}"
        for k in own
        if k in state and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing or extra or wrong:
        raise CheckpointError(
            f"{path} does not match the config: missing {missing[:5]}, unexpected {extra[:5]}, wrong shapes {wrong[:5]}"
        )
    half = (torch.float16, torch.bfloat16)
    bad_dtype = [
        k
        for k in own
        if state[k].dtype != own[k].dtype and not (state[k].dtype in half and own[k].dtype == torch.float32)
    ]
    if bad_dtype:
        raise CheckpointError(f"{path}: wrong dtypes for {bad_dtype[:5]}")
    # half-precision storage (see export_checkpoint) is widened to the model's float32
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=True)
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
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


def export_checkpoint(
    src: str | Path, dst: str | Path, half: bool = True, sampling: dict[str, Any] | None = None
) -> Path:
    """Copy a trained checkpoint for shipping: weights (float16 storage if `half`), config, stats,
    meta, the loss curve and the conditioning probe log; never the optimizer state. `sampling`: new
    values of inference-only config fields (INFERENCE_FIELDS: cfg_scale, noise_scale, ddim_steps,
    ddim_spacing, execute_steps) written into the copy's config; CheckpointError on any other field
    or an invalid value."""
    import shutil

    from safetensors.torch import load_file, save_file

    src, dst = Path(src), Path(dst)
    cfg, _ = read_config(src)
    if dst.resolve() == src.resolve():
        raise CheckpointError(f"{dst} is the checkpoint itself: export into another folder")
    sampling = dict(sampling or {})
    other = sorted(set(sampling) - INFERENCE_FIELDS)
    if other:
        raise CheckpointError(f"{other} shape the weights; only {sorted(INFERENCE_FIELDS)} can change on export")
    try:
        new_cfg = cfg.replace(**sampling)
    except (ConfigError, TypeError, ValueError) as e:
        raise CheckpointError(f"sampling options: {e}") from e
    dst.mkdir(parents=True, exist_ok=True)
    state = load_file(str(src / WEIGHTS))
    if half:
        state = {k: v.half() if v.dtype == torch.float32 else v for k, v in state.items()}
    save_file(state, str(dst / WEIGHTS), metadata={"format": "atlasvla", "storage": "float16" if half else "float32"})
    for name in (CONFIG, NORM, META, "loss_curve.png", "losses.json", "probe.jsonl"):
        if (src / name).is_file():
            shutil.copyfile(src / name, dst / name)
    if sampling:
        data = json.loads((src / CONFIG).read_text())  # the source's fields as written, these replaced
        data.update({k: getattr(new_cfg, k) for k in sampling})
        (dst / CONFIG).write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return dst
