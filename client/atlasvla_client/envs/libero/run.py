"""LIBERO suites through the policy service: tasks x official initial states, one results JSON.

The official protocol is every task of a suite (10) on every initial state (50), each one episode of at
most :data:`MAX_STEPS` policy steps after :data:`~.bridge.DEFAULT_NUM_STEPS_WAIT` no-op steps, success
judged by the simulator. :func:`evaluate` runs any subset of it, in one process or in ``workers``
processes (each with its own LIBERO env and its own gRPC channel), and rewrites the results JSON after
every finished episode (or batch of episodes, with workers), so an interrupted run resumes where it stopped.

Results JSON (``format`` ``"atlasvla-libero-eval"``, ``version`` 1)::

    {"format", "version", "suite", "target",
     "protocol": {"max_steps", "num_steps_wait", "image_size", "send_depth", "executor": {...},
                  "task_order_index": 0},
     "episodes": [{"suite", "task_id", "init_state", "instruction", "success", "steps", "max_steps",
                   "inferences", "latency_ms": {p50_ms, ...}, "server_latency_ms": {...}, "episode_id",
                   "video", "wall_s", "latencies_ms": [every call, ms]}, ...],    # sorted by task, state
     "tasks": [{"task_id", "instruction", "episodes", "successes", "success_rate", "mean_steps"}, ...],
     "num_episodes", "successes", "success_rate", "latency_ms": {...}}         # over every call
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

from atlasvla_client.latency import latency_summary

from .bridge import DEFAULT_NUM_STEPS_WAIT

log = logging.getLogger(__name__)

__all__ = ["FORMAT", "MAX_STEPS", "EvalSettings", "evaluate", "format_table", "parse_range", "summarise"]

FORMAT = "atlasvla-libero-eval"

#: Policy steps per episode in LIBERO's published evaluations, per suite (after the settling steps).
MAX_STEPS: Dict[str, int] = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}


def parse_range(text: str) -> List[int]:
    """``"0-9"``, ``"3"``, ``"0,2,5-7"`` -> sorted unique ints (ranges inclusive)."""
    out: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo_s, hi_s = part.split("-", 1)
            lo, hi = int(lo_s), int(hi_s)
            if hi < lo:
                raise ValueError(f"empty range {part!r}")
            out.update(range(lo, hi + 1))
        else:
            out.add(int(part))
    if not out or min(out) < 0:
        raise ValueError(f"expected non-negative indices like 0-9 or 0,3,5, got {text!r}")
    return sorted(out)


@dataclass
class EvalSettings:
    """What an evaluation runs: the protocol part must match when a results JSON is resumed.

    ``client``: keyword arguments of :class:`~atlasvla_client.client.PolicyClient` (token, TLS files,
    timeouts); ``executor``: of :class:`~atlasvla_client.executor.ActionChunkExecutor`.
    """

    target: str
    suite: str
    tasks: List[int]
    init_states: List[int]
    max_steps: Optional[int] = None
    num_steps_wait: int = DEFAULT_NUM_STEPS_WAIT
    image_size: int = 128
    send_depth: bool = True
    executor: Dict[str, Any] = field(default_factory=lambda: {"mode": "open_loop", "open_loop_steps": 8})
    client: Dict[str, Any] = field(default_factory=dict)
    video_dir: Optional[str] = None
    third_person: bool = False
    workers: int = 1

    @property
    def steps_limit(self) -> int:
        """``max_steps``, or the suite's official limit."""
        if self.max_steps is not None:
            return int(self.max_steps)
        if self.suite not in MAX_STEPS:
            raise ValueError(f"no official max_steps for suite {self.suite!r}; give max_steps")
        return MAX_STEPS[self.suite]

    def protocol(self) -> Dict[str, Any]:
        """The settings that decide the results (recorded in, and checked against, the JSON)."""
        return {
            "max_steps": self.steps_limit,
            "num_steps_wait": int(self.num_steps_wait),
            "image_size": int(self.image_size),
            "send_depth": bool(self.send_depth),
            "executor": dict(self.executor),
            "task_order_index": 0,
        }


def _video_path(settings: EvalSettings, task_id: int, init_state: int) -> Optional[str]:
    if not settings.video_dir:
        return None
    return os.path.join(settings.video_dir, f"{settings.suite}_task{task_id:02d}_init{init_state:02d}.mp4")


def _run_task(
    settings: EvalSettings, task_id: int, init_states: Sequence[int], on_episode: Optional[Callable[[dict], None]]
) -> List[Dict[str, Any]]:
    """Episodes of one task (one env, one client); records in the results-JSON form."""
    from atlasvla_client.client import PolicyClient
    from atlasvla_client.executor import ActionChunkExecutor

    from .bridge import run_libero_episode
    from .env import LiberoEnv

    records: List[Dict[str, Any]] = []
    env = LiberoEnv(settings.suite, task_id, image_size=settings.image_size)
    try:
        with PolicyClient(settings.target, **settings.client) as client:
            for i in init_states:
                video = _video_path(settings, task_id, i)
                res = run_libero_episode(
                    client,
                    env,
                    i,
                    settings.steps_limit,
                    ActionChunkExecutor(**settings.executor),
                    num_steps_wait=settings.num_steps_wait,
                    send_depth=settings.send_depth,
                    record=video is not None,
                    third_person=settings.third_person,
                    video_path=video,
                )
                rec = res.to_json()
                rec["latencies_ms"] = [round(x, 3) for x in res.latencies]
                records.append(rec)
                if on_episode is not None:
                    on_episode(rec)
    finally:
        env.close()
    return records


def _worker(settings_dict: Dict[str, Any], task_id: int, init_states: List[int]) -> List[Dict[str, Any]]:
    logging.basicConfig(level=logging.WARNING)
    return _run_task(EvalSettings(**settings_dict), task_id, init_states, None)


def summarise(episodes: Iterable[Dict[str, Any]]) -> Dict[str, Any]:
    """Per-task and overall success and latency of episode records."""
    eps = sorted(episodes, key=lambda r: (r["task_id"], r["init_state"]))
    tasks: Dict[int, Dict[str, Any]] = {}
    calls: List[float] = []
    for r in eps:
        t = tasks.setdefault(
            r["task_id"],
            {"task_id": r["task_id"], "instruction": r["instruction"], "episodes": 0, "successes": 0, "_steps": 0},
        )
        t["episodes"] += 1
        t["successes"] += int(bool(r["success"]))
        t["_steps"] += int(r["steps"])
        calls.extend(r.get("latencies_ms", []))
    rows = []
    for t in sorted(tasks.values(), key=lambda x: x["task_id"]):
        steps = t.pop("_steps")
        t["success_rate"] = t["successes"] / t["episodes"]
        t["mean_steps"] = steps / t["episodes"]
        rows.append(t)
    n = len(eps)
    ok = sum(int(bool(r["success"])) for r in eps)
    return {
        "episodes": eps,
        "tasks": rows,
        "num_episodes": n,
        "successes": ok,
        "success_rate": ok / n if n else 0.0,
        "latency_ms": latency_summary(calls),
    }


def _write_json(path: str, doc: Dict[str, Any]) -> None:
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".libero-eval-", suffix=".json", dir=directory)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _load_resumable(path: str, settings: EvalSettings) -> List[Dict[str, Any]]:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        doc = json.load(f)
    if doc.get("format") != FORMAT or doc.get("suite") != settings.suite:
        raise ValueError(f"{path} is not a {FORMAT} results file of suite {settings.suite}")
    if doc.get("protocol") != settings.protocol():
        raise ValueError(
            f"{path} was run with protocol {doc.get('protocol')}, not {settings.protocol()}; use another --json"
        )
    return list(doc.get("episodes", []))


def _jobs(settings: EvalSettings, done: set[Tuple[int, int]]) -> List[Tuple[int, List[int]]]:
    """Pending (task, initial states) batches: a task's states split so every worker has work."""
    per_task = [(t, [i for i in settings.init_states if (t, i) not in done]) for t in settings.tasks]
    per_task = [(t, s) for t, s in per_task if s]
    if not per_task:
        return []
    workers = max(1, int(settings.workers))
    if workers == 1:
        return per_task
    parts = max(1, -(-2 * workers // len(per_task)))  # about two batches per worker
    jobs: List[Tuple[int, List[int]]] = []
    for t, states in per_task:
        size = max(1, -(-len(states) // parts))
        jobs.extend((t, states[k : k + size]) for k in range(0, len(states), size))
    return jobs


def evaluate(
    settings: EvalSettings,
    json_path: str,
    *,
    resume: bool = True,
    progress: Optional[Callable[[Dict[str, Any]], None]] = None,
) -> Dict[str, Any]:
    """Run the episodes of ``settings`` not yet in ``json_path`` (all of them without ``resume``), keeping
    the results JSON up to date; returns the final document. ``progress(record)`` after each episode."""
    episodes = _load_resumable(json_path, settings) if resume else []
    done = {(int(r["task_id"]), int(r["init_state"])) for r in episodes}
    header = {"format": FORMAT, "version": 1, "suite": settings.suite, "target": settings.target}
    header["protocol"] = settings.protocol()  # raises before any work for a suite without a step limit

    def save() -> Dict[str, Any]:
        doc = dict(header, **summarise(episodes))
        _write_json(json_path, doc)
        return doc

    def add(rec: Dict[str, Any]) -> None:
        episodes.append(rec)
        save()
        if progress is not None:
            progress(rec)

    jobs = _jobs(settings, done)
    if settings.workers <= 1:
        for task_id, states in jobs:
            _run_task(settings, task_id, states, add)
    elif jobs:
        ctx = multiprocessing.get_context("spawn")  # a fresh interpreter per worker: own MuJoCo GL context
        with ProcessPoolExecutor(max_workers=int(settings.workers), mp_context=ctx) as pool:
            futures = [pool.submit(_worker, asdict(settings), t, s) for t, s in jobs]
            for fut in as_completed(futures):
                for rec in fut.result():
                    add(rec)
    return save()


def format_table(doc: Dict[str, Any]) -> str:
    """The per-task table of a results document."""
    lines = [f"{'task':>4}  {'success':>9}  {'rate':>5}  {'steps':>6}  instruction"]
    for t in doc["tasks"]:
        lines.append(
            f"{t['task_id']:>4}  {t['successes']:>4}/{t['episodes']:<4}  {t['success_rate']:>5.2f}  "
            f"{t['mean_steps']:>6.1f}  {t['instruction']}"
        )
    lat = doc["latency_ms"]
    lines.append(
        f"{'all':>4}  {doc['successes']:>4}/{doc['num_episodes']:<4}  {doc['success_rate']:>5.2f}  "
        f"{'':>6}  {doc['suite']}; latency p50 {lat['p50_ms']:.1f} ms, p90 {lat['p90_ms']:.1f} ms, "
        f"p99 {lat['p99_ms']:.1f} ms"
    )
    return "\n".join(lines)
