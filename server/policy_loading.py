"""The policy the settings ask for: which constructor, on which device, in which precision, on which runtime.

``load_policy(settings)`` builds it (on the inference worker, see ``lifecycle``):

- ``--checkpoint DIR``: a trained checkpoint (one ``model.safetensors``, or sharded ``model-0000N-of-0000M``
  shards with their ``model.safetensors.index.json``);
- ``--openvla-weights DIR`` (the ``paper`` preset): the paper-scale network with OpenVLA-7B's towers, projector and
  LLaMA-2 backbone read from a local copy of the release;
- ``--preset NAME``: an untrained preset;
- neither: the bundled checkpoint.

``--precision bfloat16`` is passed to the constructor, which stores the weights in bfloat16 (one copy, half the
memory of float32); ``--precision int8`` is ONNX Runtime's business: the policy is built in float32 and its
export is attached (``attach_onnx``). A folder that cannot be served (missing, unreadable, not the expected
layout) raises ``PolicyLoadError`` with the model's one-line reason, which ``atlasvla serve`` prints and exits on.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Callable, Optional

from atlasvla.model.onnx_export import OnnxExportError
from atlasvla.model.policy import AtlasPolicy

from .settings import ServerSettings

__all__ = ["PolicyLoadError", "auto_workers", "default_onnx_dir", "load_policy", "resolve_device", "unservable"]

log = logging.getLogger("atlasvla.server")


class PolicyLoadError(RuntimeError):
    """The settings name a policy that cannot be built; the message says which setting and why."""


def resolve_device(name: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``; a CUDA device that is not there is an error."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise PolicyLoadError(f"--device {name}: torch sees no CUDA device (this torch build: {torch.__version__})")
    return name


def auto_workers(threads: int, cores: Optional[int] = None) -> Callable[[AtlasPolicy], int]:
    """``--inference-workers 0``: the worker count for the loaded policy. ONNX Runtime runs each part without the
    GIL, so two workers batching different episodes use two cores (measured: 14 robots per server against 10 with
    one, 2 cores); torch's eager small ops hold the GIL, and two workers were slower than one (4 robots
    against 6). More than 2 is not measured."""

    def choose(policy: AtlasPolicy) -> int:
        from atlasvla.model.onnx_runtime import runtime_of

        if runtime_of(policy) != "onnx":
            return 1
        n = cores if cores is not None else (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1)
        return max(1, min(2, n // max(1, threads)))

    return choose


def default_onnx_dir(checkpoint_id: str, precision: str = "float32") -> Path:
    """``$XDG_CACHE_HOME/atlasvla/onnx/<checkpoint id>`` (``~/.cache`` when unset), ``<checkpoint id>-int8`` for
    an int8 export."""
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    name = checkpoint_id if precision == "float32" else f"{checkpoint_id}-{precision}"
    return Path(cache) / "atlasvla" / "onnx" / name


def unservable(exc: BaseException) -> bool:
    """What the model raises for weights or a setting it cannot serve, each with a message that says what is
    wrong: its own error classes (ValueErrors: ``AdapterError``, ``CheckpointError``, ``ConfigError``,
    ``OnnxExportError`` ...) and a file that cannot be read (OSError). Anything else is a bug, reported with its
    traceback."""
    own = isinstance(exc, ValueError) and type(exc).__module__.startswith("atlasvla.model.")
    return own or isinstance(exc, OSError)


def _failed(settings: ServerSettings, exc: BaseException) -> PolicyLoadError:
    """``exc`` prefixed with the setting that names the weights (its value too, unless the message has it)."""
    flag, value = "bundled checkpoint", ""
    for name in ("checkpoint", "openvla_weights", "preset"):
        if getattr(settings, name):
            flag, value = "--" + name.replace("_", "-"), str(getattr(settings, name))
            break
    said = str(exc)
    where = flag if value and value in said else f"{flag} {value}".strip()
    return PolicyLoadError(f"{where}: {said}")


def _construct(settings: ServerSettings, device: str, precision: str) -> AtlasPolicy:
    """The policy of the settings, its weights stored in ``precision`` ("float32" or "bfloat16")."""
    if settings.checkpoint:
        return AtlasPolicy.from_checkpoint(settings.checkpoint, device=device, precision=precision)
    if settings.openvla_weights:  # the settings made the preset "paper"
        return AtlasPolicy.from_preset(
            "paper", seed=settings.seed, device=device, precision=precision, openvla_weights=settings.openvla_weights
        )
    if settings.preset:
        return AtlasPolicy.from_preset(settings.preset, seed=settings.seed, device=device, precision=precision)
    return AtlasPolicy.default(device=device)


def load_policy(settings: ServerSettings) -> AtlasPolicy:
    """The policy the settings ask for (see the module docstring), on ``settings.device``; ``PolicyLoadError``
    naming the setting when its weights cannot be served."""
    if settings.runtime == "onnx" and settings.device not in ("cpu", "auto"):
        raise PolicyLoadError(f"--runtime onnx runs on ONNX Runtime's CPU provider; got --device {settings.device}")
    device = "cpu" if settings.runtime == "onnx" else resolve_device(settings.device)
    stored = "bfloat16" if settings.precision == "bfloat16" else "float32"  # int8: a float32 policy + its export
    try:
        policy = _construct(settings, device, stored)
    except Exception as exc:
        if not unservable(exc):
            raise
        log.debug("building the policy failed", exc_info=exc)
        raise _failed(settings, exc) from exc
    if policy.precision != stored:  # the bundled default is built in float32
        policy.set_precision(stored)
    if settings.compile:  # the settings refuse it beside onnx / int8: this policy runs in torch
        log.info("--compile: the DDIM loop's denoiser through torch.compile")
        return policy.compile()
    if settings.runtime == "torch":
        return policy
    if settings.precision == "bfloat16":  # runtime auto (settings refuse onnx with it)
        log.info("runtime auto: torch (--precision %s runs in torch)", settings.precision)
        return policy
    if policy.config.backbone == "llama2":  # a 7B LLM: ONNX's 2 GB protobuf limit, and a float32 export of 36 GB
        if settings.runtime == "onnx":
            raise PolicyLoadError("--runtime onnx serves the tiny network; the paper preset runs in torch")
        log.info("runtime auto: torch (the %s preset runs in torch)", policy.config.preset)
        return policy
    return _attach_runtime(policy, settings, device)


def _attach_runtime(policy: AtlasPolicy, settings: ServerSettings, device: str) -> AtlasPolicy:
    """``--runtime onnx`` / ``auto`` in float32 or int8: the policy with its ONNX export attached, or as it is."""
    from atlasvla.model.onnx_export import MANIFEST
    from atlasvla.model.onnx_runtime import attach_onnx

    if settings.runtime == "auto":
        say = log.warning if settings.precision == "int8" else log.info  # int8 was asked for and is not served
        if device != "cpu":
            say("runtime auto: torch on %s, float32 (ONNX Runtime serves the CPU only)", device)
            return policy
        if not settings.onnx_dir or not (Path(settings.onnx_dir) / MANIFEST).exists():
            say(
                "runtime auto: torch, float32 (no ONNX export in --onnx-dir; `atlasvla export-onnx%s` makes one)",
                " --precision int8" if settings.precision == "int8" else "",
            )
            return policy
        try:
            onnx = attach_onnx(policy, settings.onnx_dir, threads=settings.threads, precision=settings.precision)
        except OnnxExportError as exc:
            log.warning("runtime auto: torch, float32: the export in %s does not fit: %s", settings.onnx_dir, exc)
            return policy
        log.info("runtime auto: onnx, %s (export in %s)", settings.precision, settings.onnx_dir)
        return onnx
    folder = (
        Path(settings.onnx_dir) if settings.onnx_dir else default_onnx_dir(policy.checkpoint_id, settings.precision)
    )
    log.info("runtime onnx: %s export of checkpoint %s in %s", settings.precision, policy.checkpoint_id, folder)
    try:
        return attach_onnx(
            policy, folder, threads=settings.threads, export_if_missing=True, precision=settings.precision
        )
    except OnnxExportError as exc:
        raise PolicyLoadError(f"--runtime onnx, export in {folder}: {exc}") from exc
