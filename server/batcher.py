"""Cross-episode batching: one inference worker thread owns the model.

Coroutines on the event loop submit steps (``await batcher.step(state, obs, key=episode_id, sample=...)``);
the worker thread takes the first waiting step, gathers more steps of other episodes (up to ``max_batch``,
waiting at most ``max_wait_ms`` after the first one was queued), and runs them as one ``policy.step``: the
vision encoder, backbone and both memory updates over all of them, the retrievals and the action expert only
over the steps that want an action chunk (``sample=True``; memory-only steps, ``sample=False``, get none). The
states are stacked along the batch and unstacked again, and each caller's future is resolved with its slice
and timings.

How long to wait: the worker only waits while it has reason to expect more steps soon — the number of
episodes that stepped within the last second (or are being validated right now). A lone episode therefore
never waits, and ``max_batch=1`` disables batching entirely. Diffusion noise is seeded per (episode seed,
step), so batched and unbatched stepping give the same actions (tested).

Anything else that touches the model (loading it, ``new_state``, ``world_map``) also runs on the worker
through :meth:`Batcher.call`, so the model is never used from two threads.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Generic, Optional, TypeVar, Union

import numpy as np
import torch

from atlasvla.model.policy import AtlasPolicy, Observation, PolicyState

__all__ = ["Batcher", "StepResult", "BatcherStopped"]

log = logging.getLogger("atlasvla.server.batcher")

_STOP = None  # the stop sentinel on the queue
_RECENT_WINDOW_S = 1.0


_T = TypeVar("_T")


class BatcherStopped(RuntimeError):
    """The inference worker is stopped (or the policy failed to load): no more steps or calls."""


@dataclass
class StepResult:
    """One episode's share of a batched ``policy.step``."""

    actions: np.ndarray  # float32 [chunk_len, action_dim]; [0, action_dim] for a memory-only step
    state: PolicyState  # the new state (batch 1)
    world_tokens: int
    world_anchored: int
    ego_entries: int
    queue_s: float  # enqueued -> batch forward started
    model_s: float  # wall time of the batched forward (stack + step + unstack)
    model_preprocess_ms: float  # the model's own preprocess time for the whole batch
    batch_size: int  # episodes in the policy.step that served this one


class _StepItem:
    __slots__ = ("state", "obs", "key", "sample", "loop", "future", "enqueued")

    def __init__(
        self,
        state: PolicyState,
        obs: Observation,
        key: str,
        sample: bool,
        loop: asyncio.AbstractEventLoop,
        future: asyncio.Future[StepResult],
    ) -> None:
        self.state = state
        self.obs = obs
        self.key = key
        self.sample = sample
        self.loop = loop
        self.future = future
        self.enqueued = time.perf_counter()


class _CallItem(Generic[_T]):
    __slots__ = ("fn", "loop", "future")

    def __init__(
        self, fn: Callable[[AtlasPolicy], _T], loop: asyncio.AbstractEventLoop, future: asyncio.Future[_T]
    ) -> None:
        self.fn = fn
        self.loop = loop
        self.future = future


_Item = Union[_StepItem, "_CallItem[Any]", None]  # None: _STOP


def _resolve(future: asyncio.Future[Any], result: Any, exc: Optional[BaseException]) -> None:
    if future.done():
        return
    if exc is not None:
        future.set_exception(exc)
    else:
        future.set_result(result)


class Batcher:
    """The one inference worker thread: it loads the policy with ``loader`` and serves steps and calls."""

    def __init__(
        self,
        loader: Callable[[], AtlasPolicy],
        *,
        max_batch: int = 8,
        max_wait_ms: float = 2.0,
        threads: int = 2,
        on_batch: Optional[Callable[[int, float], None]] = None,
    ) -> None:
        self._loader = loader
        self.max_batch = max(1, int(max_batch))
        self.max_wait_s = max(0.0, float(max_wait_ms)) / 1000.0
        self.threads = int(threads)
        self.on_batch = on_batch  # called in the worker with (batch_size, model seconds)
        self.policy: Optional[AtlasPolicy] = None  # set on the worker once loaded
        self._q: queue.SimpleQueue[_Item] = queue.SimpleQueue()
        self._thread: Optional[threading.Thread] = None
        self._recent: dict[str, float] = {}  # episode id -> when it last stepped (perf_counter)
        self._incoming = 0  # steps received but not yet queued (being validated); a batching hint
        self._lock = threading.Lock()
        self._stopped = False
        self.loaded = threading.Event()
        self.load_error: Optional[BaseException] = None

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="atlasvla-inference", daemon=True)
        self._thread.start()

    async def wait_loaded(self) -> AtlasPolicy:
        """The loaded policy; raises what the loader raised."""
        await asyncio.get_running_loop().run_in_executor(None, self.loaded.wait)
        if self.load_error is not None:
            raise self.load_error
        if self.policy is None:  # loaded is set only after the policy or load_error
            raise BatcherStopped("the inference worker ended before loading the policy")
        return self.policy

    def stop(self, timeout: Optional[float] = 30.0) -> None:
        """Finish everything queued, then end the worker thread."""
        self._stopped = True
        self._q.put(_STOP)
        if self._thread is not None:
            self._thread.join(timeout)

    # -- hints -------------------------------------------------------------------------------------
    def incoming(self, delta: int) -> None:
        """Steps being validated right now (+1 before, -1 after): the worker waits for them to batch."""
        with self._lock:
            self._incoming += delta

    def forget(self, key: str) -> None:
        """An episode ended: stop expecting steps from it."""
        with self._lock:
            self._recent.pop(key, None)

    # -- submission ------------------------------------------------------------------------------
    async def step(self, state: PolicyState, obs: Observation, key: str, sample: bool = True) -> StepResult:
        """Step episode ``key`` (state of batch 1) with ``obs``; ``sample=False`` updates the memories only
        and returns no actions."""
        if self._stopped:
            raise BatcherStopped("inference worker stopped")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[StepResult] = loop.create_future()
        self._q.put(_StepItem(state, obs, key, sample, loop, fut))
        return await fut

    async def call(self, fn: Callable[[AtlasPolicy], _T]) -> _T:
        """Run ``fn(policy)`` on the worker thread (between batches) and return its result."""
        if self._stopped:
            raise BatcherStopped("inference worker stopped")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[_T] = loop.create_future()
        self._q.put(_CallItem(fn, loop, fut))
        return await fut

    # -- worker ----------------------------------------------------------------------------------
    def _expected(self, now: float) -> int:
        with self._lock:
            recent = 0
            stale = []
            for k, t in self._recent.items():
                if now - t <= _RECENT_WINDOW_S:
                    recent += 1
                else:
                    stale.append(k)
            for k in stale:
                del self._recent[k]
            return max(recent, self._incoming)

    def _run(self) -> None:
        torch.set_num_threads(self.threads)
        try:
            with torch.no_grad():
                policy = self._loader()
        except BaseException as exc:  # reported to the server, which exits
            log.debug("loading the policy failed", exc_info=True)
            self.load_error = exc
            self.loaded.set()
            self._drain_failed()
            return
        self.policy = policy
        self.loaded.set()
        deferred: list[_CallItem[Any]] = []
        while True:
            item = self._q.get()
            if item is None:  # _STOP
                break
            if isinstance(item, _CallItem):
                self._run_call(policy, item)
                continue
            batch = [item]
            stop_after = False
            if self.max_batch > 1:
                deadline = item.enqueued + self.max_wait_s
                while len(batch) < self.max_batch:
                    now = time.perf_counter()
                    target = min(self.max_batch, self._expected(now))
                    try:
                        if len(batch) >= target or now >= deadline:
                            nxt = self._q.get_nowait()
                        else:
                            nxt = self._q.get(timeout=max(0.0, deadline - now))
                    except queue.Empty:
                        if len(batch) >= target or time.perf_counter() >= deadline:
                            break
                        continue
                    if nxt is None:  # _STOP
                        stop_after = True
                        break
                    if isinstance(nxt, _CallItem):
                        deferred.append(nxt)
                        continue
                    batch.append(nxt)
            self._run_gathered(policy, batch)
            for c in deferred:
                self._run_call(policy, c)
            deferred.clear()
            if stop_after:
                break
        # finish anything still queued after the stop sentinel (in-flight steps complete)
        while True:
            try:
                nxt = self._q.get_nowait()
            except queue.Empty:
                break
            if isinstance(nxt, _CallItem):
                self._run_call(policy, nxt)
            elif isinstance(nxt, _StepItem):
                self._run_batch(policy, [nxt])

    def _drain_failed(self) -> None:
        """After a failed load: fail every submission with BatcherStopped until stopped."""
        while True:
            try:
                it = self._q.get(timeout=0.1 if not self._stopped else 0)
            except queue.Empty:
                if self._stopped:
                    return
                continue
            if it is None:  # _STOP
                return
            it.loop.call_soon_threadsafe(_resolve, it.future, None, BatcherStopped("the policy failed to load"))

    def _run_call(self, policy: AtlasPolicy, item: _CallItem[Any]) -> None:
        try:
            with torch.no_grad():
                res = item.fn(policy)
        except BaseException as exc:  # handed to the caller
            item.loop.call_soon_threadsafe(_resolve, item.future, None, exc)
            return
        item.loop.call_soon_threadsafe(_resolve, item.future, res, None)

    def _run_gathered(self, policy: AtlasPolicy, batch: list[_StepItem]) -> None:
        """Run the gathered steps as one ``policy.step``: perception and both memory updates for all of them,
        the action expert for those that sample."""
        self._run_batch(policy, batch)

    def _forward(self, policy: AtlasPolicy, batch: list[_StepItem]) -> list[StepResult]:
        """One ``policy.step`` over ``batch`` (sampling and memory-only steps together)."""
        n = len(batch)
        t0 = time.perf_counter()
        with torch.no_grad():
            state = batch[0].state if n == 1 else PolicyState.stack([it.state for it in batch])
            flags = [it.sample for it in batch]
            out = policy.step(state, [it.obs for it in batch], sample=flags[0] if n == 1 else flags)
            states = [out.state] if n == 1 else out.state.unstack()
        model_s = time.perf_counter() - t0
        empty = np.zeros((0, out.actions.shape[-1]), np.float32)
        return [
            StepResult(
                actions=out.actions[i] if out.sampled[i] else empty,
                state=states[i],
                world_tokens=int(out.world_tokens[i]),
                world_anchored=int(out.world_anchored[i]),
                ego_entries=int(out.ego_entries[i]),
                queue_s=max(0.0, t0 - it.enqueued),
                model_s=model_s,
                model_preprocess_ms=float(out.preprocess_ms),
                batch_size=n,
            )
            for i, it in enumerate(batch)
        ]

    def _run_batch(self, policy: AtlasPolicy, batch: list[_StepItem]) -> None:
        try:
            results = self._forward(policy, batch)
        except BaseException as exc:
            if len(batch) == 1:
                it = batch[0]
                it.loop.call_soon_threadsafe(_resolve, it.future, None, exc)
                return
            # isolate the failure: step each episode alone so only the culprit fails
            log.warning("batched step of %d failed (%s); retrying one by one", len(batch), exc)
            for it in batch:
                self._run_batch(policy, [it])
            return
        now = time.perf_counter()
        with self._lock:
            for it in batch:
                self._recent[it.key] = now
        for it, res in zip(batch, results):
            it.loop.call_soon_threadsafe(_resolve, it.future, res, None)
        if self.on_batch is not None:
            try:
                self.on_batch(len(batch), results[0].model_s)
            except Exception:
                log.warning("on_batch hook failed", exc_info=True)
