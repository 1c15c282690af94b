"""``python -m atlasvla_client.envs.libero``: LIBERO suites through the policy service.

    python -m atlasvla_client.envs.libero eval --target HOST:PORT --suite libero_object --tasks 0-9 \\
        --init-states 0-49 --json OUT.json [--video DIR] [--workers N] [--max-steps N] [--fresh]
    python -m atlasvla_client.envs.libero replay --suite libero_object --task 0 --init-state 0 \\
        [--actions A.npy [--osc]] [--segmentation] --out OBS.npz

``eval`` runs the episodes (resuming ``OUT.json`` unless ``--fresh``), prints one line per episode and
the per-task table; exits 0 when every episode ran (whatever the success rate), 1 on an error.

``replay`` runs no policy: it resets to an initial state, settles, executes the actions of ``A.npy``
(``[T, 7]`` DELTA_EE actions, or LIBERO's normalised OSC_POSE actions with ``--osc``) and saves what the
service would see (``ee_pose``, ``gripper``, ``joints`` of every step; the last frame's ``rgb``,
``depth``, ``segmentation``; ``intrinsics``, ``hand_to_camera``, ``camera_pose``, ``base_pose``) with the
objects' ground truth (``object_names``, ``object_pose``, ``object_bounds``, ``object_mask``) to an
``.npz``: for checking camera and action conventions against the simulator.

``collect`` (scripted-expert demonstrations, :mod:`.expert`) and ``convert`` (official LIBERO HDF5 ->
dataset episodes, :mod:`.convert`) write the project's dataset schema; see their modules.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from typing import Any, Dict, Optional, Sequence

import numpy as np

__all__ = ["main"]


def _client_kwargs(args: argparse.Namespace) -> Dict[str, Any]:
    kw: Dict[str, Any] = {"timeout_s": args.timeout, "retries": args.retries}
    if args.token:
        kw["token"] = args.token
    if args.tls_root_cert:
        kw["tls_root_cert"] = args.tls_root_cert
    if args.tls_client_cert or args.tls_client_key:
        kw["tls_client_cert"] = args.tls_client_cert
        kw["tls_client_key"] = args.tls_client_key
    if args.server_name_override:
        kw["server_name_override"] = args.server_name_override
    return kw


def _cmd_eval(args: argparse.Namespace) -> int:
    from .run import EvalSettings, evaluate, format_table, parse_range

    steps = args.open_loop_steps
    if steps is None:  # the served checkpoint's own setting
        from atlasvla_client.client import PolicyClient
        from atlasvla_client.executor import server_execute_steps

        with PolicyClient(args.target, **_client_kwargs(args)) as client:
            steps = server_execute_steps(client.server_info())
    executor: Dict[str, Any] = {"mode": args.mode, "open_loop_steps": steps}
    settings = EvalSettings(
        target=args.target,
        suite=args.suite,
        tasks=parse_range(args.tasks),
        init_states=parse_range(args.init_states),
        max_steps=args.max_steps,
        num_steps_wait=args.num_steps_wait,
        image_size=args.image_size,
        send_depth=not args.no_depth,
        executor=executor,
        client=_client_kwargs(args),
        video_dir=args.video,
        third_person=args.third_person,
        workers=args.workers,
    )

    def progress(rec: Dict[str, Any]) -> None:
        lat = rec["latency_ms"]
        print(
            f"task {rec['task_id']:>2} init {rec['init_state']:>2}: {'success' if rec['success'] else 'failure'} "
            f"in {rec['steps']} steps, {rec['wall_s']:.1f} s, p50 {lat['p50_ms']:.1f} ms",
            flush=True,
        )

    doc = evaluate(settings, args.json, resume=not args.fresh, progress=progress)
    print(format_table(doc))
    print(f"results: {os.path.abspath(args.json)}")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from .env import LiberoEnv

    actions = np.zeros((0, 7)) if args.actions is None else np.load(args.actions, allow_pickle=False)
    actions = np.asarray(actions, dtype=np.float64).reshape(-1, 7)
    with LiberoEnv(args.suite, args.task, image_size=args.image_size, segmentation=args.segmentation) as env:
        env.reset(args.init_state)
        obs = env.settle(args.settle)
        rec: Dict[str, list] = {"ee_pose": [obs["ee_pose"]], "gripper": [obs["gripper"]], "joints": [obs["joints"]]}
        osc = []
        for a in actions:
            o = a if args.osc else env.action_mapping.to_osc(a)
            osc.append(o)
            obs = env.step_osc(o)
            rec["ee_pose"].append(obs["ee_pose"])
            rec["gripper"].append(obs["gripper"])
            rec["joints"].append(obs["joints"])
        names = env.object_names()
        bounds = [env.object_bounds(n) for n in names]
        out: Dict[str, Any] = {k: np.asarray(v) for k, v in rec.items()}
        out.update(
            osc_actions=np.asarray(osc, dtype=np.float64).reshape(-1, 7),
            rgb=obs["rgb"],
            depth=obs["depth"],
            success=np.bool_(obs["success"]),
            intrinsics=np.array([getattr(env.intrinsics, k) for k in ("fx", "fy", "cx", "cy", "width", "height")]),
            hand_to_camera=env.hand_to_camera,
            camera_pose=env.camera_pose(),
            base_pose=env.base_pose,
            object_names=np.array(names, dtype=str),
            object_pose=np.array([env.object_pose(n) for n in names]),
            object_bounds=np.array([[lo, hi] for lo, hi in bounds]),
            instruction=np.array(env.instruction),
        )
        if args.segmentation:
            out["segmentation"] = obs["segmentation"]
            out["object_mask"] = np.array([env.object_mask(n, obs["segmentation"]) for n in names])
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    np.savez_compressed(args.out, **out)
    print(
        json.dumps({"out": os.path.abspath(args.out), "steps": int(actions.shape[0]), "success": bool(out["success"])})
    )
    return 0


def _parser() -> argparse.ArgumentParser:
    from .env import SUITES

    ap = argparse.ArgumentParser(prog="python -m atlasvla_client.envs.libero", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    ev = sub.add_parser("eval", help="run LIBERO episodes against a policy service, write a results JSON")
    ev.add_argument("--target", required=True, help="server address, host:port")
    ev.add_argument("--suite", required=True, choices=SUITES)
    ev.add_argument("--tasks", default="0-9", help="task ids, e.g. 0-9 or 0,3 (default 0-9)")
    ev.add_argument("--init-states", default="0-49", help="initial-state indices (default 0-49)")
    ev.add_argument("--json", required=True, help="results JSON (resumed when it exists)")
    ev.add_argument("--fresh", action="store_true", help="start over instead of resuming --json")
    ev.add_argument("--video", default=None, help="directory for one MP4 of the wrist view per episode")
    ev.add_argument("--third-person", action="store_true", help="videos show LIBERO's agentview beside the wrist")
    ev.add_argument("--workers", type=int, default=1, help="episode processes (each its own env and channel)")
    ev.add_argument("--max-steps", type=int, default=None, help="policy steps per episode (default: the suite's)")
    ev.add_argument("--num-steps-wait", type=int, default=10, help="no-op steps after each reset (default 10)")
    ev.add_argument("--image-size", type=int, default=128, help="wrist image size, pixels (default 128)")
    ev.add_argument("--no-depth", action="store_true", help="send RGB only")
    ev.add_argument("--mode", choices=("open_loop", "blend"), default="open_loop", help="action-chunk executor")
    ev.add_argument(
        "--open-loop-steps", type=int, default=None, help="steps between inferences (default: ServerInfo.execute_steps)"
    )
    ev.add_argument("--token", default=None, help="bearer token")
    ev.add_argument("--tls-root-cert", default=None, help="PEM file of the CA (enables TLS)")
    ev.add_argument("--tls-client-cert", default=None, help="PEM client certificate (mutual TLS)")
    ev.add_argument("--tls-client-key", default=None, help="PEM client key (mutual TLS)")
    ev.add_argument("--server-name-override", default=None, help="TLS server name to verify")
    ev.add_argument("--timeout", type=float, default=30.0, help="per-call deadline, seconds")
    ev.add_argument("--retries", type=int, default=3, help="retries on UNAVAILABLE")
    ev.set_defaults(func=_cmd_eval)

    rp = sub.add_parser("replay", help="execute actions without a policy, save observations and ground truth")
    rp.add_argument("--suite", required=True, choices=SUITES)
    rp.add_argument("--task", type=int, default=0)
    rp.add_argument("--init-state", type=int, default=0)
    rp.add_argument("--settle", type=int, default=10, help="no-op steps after the reset (default 10)")
    rp.add_argument("--actions", default=None, help=".npy of [T, 7] actions (default: none)")
    rp.add_argument("--osc", action="store_true", help="the actions are LIBERO's normalised OSC_POSE actions")
    rp.add_argument("--image-size", type=int, default=128)
    rp.add_argument("--segmentation", action="store_true", help="also save segmentation and object masks")
    rp.add_argument("--out", required=True, help="output .npz")
    rp.set_defaults(func=_cmd_replay)

    # -- demonstrations: the scripted expert (collect) and the official-dataset converter (convert) ---------------
    from . import convert, expert

    co = sub.add_parser("collect", help="scripted-expert demonstrations on new layouts -> dataset episodes")
    expert.add_arguments(co)
    co.set_defaults(func=expert.run)
    cv = sub.add_parser("convert", help="an official LIBERO demonstration HDF5 -> dataset episodes (re-rendered)")
    convert.add_arguments(cv)
    cv.set_defaults(func=convert.run)
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from atlasvla_client.errors import AtlasVLAClientError

    args = _parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (AtlasVLAClientError, OSError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
