"""Building the network at its real size without allocating its weights twice (docs/model.md, "Loading").

    model = build_network(cfg, dtype, device, seed)   # OpenVLA's parts from cfg.openvla_weights, ours from seed
    model = empty_network(cfg, dtype)                 # every parameter on the meta device, for a checkpoint

A parameter a file provides is never initialised: the module that owns it is built with its parameters on the
meta device (`parameters_on_meta`; buffers, all small, stay real), then each tensor is read from its shard
straight into memory of the target dtype on the target device (`safetensors_io.read_tensors`) and assigned
in place of the meta one (`assign`). AtlasVLA's own modules, when no file provides them (an untrained action
head on OpenVLA's weights), are built for real under the seed, the compute ones (retrievals, DiT) made and
initialised in the compute dtype (`default_dtype`). Peak memory is thus the served weights and the process
itself, never a float32 copy of the model or of a part of it (measured: docs/research-log.md).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import TYPE_CHECKING

import torch
import torch.nn as nn

from .config import AtlasConfig

if TYPE_CHECKING:
    from .network import AtlasVLA


@contextlib.contextmanager
def parameters_on_meta() -> Iterator[None]:
    """Inside, every parameter a module registers goes to the meta device as it is registered (its
    initialiser then runs on meta, for free); buffers are made as usual. For one thread's construction: it
    swaps `nn.Module.register_parameter` while it is open."""
    original = nn.Module.register_parameter

    def register(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        if param is not None and param.device.type != "meta":
            param = nn.Parameter(param.detach().to("meta"), requires_grad=param.requires_grad)
        original(module, name, param)

    nn.Module.register_parameter = register  # type: ignore[method-assign,assignment]
    try:
        yield
    finally:
        nn.Module.register_parameter = original  # type: ignore[method-assign]


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype) -> Iterator[None]:
    """Inside, floating tensors made without a dtype (parameters and their initialisers) are `dtype`. For one
    thread's construction: torch's default dtype is process-wide."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(before)


def assign(model: nn.Module, name: str, value: torch.Tensor) -> None:
    """Put `value` in place of the parameter or buffer `name` (dotted) of `model`, as it is: its dtype and
    device, no copy. ValueError if `model` has no such tensor or its shape differs."""
    owner_name, _, leaf = name.rpartition(".")
    owner = model.get_submodule(owner_name) if owner_name else model
    if leaf in owner._parameters:
        old = owner._parameters[leaf]
        if old is None or tuple(old.shape) != tuple(value.shape):
            raise ValueError(f"{name}: {tuple(value.shape)} does not fit {None if old is None else tuple(old.shape)}")
        owner._parameters[leaf] = nn.Parameter(value, requires_grad=old.requires_grad)
    elif leaf in owner._buffers:
        buf = owner._buffers[leaf]
        if buf is None or tuple(buf.shape) != tuple(value.shape):
            raise ValueError(f"{name}: {tuple(value.shape)} does not fit {None if buf is None else tuple(buf.shape)}")
        owner._buffers[leaf] = value
    else:
        raise ValueError(f"the model has no tensor {name!r}")


def move_real(model: nn.Module, device: torch.device | str) -> None:
    """Move every parameter and buffer that is not on the meta device to `device`, one at a time."""
    device = torch.device(device)
    for m in model.modules():
        for name, p in list(m._parameters.items()):
            if p is not None and not p.is_meta and p.device != device:
                m._parameters[name] = nn.Parameter(p.detach().to(device), requires_grad=p.requires_grad)
        for name, b in list(m._buffers.items()):
            if b is not None and not b.is_meta and b.device != device:
                m._buffers[name] = b.to(device)


def meta_names(model: nn.Module) -> list[str]:
    """The parameters and buffers of `model` still on the meta device (nothing loaded them)."""
    return [k for k, v in model.state_dict(keep_vars=True).items() if v.is_meta]


def empty_network(cfg: AtlasConfig, dtype: torch.dtype = torch.float32) -> "AtlasVLA":
    """AtlasVLA for `cfg` with every parameter on the meta device, the COMPUTE_MODULES' in `dtype` and the
    rest in float32: what a checkpoint is loaded into (`checkpoint.load_weights`)."""
    from .network import AtlasVLA

    with parameters_on_meta():
        model = AtlasVLA(cfg, pretrained=False)
    return model.set_compute_dtype(dtype)


def build_network(
    cfg: AtlasConfig, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu", seed: int = 0
) -> "AtlasVLA":
    """AtlasVLA for `cfg`, untrained except what `cfg.openvla_weights` provides (loaded strictly, shard by
    shard, straight into `dtype` on `device`); its own modules initialised from `seed`."""
    from .network import AtlasVLA

    torch.manual_seed(seed)
    model = AtlasVLA(cfg, pretrained=False, dtype=dtype)  # OpenVLA's parts (if any) on meta, ours real
    model.set_compute_dtype(dtype)
    move_real(model, device)
    if cfg.openvla_weights:
        from .openvla import load_openvla_weights

        load_openvla_weights(model, cfg.openvla_weights, device=device)
    left = meta_names(model)
    if left:
        raise RuntimeError(f"built without values for {left[:5]} ({len(left)} tensors)")
    return model
