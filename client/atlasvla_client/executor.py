"""Action-chunk execution: turns the server's chunks (``chunk_length`` actions tagged with the
environment step each is for) into one action per control step. Pure numpy.

Modes:

``"open_loop"``
    Execute the newest chunk's actions for ``open_loop_steps`` (k) steps, then query again
    (``needs_inference`` becomes true at ``chunk_start + k``).

``"blend"`` (temporal ensembling, ACT / CogACT-style)
    Query every ``open_loop_steps`` steps (k = 1 is ACT's every-step querying) and keep every
    chunk that still covers future steps. The action for step ``t`` is the weighted mean of all
    stored chunks' predictions for ``t``, with exponential weights on the prediction's *age*
    ``a = t - chunk_start`` (steps):

    - ``blend_prefer="older"`` (ACT): ``w = exp(+blend_decay * a)``, older predictions dominate;
    - ``blend_prefer="newer"``: ``w = exp(-blend_decay * a)``, fresher predictions dominate.

    ``blend_decay = 0`` is a plain mean. Rotation-vector dimensions are averaged component-wise,
    a good approximation for the small per-step deltas of ``ACTION_MODE_DELTA_EE``. The gripper
    dimension is blended the same way and then binarised: ``1.0`` if the blend is ``>=
    gripper_threshold`` (0.5) else ``0.0``.

Call :meth:`ActionChunkExecutor.reset` at the start of every episode, so that no action of a
previous episode can leak into the next.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Deque, List, Optional

import numpy as np

from atlasvla_client.errors import ExecutorError

__all__ = ["ActionChunkExecutor", "MODES", "server_execute_steps"]

MODES = ("open_loop", "blend")


def server_execute_steps(info: Any) -> int:
    """Actions of each chunk to execute for the policy behind ``info`` (a ``ServerInfo``):
    ``info.execute_steps``, the setting the checkpoint is evaluated with; 8 (at most the chunk length) from a
    server that predates the field."""
    return int(getattr(info, "execute_steps", 0)) or min(8, int(info.chunk_length) or 8)


@dataclass(frozen=True)
class _Chunk:
    start: int  # environment step of actions[0]
    actions: np.ndarray  # float64 [L, D]

    @property
    def end(self) -> int:  # exclusive
        return self.start + self.actions.shape[0]


class ActionChunkExecutor:
    """Schedules inference and picks / blends the action for each environment step.

    Args:
        mode: ``"open_loop"`` or ``"blend"`` (see module docstring).
        open_loop_steps: k, steps between inferences (1 <= k <= chunk_length).
        chunk_length: expected actions per chunk (``ServerInfo.chunk_length``; 16 in the paper);
            ``None`` accepts any length >= k.
        blend_decay: exponential weight rate per step of prediction age, >= 0.
        blend_prefer: ``"older"`` (ACT) or ``"newer"`` (see module docstring).
        gripper_index: index of the binary gripper dimension (default: last); ``None`` disables
            binarisation.
        gripper_threshold: binarisation threshold of the blended gripper value.
    """

    def __init__(
        self,
        mode: str = "open_loop",
        open_loop_steps: int = 8,
        chunk_length: Optional[int] = 16,
        *,
        blend_decay: float = 0.1,
        blend_prefer: str = "older",
        gripper_index: Optional[int] = -1,
        gripper_threshold: float = 0.5,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if chunk_length is not None and chunk_length < 1:
            raise ValueError(f"chunk_length must be >= 1, got {chunk_length}")
        if open_loop_steps < 1 or (chunk_length is not None and open_loop_steps > chunk_length):
            raise ValueError(f"open_loop_steps must be in 1..chunk_length ({chunk_length}), got {open_loop_steps}")
        if not (math.isfinite(blend_decay) and blend_decay >= 0):
            raise ValueError(f"blend_decay must be finite and >= 0, got {blend_decay}")
        if blend_prefer not in ("older", "newer"):
            raise ValueError(f"blend_prefer must be 'older' or 'newer', got {blend_prefer!r}")
        self.mode = mode
        self.open_loop_steps = int(open_loop_steps)
        self.chunk_length = None if chunk_length is None else int(chunk_length)
        self.blend_decay = float(blend_decay)
        self.blend_prefer = blend_prefer
        self.gripper_index = gripper_index
        self.gripper_threshold = float(gripper_threshold)
        self._chunks: Deque[_Chunk] = deque()
        self._dims: Optional[int] = None

    @classmethod
    def for_server(cls, info: Any, mode: str = "open_loop", **kwargs: Any) -> "ActionChunkExecutor":
        """An executor for the policy behind ``info`` (a ``ServerInfo``): its ``chunk_length``, and
        ``open_loop_steps`` = :func:`server_execute_steps`. ``kwargs`` (e.g. ``open_loop_steps``,
        ``blend_prefer``) override."""
        kwargs.setdefault("open_loop_steps", server_execute_steps(info))
        kwargs.setdefault("chunk_length", int(info.chunk_length) or None)
        return cls(mode, **kwargs)

    # -- state -----------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget every stored chunk (call at the start of each episode)."""
        self._chunks.clear()
        self._dims = None

    @property
    def num_chunks(self) -> int:
        """Chunks currently stored."""
        return len(self._chunks)

    @property
    def latest_start(self) -> Optional[int]:
        """Environment step of the newest chunk's first action, or ``None`` when empty."""
        return self._chunks[-1].start if self._chunks else None

    def needs_inference(self, step: int) -> bool:
        """Whether a new chunk must be requested before :meth:`action_for` ``(step)``.

        True when nothing is stored, or ``step >= latest_start + open_loop_steps``, or the newest
        chunk does not cover ``step``. Raises ``ExecutorError`` if ``step`` precedes the newest
        chunk (time went backwards: a new episode without :meth:`reset`).
        """
        if not self._chunks:
            return True
        latest = self._chunks[-1]
        if step < latest.start:
            raise ExecutorError(
                f"step {step} precedes the newest chunk (starts at {latest.start}); call reset() for a new episode"
            )
        return step >= latest.start + self.open_loop_steps or step >= latest.end

    # -- input -----------------------------------------------------------------------------------

    def add_chunk(self, step_indices: Any, actions: Any) -> None:
        """Store a chunk: ``step_indices`` int ``[L]`` (consecutive, ``+1`` each), ``actions``
        float ``[L, D]`` (``actions[i]`` is for env step ``step_indices[i]``).

        A chunk starting at the same step as the newest one replaces it (a replayed response);
        one starting earlier than the newest is rejected. Chunks that can no longer contribute
        (ending before the new chunk starts; in open-loop mode, all older ones) are dropped.
        """
        steps = np.asarray(step_indices)
        acts = np.asarray(actions, dtype=np.float64)
        if steps.ndim != 1 or acts.ndim != 2 or acts.shape[0] != steps.shape[0]:
            raise ExecutorError(f"expected step_indices [L] and actions [L, D], got {steps.shape} and {acts.shape}")
        if steps.shape[0] == 0:
            raise ExecutorError("empty chunk")
        if steps.dtype.kind not in "iu" and not np.array_equal(steps, np.round(steps)):
            raise ExecutorError("step_indices must be integers")
        steps = steps.astype(np.int64)
        n = steps.shape[0]
        if self.chunk_length is not None and n != self.chunk_length:
            raise ExecutorError(f"chunk has {n} actions, expected chunk_length {self.chunk_length}")
        if n < self.open_loop_steps:
            raise ExecutorError(f"chunk has {n} actions, fewer than open_loop_steps {self.open_loop_steps}")
        if not np.array_equal(steps, steps[0] + np.arange(n)):
            raise ExecutorError(f"step_indices must be consecutive, got {steps.tolist()}")
        if not np.isfinite(acts).all():
            raise ExecutorError("actions contain NaN or infinite values")
        if self._dims is not None and acts.shape[1] != self._dims:
            raise ExecutorError(f"chunk has {acts.shape[1]} action dims, earlier chunks had {self._dims}")
        if self.gripper_index is not None and not -acts.shape[1] <= self.gripper_index < acts.shape[1]:
            raise ExecutorError(f"gripper_index {self.gripper_index} out of range for {acts.shape[1]} dims")
        start = int(steps[0])
        if self._chunks:
            latest = self._chunks[-1]
            if start < latest.start:
                raise ExecutorError(
                    f"chunk starts at step {start}, before the newest chunk ({latest.start}); "
                    "call reset() for a new episode"
                )
            if start == latest.start:
                self._chunks.pop()
        chunk = _Chunk(start, acts.copy())
        if self.mode == "open_loop":
            self._chunks.clear()
        else:
            while self._chunks and self._chunks[0].end <= start:
                self._chunks.popleft()
        self._chunks.append(chunk)
        self._dims = acts.shape[1]

    def add_step_result(self, result: Any) -> None:
        """``add_chunk(result.action_steps, result.actions)`` for a :class:`~atlasvla_client.client.StepResult`."""
        self.add_chunk(result.action_steps, result.actions)

    # -- output ----------------------------------------------------------------------------------

    def action_for(self, step: int) -> np.ndarray:
        """The action (float64 ``[D]``) to execute at environment step ``step``.

        Open loop: ``latest.actions[step - latest.start]`` for ``step`` in
        ``[latest.start, latest.start + open_loop_steps)``. Blend: the weighted mean over every
        stored chunk covering ``step``, gripper binarised. Raises ``ExecutorError`` if no chunk
        covers ``step`` (or, open loop, the open-loop window is used up: run inference first).
        """
        if not self._chunks:
            raise ExecutorError(f"no action for step {step}: no chunk stored (run inference first)")
        if self.mode == "open_loop":
            latest = self._chunks[-1]
            offset = step - latest.start
            if not 0 <= offset < self.open_loop_steps:
                raise ExecutorError(
                    f"no action for step {step}: the newest chunk starts at {latest.start} and is executed for "
                    f"{self.open_loop_steps} steps (open loop); run inference first"
                )
            return latest.actions[offset].copy()
        covering, w = self._covering(step)
        preds = np.stack([c.actions[step - c.start] for c in covering])
        out = (w[:, None] * preds).sum(axis=0)
        if self.gripper_index is not None:
            out[self.gripper_index] = 1.0 if out[self.gripper_index] >= self.gripper_threshold else 0.0
        return out

    def weights_for(self, step: int) -> np.ndarray:
        """Blend weights (oldest chunk first, summing to 1) used for ``step``; for inspection."""
        return self._covering(step)[1]

    def _covering(self, step: int) -> "tuple[List[_Chunk], np.ndarray]":
        covering = [c for c in self._chunks if c.start <= step < c.end]
        if not covering:
            spans = ", ".join(f"[{c.start}, {c.end})" for c in self._chunks) or "nothing"
            raise ExecutorError(f"no action for step {step}: stored chunks cover {spans}")
        ages = np.array([step - c.start for c in covering], dtype=np.float64)
        sign = 1.0 if self.blend_prefer == "older" else -1.0
        logits = sign * self.blend_decay * ages
        w = np.exp(logits - logits.max())  # numerically stable softmax-style normalisation
        return covering, w / w.sum()
