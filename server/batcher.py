"""Cross-episode batching: one inference worker thread owns the model.

Coroutines on the event loop submit steps (``await batcher.step(state, obs, key=episode_id)``); the worker
thread takes the first waiting step, gathers more steps of other episodes (up to ``max_batch``, waiting at most
``max_wait_ms`` after the first one was queued), stacks their states along the batch, runs one
``policy.step``, unstacks, and resolves each caller's future with its slice and timings.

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
from typing import Any, Callable, Optional

__all__ = ["Batcher", "StepResult", "BatcherStopped"]

log = logging.getLogger("atlasvla.server.batcher")

_STOP = object()
_RECENT_WINDOW_S = 1.0


class BatcherStopped(RuntimeError):
    pass


@dataclass
class StepResult:
    actions: Any  # np.float32 [chunk_len, action_dim]
    state: Any  # new PolicyState (batch 1)
    world_tokens: int
    world_anchored: int
    ego_entries: int
    queue_s: float  # enqueued -> batch forward started
    model_s: float  # wall time of the batched forward (stack + step + unstack)
    model_preprocess_ms: float  # the model's own preprocess time for the whole batch
    batch_size: int


class _StepItem:
    __slots__ = ("state", "obs", "key", "loop", "future", "enqueued")

    def __init__(self, state, obs, key, loop, future) -> None:
        self.state = state
        self.obs = obs
        self.key = key
        self.loop = loop
        self.future = future
        self.enqueued = time.perf_counter()


class _CallItem:
    __slots__ = ("fn", "loop", "future")

    def __init__(self, fn, loop, future) -> None:
        self.fn = fn
        self.loop = loop
        self.future = future


def _resolve(future: asyncio.Future, result: Any, exc: Optional[BaseException]) -> None:
    if future.done():
        return
    if exc is not None:
        future.set_exception(exc)
    else:
        future.set_result(result)


class Batcher:
    def __init__(
        self,
        loader: Callable[[], Any],
        *,
        max_batch: int = 8,
        max_wait_ms: float = 10.0,
        threads: int = 2,
        on_batch: Optional[Callable[[int, float], None]] = None,
    ) -> None:
        self._loader = loader
        self.max_batch = max(1, int(max_batch))
        self.max_wait_s = max(0.0, float(max_wait_ms)) / 1000.0
        self.threads = int(threads)
        self.on_batch = on_batch  # called in the worker with (batch_size, model seconds)
        self.policy: Any = None
        self._state_cls: Any = None
        self._q: "queue.SimpleQueue[Any]" = queue.SimpleQueue()
        self._thread: Optional[threading.Thread] = None
        self._recent: dict[Any, float] = {}
        self._incoming = 0  # steps received but not yet queued (being validated); a batching hint
        self._lock = threading.Lock()
        self._stopped = False
        self.loaded = threading.Event()
        self.load_error: Optional[BaseException] = None

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="atlasvla-inference", daemon=True)
        self._thread.start()

    async def wait_loaded(self) -> Any:
        await asyncio.get_running_loop().run_in_executor(None, self.loaded.wait)
        if self.load_error is not None:
            raise self.load_error
        return self.policy

    def stop(self, timeout: Optional[float] = 30.0) -> None:
        """Finish everything queued, then end the worker thread."""
        self._stopped = True
        self._q.put(_STOP)
        if self._thread is not None:
            self._thread.join(timeout)

    # -- hints -------------------------------------------------------------------------------------
    def incoming(self, delta: int) -> None:
        with self._lock:
            self._incoming += delta

    def forget(self, key: Any) -> None:
        with self._lock:
            self._recent.pop(key, None)

    # -- submission ------------------------------------------------------------------------------
    async def step(self, state: Any, obs: Any, key: Any) -> StepResult:
        if self._stopped:
            raise BatcherStopped("inference worker stopped")
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._q.put(_StepItem(state, obs, key, loop, fut))
        return await fut

    async def call(self, fn: Callable[[Any], Any]) -> Any:
        """Run ``fn(policy)`` on the worker thread (between batches) and return its result."""
        if self._stopped:
            raise BatcherStopped("inference worker stopped")
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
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
        import torch

        torch.set_num_threads(self.threads)
        try:
            with torch.no_grad():
                self.policy = self._loader()
            from atlasvla.model.policy import PolicyState

            self._state_cls = PolicyState
        except BaseException as exc:  # reported to the server, which exits
            log.debug("loading the policy failed", exc_info=True)
            self.load_error = exc
            self.loaded.set()
            self._drain_failed(exc)
            return
        self.loaded.set()
        deferred: list[_CallItem] = []
        while True:
            item = self._q.get()
            if item is _STOP:
                break
            if isinstance(item, _CallItem):
                self._run_call(item)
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
                    if nxt is _STOP:
                        stop_after = True
                        break
                    if isinstance(nxt, _CallItem):
                        deferred.append(nxt)
                        continue
                    batch.append(nxt)
            self._run_batch(batch)
            for c in deferred:
                self._run_call(c)
            deferred.clear()
            if stop_after:
                break
        # finish anything still queued after the stop sentinel (in-flight steps complete)
        leftovers = []
        while True:
            try:
                nxt = self._q.get_nowait()
            except queue.Empty:
                break
            if nxt is not _STOP:
                leftovers.append(nxt)
        for it in leftovers:
            if isinstance(it, _CallItem):
                self._run_call(it)
            else:
                self._run_batch([it])

    def _drain_failed(self, exc: BaseException) -> None:
        while True:
            try:
                it = self._q.get(timeout=0.1 if not self._stopped else 0)
            except queue.Empty:
                if self._stopped:
                    return
                continue
            if it is _STOP:
                return
            it.loop.call_soon_threadsafe(_resolve, it.future, None, BatcherStopped("the policy failed to load"))

    def _run_call(self, item: _CallItem) -> None:
        import torch

        try:
            with torch.no_grad():
                res = item.fn(self.policy)
            item.loop.call_soon_threadsafe(_resolve, item.future, res, None)
        except BaseException as exc:
            item.loop.call_soon_threadsafe(_resolve, item.future, None, exc)

    def _forward(self, batch: list[_StepItem]) -> list[StepResult]:
        import torch

        n = len(batch)
        t0 = time.perf_counter()
        with torch.no_grad():
            if n == 1:
                state = batch[0].state
            else:
                state = self._state_cls.stack([it.state for it in batch])
            out = self.policy.step(state, [it.obs for it in batch])
            states = [out.state] if n == 1 else out.state.unstack()
        t1 = time.perf_counter()
        model_s = t1 - t0
        results = []
        for i, it in enumerate(batch):
            results.append(
                StepResult(
                    actions=out.actions[i],
                    state=states[i],
                    world_tokens=int(out.world_tokens[i]),
                    world_anchored=int(out.world_anchored[i]),
                    ego_entries=int(out.ego_entries[i]),
                    queue_s=max(0.0, t0 - it.enqueued),
                    model_s=model_s,
                    model_preprocess_ms=float(out.preprocess_ms),
                    batch_size=n,
                )
            )
        return results

    def _run_batch(self, batch: list[_StepItem]) -> None:
        try:
            results = self._forward(batch)
        except BaseException as exc:
            if len(batch) == 1:
                it = batch[0]
                it.loop.call_soon_threadsafe(_resolve, it.future, None, exc)
                return
            # isolate the failure: step each episode alone so only the culprit fails
            log.warning("batched step of %d failed (%s); retrying one by one", len(batch), exc)
            for it in batch:
                self._run_batch([it])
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
            except Exception:  # pragma: no cover
                log.debug("on_batch hook failed", exc_info=True)
