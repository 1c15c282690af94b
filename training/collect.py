"""``atlasvla collect``: scripted-expert demonstrations in the pybullet simulator -> HDF5 episodes.

    atlasvla collect --task pick-place --episodes 200 --out data/pick-place --seed 0 --workers 2 \\
        --image-size 128

Episode ``i`` is written to ``OUT/episode_{i:06d}.h5`` (schema: :mod:`atlasvla.training.dataset`) from
layout seed ``seed + i``. Only successful demonstrations are kept by default: when the expert fails
on a seed, episode ``i`` is retried with seed ``seed + i + k * 1000003`` (k = 1..``--retries``); the
file records the seed actually used. ``--keep-failures`` writes the first attempt whatever its
outcome (the ``success`` attribute tells). Resumable: an episode whose file exists and is complete
is skipped, files are written to a temporary name and renamed into place, and stale temporary files
of an interrupted run are removed at start. ``OUT/index.json`` is rebuilt at the end.

Workers are separate processes (multiprocessing, spawn context), each with its own simulator.

On-policy data (DAgger, Ross et al., 2011)::

    atlasvla collect --task return-to-start --episodes 100 --out data/rts-dagger --policy CKPT --seed 0

With ``--policy`` a trained checkpoint drives the arm (in-process, its chunks executed as ``atlasvla
eval`` executes them) while the scripted expert, in follow mode, labels every visited state with the
action it would take there (:class:`~atlasvla_client.envs.pybullet.expert.ScriptedExpert`, ``follow=True``).
The file records the policy's frames and the expert's labels as ``actions``, source ``"dagger"``,
and ``success`` = the policy's outcome; it is written whatever the outcome (training uses on-policy
episodes either way: :func:`atlasvla.training.dataset.trainable`), one attempt per seed. With
``--chunk-labels`` every visited state also gets the expert's own plan from it, its next ``chunk_len``
actions simulated ahead from that state and undone (:func:`~atlasvla_client.envs.pybullet.expert.expert_plan`),
stored as ``action_chunks``; training uses those as the state's target chunk instead of the next
``chunk_len`` labels along the policy's path.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Tuple

import numpy as np

from atlasvla.training.dataset import episode_path, is_complete, write_episode, write_index

if TYPE_CHECKING:
    from atlasvla_client.envs.pybullet.env import PandaTabletopEnv
    from atlasvla_client.protocol import EpisodeClient

SEED_STRIDE = 1_000_003

__all__ = ["add_arguments", "run", "collect", "collect_episode"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, help="task name: pick-place, pick-place-order, return-to-start")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes (indices 0..N-1)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="base seed: episode i uses seed + i (default 0)")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument(
        "--image-size",
        type=int,
        default=224,
        choices=(224, 128),
        help="wrist image size in pixels, square (default 224)",
    )
    parser.add_argument("--max-steps", type=int, default=None, help="step limit (default: the task's)")
    parser.add_argument(
        "--keep-failures",
        action="store_true",
        help="write failed expert episodes too (success attribute false) instead of retrying",
    )
    parser.add_argument(
        "--retries", type=int, default=5, help="other seeds to try for an episode whose expert failed (default 5)"
    )
    parser.add_argument(
        "--depth-format",
        choices=("uint16", "float32"),
        default="uint16",
        help="on-disk depth: uint16 millimetres (default) or float32 metres",
    )
    parser.add_argument("--no-noise", action="store_true", help="deterministic nominal expert (no noise)")
    parser.add_argument(
        "--perturb",
        type=float,
        default=0.0,
        metavar="SIGMA_M",
        help="DART: drift the EXECUTED x, y translation for a few approach steps (per-step std, "
        "metres, e.g. 0.012) while recording the expert's clean action (default 0: off)",
    )
    parser.add_argument(
        "--policy",
        metavar="CKPT",
        default=None,
        help="on-policy (DAgger) collection: this checkpoint drives, the expert labels every "
        "visited state; episodes are written whatever the outcome (source 'dagger')",
    )
    parser.add_argument(
        "--open-loop-steps",
        type=int,
        default=8,
        help="with --policy: actions executed per chunk before the next inference (default 8, as atlasvla eval)",
    )
    parser.add_argument(
        "--chunk-labels",
        action="store_true",
        help="with --policy: also label every visited state with the expert's own plan from it (the next "
        "chunk_len actions, simulated ahead and undone; dataset field action_chunks), which training "
        "then uses as the state's target chunk",
    )
    parser.add_argument("--threads", type=int, default=1, help="with --policy: torch threads per worker (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _new_buffer() -> Dict[str, List[Any]]:
    return {k: [] for k in ("rgb", "depth", "ee_pose", "gripper", "joints", "actions")}


def _record(buf: Dict[str, List[Any]], obs: Dict[str, Any], action: np.ndarray) -> None:
    """Row t of an episode: the observation at step t and the action recorded for it."""
    for k in ("rgb", "depth", "ee_pose", "gripper", "joints"):
        buf[k].append(obs[k])
    buf["actions"].append(action)


def _write_recorded(
    path: str,
    buf: Dict[str, List[Any]],
    env: PandaTabletopEnv,
    task: str,
    seed: int,
    success: bool,
    source: str,
    depth_format: str,
    metadata: dict,
    action_chunks: Optional[np.ndarray] = None,
) -> None:
    frame_times = env.render_times
    write_episode(
        path,
        wrist_rgb=np.stack(buf["rgb"]),
        depth=np.stack(buf["depth"]),
        ee_pose=np.stack(buf["ee_pose"]),
        gripper=np.asarray(buf["gripper"]),
        joints=np.stack(buf["joints"]),
        actions=np.stack(buf["actions"]),
        action_chunks=action_chunks,
        intrinsics=env.intrinsics,
        hand_to_camera=env.hand_to_camera,
        instruction=env.instruction,
        task=task,
        seed=seed,
        success=success,
        control_dt=env.control_dt,
        source=source,
        depth_format=depth_format,
        metadata=dict(
            metadata,
            max_translation_step=env.max_translation_step,
            max_rotation_step=env.max_rotation_step,
            render_mean_s=float(np.mean(frame_times)) if frame_times else None,
        ),
    )


def collect_episode(
    env: PandaTabletopEnv,
    task: str,
    index: int,
    seed: int,
    out: str,
    *,
    max_steps: Optional[int] = None,
    keep_failures: bool = False,
    retries: int = 5,
    depth_format: str = "uint16",
    noise: bool = True,
    perturb: float = 0.0,
) -> Dict[str, Any]:
    """Roll out the expert for episode ``index`` (retrying other seeds on failure unless
    ``keep_failures``), write it, and return a summary dict. ``perturb`` > 0: DART disturbance
    of the executed actions (:class:`~atlasvla_client.envs.pybullet.expert.ApproachPerturbation`)."""
    from atlasvla_client.envs.pybullet.expert import ApproachPerturbation, run_expert_episode

    path = episode_path(out, index)
    t0 = time.perf_counter()
    attempts: List[Dict[str, Any]] = []
    for attempt in range(retries + 1 if not keep_failures else 1):
        s = int(seed + index + attempt * SEED_STRIDE)
        buf = _new_buffer()
        record = functools.partial(_record, buf)
        dart = ApproachPerturbation(s, sigma_m=perturb) if perturb > 0 else None
        success, steps, _ = run_expert_episode(
            env, task, s, max_steps=max_steps, noise=noise, on_step=record, perturb=dart
        )
        attempts.append(dict(seed=s, success=bool(success), steps=int(steps)))
        if (success or keep_failures) and steps > 0:
            _write_recorded(
                path,
                buf,
                env,
                task,
                s,
                success,
                "scripted-expert",
                depth_format,
                dict(index=index, attempts=attempts, noise=noise, perturb_sigma_m=float(perturb)),
            )
            return dict(
                index=index,
                written=True,
                success=bool(success),
                seed=s,
                steps=int(steps),
                attempts=attempts,
                seconds=time.perf_counter() - t0,
            )
    return dict(
        index=index,
        written=False,
        success=False,
        seed=None,
        steps=0,
        attempts=attempts,
        seconds=time.perf_counter() - t0,
    )


def collect_on_policy_episode(
    env: PandaTabletopEnv,
    task: str,
    index: int,
    seed: int,
    out: str,
    client: EpisodeClient,
    *,
    open_loop_steps: int = 8,
    max_steps: Optional[int] = None,
    depth_format: str = "uint16",
    noise: bool = True,
    policy_label: str = "",
    chunk_labels: int = 0,
) -> Dict[str, Any]:
    """One DAgger episode: ``client`` (a PolicyClient or :class:`~atlasvla.training.local_client.LocalPolicyClient`)
    drives the arm from layout seed ``seed + index``; the follow-mode expert labels each visited state,
    and with ``chunk_labels`` = K > 0 also gives its own next K actions from it (``expert_plan``).
    Writes it whatever the outcome and returns a summary dict."""
    from atlasvla.training.dataset import SOURCE_DAGGER
    from atlasvla_client.envs.pybullet.bridge import run_episode
    from atlasvla_client.envs.pybullet.expert import ScriptedExpert, expert_plan
    from atlasvla_client.executor import ActionChunkExecutor

    path = episode_path(out, index)
    t0 = time.perf_counter()
    s = int(seed + index)
    expert = ScriptedExpert(
        seed=s, noise=noise, max_translation=env.max_translation_step, max_rotation=env.max_rotation_step, follow=True
    )
    buf, executed_actions, chunks = _new_buffer(), [], []

    def record(t: int, obs: Dict[str, Any], executed: np.ndarray) -> None:
        if t == 0:
            expert.reset(obs)
        if chunk_labels > 0:  # before act(): the plan starts from the expert's state at this step
            chunks.append(expert_plan(env, expert, obs, chunk_labels))
        _record(buf, obs, expert.act(obs))  # the label: what the expert would do here
        executed_actions.append(np.asarray(executed, np.float32))

    ex = ActionChunkExecutor(mode="open_loop", open_loop_steps=open_loop_steps)
    r = run_episode(client, env, task, s, ex, max_steps=max_steps, on_step=record)
    if r.steps == 0:
        return dict(
            index=index,
            written=False,
            success=bool(r.success),
            seed=s,
            steps=0,
            attempts=[dict(seed=s, success=bool(r.success), steps=0)],
            seconds=time.perf_counter() - t0,
        )
    labels, executed = np.stack(buf["actions"]), np.stack(executed_actions)
    _write_recorded(
        path,
        buf,
        env,
        task,
        s,
        bool(r.success),
        SOURCE_DAGGER,
        depth_format,
        action_chunks=np.stack(chunks) if chunks else None,
        metadata=dict(
            index=index,
            policy=policy_label,
            open_loop_steps=int(open_loop_steps),
            noise=noise,
            failed_early=bool(r.failed_early),
            task_state=r.task_state,
            # how far the policy's executed actions were from the labels (translation, m; gripper)
            label_gap_translation_m=float(np.median(np.linalg.norm(labels[:, :3] - executed[:, :3], axis=1))),
            label_gap_gripper=float(np.mean(np.abs(labels[:, 6] - executed[:, 6]))),
            chunk_labels=int(chunk_labels),
        ),
    )
    return dict(
        index=index,
        written=True,
        success=bool(r.success),
        seed=s,
        steps=int(r.steps),
        attempts=[dict(seed=s, success=bool(r.success), steps=int(r.steps))],
        seconds=time.perf_counter() - t0,
    )


# -- worker processes (module-level so the spawn context can import them) ----------------------------
_WORKER: Dict[str, Any] = {}


def _worker_init(task: str, image_size: int, options: Dict[str, Any], policy: Optional[Dict[str, Any]] = None) -> None:
    from atlasvla_client.envs.pybullet.env import PandaTabletopEnv

    _WORKER["env"] = PandaTabletopEnv(task, image_size=image_size, on_slow_render="warn")
    _WORKER["task"] = task
    _WORKER["options"] = options
    _WORKER.pop("client", None)
    if policy is not None:  # on-policy collection: this worker's own in-process policy
        import torch

        from atlasvla.model.policy import AtlasPolicy
        from atlasvla.training.local_client import LocalPolicyClient

        torch.set_num_threads(max(1, int(policy["threads"])))
        _WORKER["client"] = LocalPolicyClient(AtlasPolicy.from_checkpoint(policy["checkpoint"]))
        _WORKER["policy_options"] = dict(
            open_loop_steps=int(policy["open_loop_steps"]),
            policy_label=str(policy["checkpoint"]),
            chunk_labels=int(policy["chunk_labels"]),
        )


def _worker_run(job: Tuple[int, int, str]) -> Dict[str, Any]:
    index, seed, out = job
    try:
        if "client" in _WORKER:
            o = _WORKER["options"]
            return collect_on_policy_episode(
                _WORKER["env"],
                _WORKER["task"],
                index,
                seed,
                out,
                _WORKER["client"],
                max_steps=o["max_steps"],
                depth_format=o["depth_format"],
                noise=o["noise"],
                **_WORKER["policy_options"],
            )
        return collect_episode(_WORKER["env"], _WORKER["task"], index, seed, out, **_WORKER["options"])
    except Exception as exc:  # report, don't kill the pool
        return dict(
            index=index,
            written=False,
            success=False,
            error=f"{type(exc).__name__}: {exc}",
            attempts=[],
            steps=0,
            seconds=0.0,
        )


def _remove_stale_temp(out: str) -> int:
    n = 0
    for name in os.listdir(out):
        if name.startswith(".episode_") and name.endswith(".tmp"):
            try:
                os.unlink(os.path.join(out, name))
                n += 1
            except FileNotFoundError:
                pass
    return n


def collect(
    task: str,
    episodes: int,
    out: str,
    seed: int = 0,
    workers: int = 1,
    image_size: int = 224,
    max_steps: Optional[int] = None,
    keep_failures: bool = False,
    retries: int = 5,
    depth_format: str = "uint16",
    noise: bool = True,
    progress: bool = True,
    perturb: float = 0.0,
    policy: Optional[str] = None,
    open_loop_steps: int = 8,
    threads: int = 1,
    chunk_labels: bool = False,
) -> Dict[str, Any]:
    """Collect episodes ``0..episodes-1`` into ``out`` (skipping complete ones); returns a summary.
    With ``policy`` (a checkpoint folder) the episodes are on-policy, expert-labelled (module docstring)."""
    from atlasvla_client.envs.pybullet.tasks import task_names

    if task not in task_names():
        raise ValueError(f"unknown task {task!r}; known: {', '.join(task_names())}")
    if episodes < 0 or workers < 1:
        raise ValueError("--episodes must be >= 0 and --workers >= 1")
    pol = None
    if policy is not None:
        from atlasvla.model.checkpoint import read_config

        if perturb > 0:
            raise ValueError("--perturb disturbs the expert's own rollouts; with --policy the policy drives")
        if open_loop_steps < 1 or threads < 1:
            raise ValueError("--open-loop-steps and --threads must be >= 1")
        cfg, _ = read_config(policy)  # a missing or broken checkpoint fails here, not in every worker
        pol = dict(
            checkpoint=str(policy),
            open_loop_steps=int(open_loop_steps),
            threads=int(threads),
            chunk_labels=int(cfg.chunk_len) if chunk_labels else 0,
        )
    elif chunk_labels:
        raise ValueError("--chunk-labels labels the states a policy visits: it needs --policy")
    os.makedirs(out, exist_ok=True)
    stale = _remove_stale_temp(out)
    todo = [i for i in range(episodes) if not is_complete(episode_path(out, i))]
    skipped = episodes - len(todo)
    options = dict(
        max_steps=max_steps,
        keep_failures=keep_failures,
        retries=retries,
        depth_format=depth_format,
        noise=noise,
        perturb=perturb,
    )
    jobs = [(i, seed, out) for i in todo]
    results: List[Dict[str, Any]] = []
    t0 = time.perf_counter()
    bar = None
    if progress and jobs:
        from tqdm import tqdm

        bar = tqdm(
            total=len(jobs), desc=f"collect {task}" + (" (on-policy)" if pol else ""), unit="ep", dynamic_ncols=True
        )
    try:
        if not jobs:
            pass
        elif workers == 1 or len(jobs) == 1:
            _worker_init(task, image_size, options, pol)
            try:
                for job in jobs:
                    results.append(_worker_run(job))
                    if bar is not None:
                        bar.update(1)
            finally:
                _WORKER.pop("env").close()
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            with ctx.Pool(
                min(workers, len(jobs)), initializer=_worker_init, initargs=(task, image_size, options, pol)
            ) as pool:
                for r in pool.imap_unordered(_worker_run, jobs):
                    results.append(r)
                    if bar is not None:
                        bar.update(1)
                        ok = sum(x["written"] for x in results)
                        bar.set_postfix(written=ok, failed=len(results) - ok)
    finally:
        if bar is not None:
            bar.close()
    index = write_index(out)
    attempts = [a for r in results for a in r["attempts"]]
    summary = dict(
        task=task,
        out=out,
        requested=episodes,
        skipped_existing=skipped,
        removed_temp=stale,
        written=sum(r["written"] for r in results),
        not_written=sorted(r["index"] for r in results if not r["written"]),
        errors={r["index"]: r["error"] for r in results if "error" in r},
        expert_attempts=len(attempts),
        expert_success_rate=(sum(a["success"] for a in attempts) / len(attempts)) if attempts else None,
        mean_steps=float(np.mean([r["steps"] for r in results if r["written"]]))
        if any(r["written"] for r in results)
        else None,
        seconds=time.perf_counter() - t0,
        index_episodes=index["num_episodes"],
    )
    if pol is not None:  # the attempts are the policy's, not the expert's
        summary["expert_attempts"] = summary["expert_success_rate"] = None
        summary["policy"] = pol["checkpoint"]
        summary["policy_success_rate"] = (sum(r["success"] for r in results) / len(results)) if results else None
    return summary


def run(args: argparse.Namespace) -> int:
    try:
        summary = _collect_from_args(args)
    except ValueError as exc:  # bad arguments or checkpoint (CheckpointError is one): one line, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1, default=str))
    if summary["errors"]:
        print(f"error: {len(summary['errors'])} episodes raised", file=sys.stderr)
        return 1
    return 0 if not summary["not_written"] else 3


def _collect_from_args(args: argparse.Namespace) -> Dict[str, Any]:
    return collect(
        args.task,
        args.episodes,
        args.out,
        seed=args.seed,
        workers=args.workers,
        image_size=args.image_size,
        max_steps=args.max_steps,
        keep_failures=args.keep_failures,
        retries=args.retries,
        depth_format=args.depth_format,
        noise=not args.no_noise,
        perturb=args.perturb,
        progress=not args.no_progress,
        policy=args.policy,
        open_loop_steps=args.open_loop_steps,
        threads=args.threads,
        chunk_labels=args.chunk_labels,
    )
