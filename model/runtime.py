"""How a policy runs the compute parts of its network: chosen by composition, not by subclassing the network.

    policy = AtlasPolicy.default()                  # runtime: TorchRuntime(policy.model), the network's own modules
    onnx = attach_onnx(policy, folder)              # runtime: OnnxRuntime (onnx_runtime.py), the same network
    onnx.step(state, obs)                           # same API, same state, same noise

A runtime gives the `StepParts` (perception, the two retrievals, the action chunk) that `AtlasVLA.observe` and
`AtlasPolicy.act` call; the maths between them (both memory updates, preprocessing) is always the network's own
torch code. `name` is what `ServerInfo` and the metrics report.
"""

from __future__ import annotations

from typing import Any, Protocol

from .network import AtlasVLA, StepParts

__all__ = ["Runtime", "TorchRuntime"]


class Runtime(Protocol):
    """The compute parts of a policy's steps."""

    name: str  # "torch" or "onnx"

    @property
    def parts(self) -> StepParts: ...

    def describe(self) -> dict[str, Any]: ...


class TorchRuntime:
    """The network's own modules, as they are at each call (a part replaced or wrapped since is seen)."""

    name = "torch"

    def __init__(self, model: AtlasVLA) -> None:
        self.model = model

    @property
    def parts(self) -> StepParts:
        return self.model.step_parts()

    def describe(self) -> dict[str, Any]:
        return {"runtime": "torch"}
