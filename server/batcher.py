"""Cross-episode batching over one or more inference worker threads that share the model.

Coroutines on the event loop submit steps (``await batcher.step(state, obs, key=episode_id, sample=...)``);
the worker thread takes the first waiting step, gathers more steps of other episodes (up to ``max_batch``,
waiting at most ``max_wait_ms`` after the first one was queued), and runs them as one ``policy.step``: the
vision encoder, backbone and both memory updates over all of them, the retrievals and the action expert only
over the steps that want an action chunk (``sample=True``; memory-only steps, ``sample=False``, get none). The
states are stacked along the batch and unstacked again, and each caller's future is resolved with its slice
and timings: a memory-only step as soon as the memories are updated, before the action expert samples the
chunks of the other steps in its batch.

How long to wait: the worker only waits while it has reason to expect more steps soon — the number of
episodes that stepped within the last second (or are being validated right now). A lone episode therefore
never waits, and ``max_batch=1`` disables batching entirely. Diffusion noise is seeded per (episode seed,
step), so batched and unbatched stepping give the same actions (tested).

With ``workers > 1`` each episode has a home worker (the one with the fewest episodes when it first steps; kept
until ``forget``), and each worker batches only its own episodes, so two batches run at once on two cores: the
model's forward pass only reads the shared weights (the kept weight copies of ``layers.derived`` are computed
idempotently), and every episode's state is its own. Loading the policy and :meth:`Batcher.call` run on worker 0,
between its batches; :meth:`Batcher.call_aside` runs calls that only read the config and a state (``new_state``,
``world_map``) on a thread of their own, so a StartEpisode does not wait behind a batch, which takes tens of
seconds with the paper preset on a CPU. ``longest_batch_s`` is the longest forward pass seen (the drain waits for
in-flight steps by it).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Callable, Generic, Optional, TypeVar, Union

import numpy as np
import torch

from atlasvla.model.policy import AtlasPolicy, Observation, PolicyState, StepOutput

__all__ = ["Batcher", "InferenceResult", "BatcherStopped"]

log = logging.getLogger("atlasvla.server.batcher")

_STOP = None  # the stop sentinel on the queue
_RECENT_WINDOW_S = 1.0


_T = TypeVar("_T")


class BatcherStopped(RuntimeError):
    """The inference worker is stopped (or the policy failed to load): no more steps or calls."""


@dataclass
class InferenceResult:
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
    __slots__ = ("state", "obs", "key", "sample", "loop", "future", "enqueued", "answered")

    def __init__(
        self,
        state: PolicyState,
        obs: Observation,
        key: str,
        sample: bool,
        loop: asyncio.AbstractEventLoop,
        future: asyncio.Future[InferenceResult],
    ) -> None:
        self.state = state
        self.obs = obs
        self.key = key
        self.sample = sample
        self.loop = loop
        self.future = future
        self.enqueued = time.perf_counter()
        self.answered = False  # resolved before the rest of its batch (a memory-only step beside sampling ones)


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


class _Worker:
    """One inference thread's queue and batching hints."""

    def __init__(self, index: int) -> None:
        self.index = index
        self.q: queue.SimpleQueue[_Item] = queue.SimpleQueue()
        self.thread: Optional[threading.Thread] = None
        self.recent: dict[str, float] = {}  # episode id -> when it last stepped here (perf_counter)
        self.incoming = 0  # steps for this worker received but not yet queued (being validated)
        self.homed = 0  # episodes whose home this is


class Batcher:
    """Inference worker threads (``workers``, ``threads`` torch threads each): worker 0 loads the policy with
    ``loader``; all of them serve steps, worker 0 also the calls."""

    def __init__(
        self,
        loader: Callable[[], AtlasPolicy],
        *,
        max_batch: int = 8,
        max_wait_ms: float = 2.0,
        threads: int = 2,
        workers: Union[int, Callable[[AtlasPolicy], int]] = 1,
        on_batch: Optional[Callable[[int, float], None]] = None,
    ) -> None:
        self._loader = loader
        self.max_batch = max(1, int(max_batch))
        self.max_wait_s = max(0.0, float(max_wait_ms)) / 1000.0
        self.threads = int(threads)
        self.on_batch = on_batch  # called in a worker with (batch_size, model seconds)
        self.policy: Optional[AtlasPolicy] = None  # set on worker 0 once loaded
        # a count, or a function of the loaded policy that gives it (the extra workers start once it is loaded)
        self._choose_workers = workers if callable(workers) else None
        self._workers = [_Worker(i) for i in range(1 if callable(workers) else max(1, int(workers)))]
        self._home: dict[str, _Worker] = {}  # episode id -> its worker
        self._lock = threading.Lock()
        self._stopped = False
        self.loaded = threading.Event()
        self.load_error: Optional[BaseException] = None
        self.longest_batch_s = 0.0  # the longest forward pass seen (warm-up included, see record_batch)
        self._aside = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="atlasvla-aside")

    @property
    def workers(self) -> int:
        return len(self._workers)

    @property
    def started(self) -> bool:
        return self._workers[0].thread is not None

    def queued(self) -> int:
        """Steps and calls waiting on the workers' queues (approximate while they run)."""
        return sum(w.q.qsize() for w in self._workers)

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        for w in self._workers:
            self._start_worker(w)

    def _start_worker(self, w: _Worker) -> None:
        name = "atlasvla-inference" if w.index == 0 else f"atlasvla-inference-{w.index}"
        w.thread = threading.Thread(target=self._run, args=(w,), name=name, daemon=True)
        w.thread.start()

    def _add_workers(self, policy: AtlasPolicy) -> None:
        """With a worker count chosen by the loaded policy: start the extra workers (on worker 0, after loading)."""
        if self._choose_workers is None:
            return
        n = max(1, int(self._choose_workers(policy)))
        if self._stopped:
            return
        extra = [_Worker(i) for i in range(len(self._workers), n)]
        with self._lock:
            self._workers = self._workers + extra
        for w in extra:
            self._start_worker(w)
        log.info("%d inference worker%s", n, "s" if n > 1 else "")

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
        for w in self._workers:
            w.q.put(_STOP)
        end = None if timeout is None else time.monotonic() + timeout
        for w in self._workers:
            if w.thread is not None:
                w.thread.join(None if end is None else max(0.0, end - time.monotonic()))
        self._aside.shutdown(wait=False, cancel_futures=True)

    def record_batch(self, seconds: float) -> None:
        """A forward pass took ``seconds`` (the warm-up's steps report theirs here too)."""
        self.longest_batch_s = max(self.longest_batch_s, float(seconds))

    # -- hints -------------------------------------------------------------------------------------
    @contextlib.contextmanager
    def expecting(self, key: str = "") -> Iterator[None]:
        """Inside, a step of episode ``key`` is on its way (being validated): its worker waits for it to batch."""
        with self._lock:
            w = self._route(key)
            w.incoming += 1
        try:
            yield
        finally:
            with self._lock:
                w.incoming -= 1

    def forget(self, key: str) -> None:
        """An episode ended: stop expecting steps from it and free its place on its worker."""
        with self._lock:
            home = self._home.pop(key, None)
            if home is not None:
                home.homed -= 1
            for w in self._workers:
                w.recent.pop(key, None)

    def home_of(self, key: str) -> int:
        """The index of episode ``key``'s worker (assigning one if it has none)."""
        with self._lock:
            return self._route(key).index

    def _route(self, key: str) -> _Worker:
        """Episode ``key``'s worker; a new episode goes to the worker with the fewest. Called under _lock."""
        if len(self._workers) == 1 or not key:
            return self._workers[0]
        w = self._home.get(key)
        if w is None:
            w = min(self._workers, key=lambda x: (x.homed, x.index))
            self._home[key] = w
            w.homed += 1
        return w

    # -- submission ------------------------------------------------------------------------------
    def submit(
        self, state: PolicyState, obs: Observation, key: str, sample: bool = True
    ) -> asyncio.Future[InferenceResult]:
        """Queue a step of episode ``key`` (state of batch 1) with ``obs``: the future of its result, set on the
        running loop. ``sample=False`` updates the memories only and returns no actions."""
        if self._stopped:
            raise BatcherStopped("inference worker stopped")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[InferenceResult] = loop.create_future()
        with self._lock:
            w = self._route(key)
        w.q.put(_StepItem(state, obs, key, sample, loop, fut))
        return fut

    async def step(self, state: PolicyState, obs: Observation, key: str, sample: bool = True) -> InferenceResult:
        """`submit`, awaited."""
        return await self.submit(state, obs, key, sample)

    async def call(self, fn: Callable[[AtlasPolicy], _T]) -> _T:
        """Run ``fn(policy)`` on the worker thread (between batches) and return its result."""
        if self._stopped:
            raise BatcherStopped("inference worker stopped")
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[_T] = loop.create_future()
        self._workers[0].q.put(_CallItem(fn, loop, fut))
        return await fut

    async def call_aside(self, fn: Callable[[AtlasPolicy], _T]) -> _T:
        """Run ``fn(policy)`` on the side thread, beside the batches: only for calls that read the policy's
        config and a state and touch no weights (``new_state``, ``world_map``)."""
        if self._stopped:
            raise BatcherStopped("inference worker stopped")
        policy = self.policy
        if policy is None:
            raise BatcherStopped("the policy is not loaded")

        def run() -> _T:
            with torch.no_grad():
                return fn(policy)

        return await asyncio.get_running_loop().run_in_executor(self._aside, run)

    # -- worker ----------------------------------------------------------------------------------
    def _expected(self, w: _Worker, now: float) -> int:
        with self._lock:
            recent = 0
            stale = []
            for k, t in w.recent.items():
                if now - t <= _RECENT_WINDOW_S:
                    recent += 1
                else:
                    stale.append(k)
            for k in stale:
                del w.recent[k]
            return max(recent, w.incoming)

    def _run(self, w: _Worker) -> None:
        torch.set_num_threads(self.threads)
        if w.index == 0:
            try:
                with torch.no_grad():
                    policy = self._loader()
            except BaseException as exc:  # reported to the server, which exits
                log.debug("loading the policy failed", exc_info=True)
                self.load_error = exc
                self.loaded.set()
                self._drain_failed(w)
                return
            self.policy = policy
            self._add_workers(policy)
            self.loaded.set()
        else:
            self.loaded.wait()
            if self.policy is None:
                self._drain_failed(w)
                return
            policy = self.policy
        deferred: list[_CallItem[Any]] = []
        q = w.q
        while True:
            item = q.get()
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
                    target = min(self.max_batch, self._expected(w, now))
                    try:
                        if len(batch) >= target or now >= deadline:
                            nxt = q.get_nowait()
                        else:
                            nxt = q.get(timeout=max(0.0, deadline - now))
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
            self._run_batch(policy, w, batch)  # one policy.step: both memories for all, chunks for those that sample
            for c in deferred:
                self._run_call(policy, c)
            deferred.clear()
            if stop_after:
                break
        # finish anything still queued after the stop sentinel (in-flight steps complete)
        while True:
            try:
                nxt = q.get_nowait()
            except queue.Empty:
                break
            if isinstance(nxt, _CallItem):
                self._run_call(policy, nxt)
            elif isinstance(nxt, _StepItem):
                self._run_batch(policy, w, [nxt])

    def _drain_failed(self, w: _Worker) -> None:
        """After a failed load: fail every submission to ``w`` with BatcherStopped until stopped."""
        while True:
            try:
                it = w.q.get(timeout=0.1 if not self._stopped else 0)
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

    def _forward(self, policy: AtlasPolicy, batch: list[_StepItem]) -> list[InferenceResult]:
        """One policy step over ``batch`` (sampling and memory-only steps together): ``policy.observe``, then
        ``policy.act``. In a batch of both, the memory-only steps are answered (``answered``) between the two, as
        soon as the memories are updated, before the action expert samples the others' chunks."""
        n = len(batch)
        t0 = time.perf_counter()
        flags = [it.sample for it in batch]
        states: list[PolicyState] = []
        mixed = any(flags) and not all(flags)

        def result(out: StepOutput, i: int, model_s: float) -> InferenceResult:
            return InferenceResult(
                actions=out.actions[i] if out.sampled[i] else np.zeros((0, out.actions.shape[-1]), np.float32),
                state=states[i],
                world_tokens=int(out.world_tokens[i]),
                world_anchored=int(out.world_anchored[i]),
                ego_entries=int(out.ego_entries[i]),
                queue_s=max(0.0, t0 - batch[i].enqueued),
                model_s=model_s,
                model_preprocess_ms=float(out.preprocess_ms),
                batch_size=n,
            )

        with torch.no_grad():
            state = batch[0].state if n == 1 else PolicyState.stack([it.state for it in batch])
            observed = policy.observe(state, [it.obs for it in batch], sample=flags[0] if n == 1 else flags)
            states.extend([observed.output.state] if n == 1 else observed.output.state.unstack())
            if mixed:  # the memory-only steps are done: answered before the others' chunks are sampled
                model_s = time.perf_counter() - t0
                for i, it in enumerate(batch):
                    if not it.sample:
                        it.answered = True
                        it.loop.call_soon_threadsafe(_resolve, it.future, result(observed.output, i, model_s), None)
            out = policy.act(observed)
        model_s = time.perf_counter() - t0
        return [result(out, i, model_s) for i in range(n)]

    def _run_batch(self, policy: AtlasPolicy, w: _Worker, batch: list[_StepItem]) -> None:
        try:
            results = self._forward(policy, batch)
        except BaseException as exc:
            left = [it for it in batch if not it.answered]  # memory-only steps answered before the failure stand
            if len(batch) == 1:
                for it in left:
                    it.loop.call_soon_threadsafe(_resolve, it.future, None, exc)
                return
            # isolate the failure: step each episode alone so only the culprit fails
            log.warning("batched step of %d failed (%s); retrying one by one", len(batch), exc)
            for it in left:
                self._run_batch(policy, w, [it])
            return
        now = time.perf_counter()
        self.record_batch(results[0].model_s)
        with self._lock:
            for it in batch:
                w.recent[it.key] = now
        for it, res in zip(batch, results):
            if not it.answered:
                it.loop.call_soon_threadsafe(_resolve, it.future, res, None)
        if self.on_batch is not None:
            try:
                self.on_batch(len(batch), results[0].model_s)
            except Exception:
                log.warning("on_batch hook failed", exc_info=True)
