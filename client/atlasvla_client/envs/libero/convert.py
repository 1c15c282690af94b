"""LIBERO's official HDF5 demonstrations -> the project's episode schema (``convert``).

Input: one file per task, robomimic-style, as LIBERO's ``create_dataset.py`` writes it::

    data                     attrs: problem_info (JSON: problem_name, language_instruction, ...),
                                    bddl_file_name, env_args (JSON: env_kwargs ...), env_name, num_demos, ...
    data/demo_N/actions      float [T, 7]   normalised OSC_POSE actions in [-1, 1] (gripper -1 open, +1 close)
    data/demo_N/states       float [T, D]   flat MuJoCo states [time, qpos, qvel] before each action
    data/demo_N/obs/...      ee_pos [T, 3] (robot0_eef_pos, world frame), ee_ori, gripper_states, joint_states,
                             agentview_rgb, eye_in_hand_rgb (robomimic names robot0_eef_pos etc. are read too)
    data/demo_N/rewards, dones

The files hold no depth and no camera parameters, so every frame is re-rendered: the task is found from the
BDDL file name (its basename among the installed suites' tasks), a :class:`~atlasvla_client.envs.libero.env.LiberoEnv`
is built for it, and each recorded state is set in the simulator (``set_state``: no physics is stepped) to read
the wrist RGB-D, the base-frame ee pose, gripper and joints. Intrinsics and T_h2e come from that env.

Actions: the recorded OSC_POSE inputs are turned into DELTA_EE by the inverse of the env's mapping
(:meth:`~atlasvla_client.envs.libero.actions.OscPoseMapping.from_osc`), not measured from consecutive ee poses. The
mapping is what executes a policy's DELTA_EE actions in LIBERO, so a converted action, executed, gives back the
demonstrator's exact command; the measured motion lags the command by about two control steps (the impedance
controller's response) and is noisier, so labels measured from poses would teach actions that under-drive and
come late once mapped. The measured displacement is still compared with the converted one, per episode, in the
metadata (``action_check``).

Success is the simulator's predicate after the demonstration's last action (executed from its last state).
``replay_ee_pos_max_err_m`` in the metadata is the largest distance between the replayed ee position and the
recorded ``ee_pos``: a replay in another model (other assets) shows up there.

CLI (``python -m atlasvla_client.envs.libero convert``)::

    convert IN.hdf5 --out DIR [--image-size 128] [--demos 0-49] [--first-index K] [--resume]

``data/demo_N`` becomes ``DIR/episode_{K + N:06d}.h5`` (``K`` = ``--first-index``, default 0; give each task
file its own range when several share a directory); ``DIR/index.json`` is rebuilt at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..demonstrations import episode_path, is_complete, remove_stale_temporaries, write_episode, write_index

if TYPE_CHECKING:
    import h5py

__all__ = ["EE_POS_KEYS", "add_arguments", "convert_file", "find_task", "read_problem", "run"]

#: Where the recorded world-frame ee position may sit under ``obs`` (LIBERO's name, robomimic's name).
EE_POS_KEYS = ("ee_pos", "robot0_eef_pos")
SOURCE = "libero-demonstration"
_DEMO_RE = re.compile(r"^demo_(\d+)$")


def _attr_text(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def read_problem(data: h5py.Group) -> Dict[str, Any]:
    """``problem_info`` (decoded), ``bddl_file_name`` and ``env_args`` (decoded, ``{}`` when absent) of a file's
    ``data`` group."""
    if "problem_info" not in data.attrs or "bddl_file_name" not in data.attrs:
        raise ValueError("not a LIBERO demonstration file: data has no problem_info / bddl_file_name attributes")
    info = json.loads(_attr_text(data.attrs["problem_info"]))
    env_args = json.loads(_attr_text(data.attrs["env_args"])) if "env_args" in data.attrs else {}
    return dict(problem_info=info, bddl_file_name=_attr_text(data.attrs["bddl_file_name"]), env_args=env_args)


def find_task(bddl_file_name: str, suites: Optional[Sequence[str]] = None) -> Tuple[str, int]:
    """``(suite, task_id)`` of the installed LIBERO task whose BDDL file has this basename (the file's own
    directory name, when it is a suite's, is tried first)."""
    from .env import SUITES, _benchmark

    base = os.path.basename(bddl_file_name)
    parent = os.path.basename(os.path.dirname(bddl_file_name))
    names = list(suites or SUITES)
    names.sort(key=lambda s: s != parent)
    for name in names:
        suite = _benchmark(name)
        for i in range(suite.get_num_tasks()):
            if os.path.basename(suite.get_task_bddl_file_path(i)) == base:
                return name, i
    raise ValueError(f"no installed LIBERO task has the BDDL file {base!r} (suites {names})")


def _demo_names(data: h5py.Group, wanted: Optional[Sequence[int]]) -> List[Tuple[int, str]]:
    found = sorted((int(m.group(1)), k) for k in data.keys() if (m := _DEMO_RE.match(k)) is not None)
    if wanted is not None:
        keep = set(int(w) for w in wanted)
        found = [(n, k) for n, k in found if n in keep]
    return found


def _recorded_ee_pos(demo: h5py.Group) -> Optional[np.ndarray]:
    obs = demo.get("obs")
    if obs is None:
        return None
    for key in EE_POS_KEYS:
        if key in obs:
            return np.asarray(obs[key][()], dtype=np.float64)
    return None


def _convert_demo(env: Any, demo: h5py.Group) -> Dict[str, Any]:
    """Replay one demonstration's states; the arrays of the episode and what the metadata reports."""
    states = np.asarray(demo["states"][()], dtype=np.float64)
    osc = np.asarray(demo["actions"][()], dtype=np.float64)
    if states.ndim != 2 or osc.ndim != 2 or osc.shape[1] != 7 or len(states) != len(osc) or len(states) == 0:
        raise ValueError(f"{demo.name}: states {list(states.shape)} and actions {list(osc.shape)} do not pair up")
    dim = env.get_state().shape[0]
    if states.shape[1] != dim:
        raise ValueError(
            f"{demo.name}: states have {states.shape[1]} values, this task's simulator {dim}: "
            "the demonstration was recorded with another model"
        )
    frames: Dict[str, List[Any]] = {k: [] for k in ("rgb", "depth", "ee_pose", "gripper", "joints")}
    for state in states:
        obs = env.set_state(state)
        for k in frames:
            frames[k].append(obs[k])
    mapping = env.action_mapping
    actions = np.stack([mapping.from_osc(a) for a in osc]).astype(np.float32)
    ee = np.stack(frames["ee_pose"])
    base = np.asarray(env.base_pose, dtype=np.float64)
    ee_world = ee[:, :3, 3] @ base[:3, :3].T + base[:3, 3]
    recorded = _recorded_ee_pos(demo)
    ee_err = (
        float(np.max(np.linalg.norm(ee_world - recorded, axis=1)))
        if recorded is not None and recorded.shape == ee_world.shape
        else None
    )
    # success: execute the last action from the last recorded state (the states precede their actions)
    env.set_state(states[-1])
    success = bool(env.step_osc(osc[-1])["success"])
    check: Dict[str, Any] = {}
    if len(ee) > 3:
        moved = np.diff(ee[:, :3, 3], axis=0)  # base frame, metres per step
        cmd = actions[:-1, :3].astype(np.float64)
        lagged = [float(np.sqrt(np.mean((moved[lag:] - cmd[: len(cmd) - lag]) ** 2))) for lag in range(4)]
        check = dict(
            measured_rms_m=float(np.sqrt(np.mean(moved**2))),
            converted_rms_m=float(np.sqrt(np.mean(cmd**2))),
            rms_diff_by_lag_m=lagged,
        )
    dones = np.asarray(demo["dones"][()]) if "dones" in demo else None
    return dict(
        frames=frames,
        actions=actions,
        success=success,
        ee_err=ee_err,
        action_check=check,
        recorded_done=bool(dones[-1]) if dones is not None and len(dones) else None,
        base_pose=base,
    )


def convert_file(
    path: str,
    out: str,
    *,
    image_size: int = 128,
    demos: Optional[Sequence[int]] = None,
    first_index: int = 0,
    resume: bool = False,
    depth_format: str = "uint16",
    progress: bool = True,
) -> Dict[str, Any]:
    """Convert the demonstrations of one official file into ``out``; returns a summary (JSON-able)."""
    import h5py

    from .env import LiberoEnv

    t0 = time.perf_counter()
    os.makedirs(out, exist_ok=True)
    if resume:
        remove_stale_temporaries(out)
    results: List[Dict[str, Any]] = []
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: no 'data' group (not a LIBERO / robomimic demonstration file)")
        data = f["data"]
        problem = read_problem(data)
        suite, task_id = find_task(problem["bddl_file_name"])
        names = _demo_names(data, demos)
        if not names:
            raise ValueError(f"{path}: no demo_N groups{' among the requested demos' if demos is not None else ''}")
        todo = []
        for n, key in names:
            target = episode_path(out, first_index + n)
            if is_complete(target):
                if not resume:
                    raise FileExistsError(f"{target} exists; use --resume to skip converted demos")
                continue
            todo.append((n, key, target))
        env = LiberoEnv(suite, task_id, image_size=image_size) if todo else None
        try:
            if env is not None:
                env.reset(np.asarray(data[todo[0][1]]["states"][0], dtype=np.float64))
                instr = str(problem["problem_info"].get("language_instruction") or env.instruction).strip()
            for n, key, target in todo:
                assert env is not None
                t1 = time.perf_counter()
                r = _convert_demo(env, data[key])
                fr = r["frames"]
                meta = dict(
                    suite=suite,
                    task_id=task_id,
                    task_name=env.task_name,
                    source_file=os.path.basename(path),
                    demo=key,
                    problem_name=problem["problem_info"].get("problem_name"),
                    bddl_file=os.path.basename(problem["bddl_file_name"]),
                    image_size=image_size,
                    action_conversion="inverse OSC_POSE mapping (OscPoseMapping.from_osc)",
                    action_check=r["action_check"],
                    replay_ee_pos_max_err_m=r["ee_err"],
                    recorded_done=r["recorded_done"],
                    base_pose=r["base_pose"],
                    control_freq=problem["env_args"].get("env_kwargs", {}).get("control_freq"),
                )
                write_episode(
                    target,
                    wrist_rgb=np.stack(fr["rgb"]),
                    depth=np.stack(fr["depth"]),
                    ee_pose=np.stack(fr["ee_pose"]),
                    gripper=np.asarray(fr["gripper"], dtype=np.float32),
                    joints=np.stack(fr["joints"]),
                    actions=r["actions"],
                    intrinsics=env.intrinsics,
                    hand_to_camera=env.hand_to_camera,
                    instruction=instr,
                    task=f"{suite}/{env.task_name}",
                    seed=n,
                    success=r["success"],
                    control_dt=env.control_dt,
                    source=SOURCE,
                    metadata=meta,
                    depth_format=depth_format,
                )
                rec = dict(
                    file=os.path.basename(target),
                    demo=key,
                    steps=len(r["actions"]),
                    success=r["success"],
                    replay_ee_pos_max_err_m=r["ee_err"],
                    seconds=round(time.perf_counter() - t1, 2),
                )
                results.append(rec)
                if progress:
                    print(json.dumps(rec), flush=True)
        finally:
            if env is not None:
                env.close()
    index = write_index(out)
    errs = [r["replay_ee_pos_max_err_m"] for r in results if r["replay_ee_pos_max_err_m"] is not None]
    return dict(
        event="done",
        input=os.path.abspath(path),
        suite=suite,
        task_id=task_id,
        converted=len(results),
        skipped=len(names) - len(results),
        successful=int(sum(r["success"] for r in results)),
        replay_ee_pos_max_err_m=max(errs) if errs else None,
        minutes=round((time.perf_counter() - t0) / 60.0, 2),
        index_episodes=index["num_episodes"],
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``convert``."""
    parser.add_argument("input", metavar="IN.hdf5", help="an official LIBERO demonstration file (one task)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--image-size", type=int, default=128, help="wrist image side in pixels (default 128)")
    parser.add_argument("--demos", default=None, help="demo numbers to convert, e.g. 0-9 (default all)")
    parser.add_argument("--first-index", type=int, default=0, help="episode index of demo_0 (default 0)")
    parser.add_argument("--resume", action="store_true", help="skip demos whose episode file is complete")
    parser.add_argument(
        "--depth-format", choices=("uint16", "float32"), default="uint16", help="on-disk depth (default uint16 mm)"
    )


def run(args: argparse.Namespace) -> int:
    """``convert`` entry point; prints a JSON line per episode and a summary; returns the exit code."""
    from .run import parse_range

    try:
        summary = convert_file(
            args.input,
            args.out,
            image_size=args.image_size,
            demos=parse_range(args.demos) if args.demos else None,
            first_index=args.first_index,
            resume=args.resume,
            depth_format=args.depth_format,
        )
    except (FileExistsError, ValueError, OSError, KeyError) as exc:
        print(f"convert: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary), flush=True)
    return 0
