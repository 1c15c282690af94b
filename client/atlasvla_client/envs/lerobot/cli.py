"""``python -m atlasvla_client.envs.lerobot``: drive a LeRobot robot through the policy service (the LeRobot venv).

    python -m atlasvla_client.envs.lerobot run --robot.type=TYPE [--robot.FIELD=VALUE ...] --target HOST:PORT \\
        --task "put the red cube in the tray" --calibration CAL.json [--urdf ARM.urdf] \\
        --workspace XMIN YMIN ZMIN XMAX YMAX ZMAX [--camera KEY] [--depth auto|none|KEY] [--gripper NAME] \\
        [--gripper-open POS] [--gripper-closed POS] [--joint-units deg|rad] [--max-joint-step DEG] \\
        [--max-translation M] [--max-rotation RAD] [--fps HZ] [--step-deadline S] [--max-steps N] [--json OUT]
    python -m atlasvla_client.envs.lerobot check --robot.type=TYPE [...] --calibration CAL.json [--urdf ...] \
        --workspace ...
    python -m atlasvla_client.envs.lerobot sim-calibration --out CAL.json [--image-size 128] [--fov 60]
    python -m atlasvla_client.envs.lerobot remote --target HOST:PORT --calibration CAL.json --urdf ARM.urdf \
        --workspace ... [--listen tcp/HOST:PORT] [...]   (lerobot-rollout --inference.type=remote; see .remote)
    python -m atlasvla_client.envs.lerobot capture-calibration --robot.type=TYPE [...] --camera KEY --out SESSION \
        [--views 20]
    python -m atlasvla_client.envs.lerobot calibrate SESSION --board 9x6 --square 0.025 --ee-frame LINK \
        --out CAL.json [--urdf ARM.urdf --joints ... --joint-units deg]
    python -m atlasvla_client.envs.lerobot export-dataset SRC ROOT [--repo-id ID] [--images] [--no-depth]
    python -m atlasvla_client.envs.lerobot import-dataset ROOT OUT [--depth auto|none] [--task NAME] \
        [--calibration CAL.json --urdf ARM.urdf ...]      (the last: a plain joint-space recording)

``run --record ROOT`` also records the episode into the LeRobotDataset at ROOT (created, or appended to), with
``--ask-success`` asking the operator whether it succeeded. ``export-dataset`` writes demonstration files
(``atlasvla collect``, the LIBERO collector, an import) as a LeRobotDataset; ``import-dataset`` writes a
LeRobotDataset as demonstration files for ``atlasvla train --data OUT`` (:mod:`.dataset` has the layout).

``--robot.*`` options are LeRobot's own (draccus, as ``lerobot-record`` takes them); the robot is made by LeRobot's
``make_robot_from_config``, third-party plugins included. ``check`` validates the calibration file, the robot's
cameras and joints and the URDF without connecting the robot or a service. ``run`` then connects the service, the
robot, and runs one episode (every control step through the service; see :mod:`.bridge` for what happens on a
lost service). ``sim-calibration`` writes the simulated Panda's (``--robot.type=atlasvla_panda``) calibration.

Exit status: 0 the episode ran (whatever its outcome); 2 a bad input, found before any action was sent; 3 the
service was lost or slow during the episode and the arm was held; 1 any other error.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from atlasvla_client.errors import AtlasVLAClientError

from .errors import BridgeInputError
from .options import (
    add_arm_options,
    add_safety_options,
    arm_kinematics,
    chain_joints,
    client_options,
    joint_list,
    safety_limits,
)

__all__ = ["main"]

log = logging.getLogger("atlasvla_client.envs.lerobot")

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_SERVER_LOST = 0, 1, 2, 3


def _split_robot_args(argv: Sequence[str]) -> Tuple[List[str], List[str]]:
    """(this command's arguments, LeRobot's ``--robot.*`` arguments)."""
    ours: List[str] = []
    robot: List[str] = []
    it = iter(argv)
    for a in it:
        if a.startswith("--robot."):
            robot.append(a)
            if "=" not in a:  # --robot.x VALUE
                nxt = next(it, None)
                if nxt is not None:
                    robot.append(nxt)
        else:
            ours.append(a)
    return ours, robot


def _arm_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", required=True, help="the wrist camera's calibration JSON (docs/lerobot.md)")
    p.add_argument("--urdf", default=None, help="the arm's URDF (default: the robot's urdf_path, if it has one)")
    p.add_argument("--camera", default=None, help="the wrist camera's key (default: the calibration's camera)")
    p.add_argument(
        "--depth",
        default="auto",
        help="depth map key; auto (default): <camera>_depth when the robot gives it; none: send no depth "
        "(the service's learned depth)",
    )
    add_arm_options(p, joints_default="every .pos but the gripper")
    add_safety_options(p)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m atlasvla_client.envs.lerobot",
        description=__doc__.split("\n")[0],
        epilog="--robot.* options are LeRobot's (e.g. --robot.type=so101_follower --robot.port=/dev/ttyACM0).",
    )
    sub = ap.add_subparsers(dest="cmd", required=True)

    run = sub.add_parser("run", help="one episode on the robot through the policy service")
    _arm_arguments(run)
    run.add_argument("--target", required=True, help="policy service address, host:port")
    run.add_argument("--task", default=None, help="the instruction (default: a simulated robot's own)")
    run.add_argument("--max-steps", type=int, default=150, help="control steps before the episode ends (150)")
    run.add_argument("--fps", type=float, default=10.0, help="control rate, Hz (10; 0: no waiting, simulators)")
    run.add_argument(
        "--step-deadline", type=float, default=1.0, help="seconds a step's service call may take before the arm holds"
    )
    run.add_argument(
        "--timeout", type=float, default=10.0, help="seconds GetServerInfo, StartEpisode and EndEpisode may take (10)"
    )
    run.add_argument("--seed", type=int, default=0, help="the service's action-noise seed (0)")
    run.add_argument("--robot-id", default=None, help="robot id sent to the service (default: the robot's id or type)")
    run.add_argument("--mode", choices=("open_loop", "blend"), default="open_loop", help="action-chunk executor")
    run.add_argument("--open-loop-steps", type=int, default=None, help="default: ServerInfo.execute_steps")
    run.add_argument("--token", default=None, help="bearer token")
    run.add_argument("--tls-root-cert", default=None, help="PEM file of the CA (enables TLS)")
    run.add_argument(
        "--resize-to-model",
        action="store_true",
        help="resize frames to the model's input size before sending (the service's filters): less to send and decode",
    )
    run.add_argument("--retries", type=int, default=0, help="retries of a call failing with UNAVAILABLE (0)")
    run.add_argument("--json", default=None, help="write the episode's result here")
    run.add_argument("--record", default=None, metavar="ROOT", help="record the episode into this LeRobotDataset")
    run.add_argument("--repo-id", default="local/atlasvla-rollouts", help="the recording's repo id (local/...)")
    run.add_argument("--record-images", action="store_true", help="PNG frames instead of video (lossless, larger)")
    run.add_argument("--ask-success", action="store_true", help="ask on the terminal whether the episode succeeded")
    run.set_defaults(func=_cmd_run)

    exp = sub.add_parser("export-dataset", help="demonstration files -> a new LeRobotDataset")
    exp.add_argument("source", help="folder of episode_NNNNNN.h5 files")
    exp.add_argument("root", help="the LeRobotDataset folder to create")
    exp.add_argument("--repo-id", default="local/atlasvla", help="the dataset's repo id (local/atlasvla)")
    exp.add_argument("--images", action="store_true", help="PNG frames instead of video (lossless, larger)")
    exp.add_argument("--no-depth", action="store_true", help="leave the depth maps out")
    exp.add_argument("--include-failed", action="store_true", help="export failed episodes too")
    exp.set_defaults(func=_cmd_export)

    imp = sub.add_parser("import-dataset", help="a LeRobotDataset -> demonstration files for atlasvla train")
    imp.add_argument("root", help="the LeRobotDataset folder")
    imp.add_argument("out", help="folder for episode_NNNNNN.h5 files (episodes already there are kept)")
    imp.add_argument("--repo-id", default="local/dataset", help="the dataset's repo id (local/dataset)")
    imp.add_argument("--depth", choices=("auto", "none"), default="auto", help="none: train without depth")
    imp.add_argument("--task", default="lerobot", help="the task name the episodes get (lerobot)")
    imp.add_argument("--calibration", default=None, help="joint-space recordings: the wrist camera's calibration")
    imp.add_argument("--urdf", default=None, help="joint-space recordings: the arm's URDF")
    imp.add_argument(
        "--depth-key", default=None, help="joint-space recordings: the depth camera (observation.images.KEY)"
    )
    add_arm_options(imp, joints_default="the URDF chain's", units_of="the recording's")
    imp.set_defaults(func=_cmd_import)

    check = sub.add_parser("check", help="validate calibration, cameras, joints and URDF; connect nothing")
    _arm_arguments(check)
    check.set_defaults(func=_cmd_check)

    simcal = sub.add_parser("sim-calibration", help="write the simulated Panda's wrist-camera calibration")
    simcal.add_argument("--out", required=True, help="calibration JSON to write")
    simcal.add_argument("--image-size", type=int, default=128, help="the robot's --robot.image_size (128)")
    simcal.add_argument("--fov", type=float, default=60.0, help="the robot's --robot.fov_deg (60)")
    simcal.set_defaults(func=_cmd_sim_calibration)

    cap = sub.add_parser("capture-calibration", help="record a checkerboard session: an image and the joints per view")
    cap.add_argument("--camera", required=True, help="the robot's camera key to calibrate (e.g. wrist)")
    cap.add_argument("--out", required=True, help="the session folder to write (session.json and the images)")
    cap.add_argument("--views", type=int, default=20, help="views to record (20); move the arm between them")
    cap.add_argument("--interval", type=float, default=None, help="seconds between views instead of asking (Enter)")
    cap.set_defaults(func=_cmd_capture)

    cal = sub.add_parser("calibrate", help="a calibration file from a checkerboard session (intrinsics, T_h2e)")
    cal.add_argument("session", help="the session folder (capture-calibration, or written by hand: see .calibrate)")
    cal.add_argument("--board", required=True, help="inner corners, COLSxROWS, e.g. 9x6")
    cal.add_argument("--square", type=float, required=True, help="the square side, METRES (e.g. 0.025)")
    cal.add_argument("--ee-frame", required=True, help="the URDF link the end-effector poses are of")
    cal.add_argument("--out", required=True, help="the calibration JSON to write")
    cal.add_argument("--urdf", default=None, help="the arm's URDF, for sessions with joint readings")
    cal.add_argument("--joints", default=None, help="comma-separated arm joints (default: the URDF chain)")
    cal.add_argument("--joint-units", choices=("deg", "rad"), default="deg", help="the session's joint units (deg)")
    cal.set_defaults(func=_cmd_calibrate)

    # listed for --help only: main() hands `remote ...` to .remote.main, which has its own options
    sub.add_parser("remote", help="serve lerobot-rollout --inference.type=remote (remote --help for its options)")
    return ap


def _prepare(args: argparse.Namespace, robot_args: Sequence[str]) -> Dict[str, Any]:
    """Everything validated before anything is connected: limits, calibration, robot features, URDF, kinematics."""
    from .calibration import load_calibration

    limits = safety_limits(args)
    calibration = load_calibration(args.calibration)
    from .bridge import inspect_robot
    from .kinematics import check_urdf_joints, read_urdf
    from .robots import make_robot
    from .safety import GripperMapping

    robot = make_robot(robot_args)
    joints = joint_list(args.joints)
    layout = inspect_robot(
        robot, calibration, camera=args.camera, depth=args.depth, gripper=args.gripper, joints=joints
    )
    gripper = GripperMapping(layout.gripper, args.gripper_open, args.gripper_closed)
    urdf = args.urdf or getattr(robot, "urdf_path", None)
    if not urdf:
        raise BridgeInputError("urdf", f"missing: give --urdf FILE (robot type {robot.name!r} names none)")
    check_urdf_joints(read_urdf(str(urdf)), layout.joints, calibration.ee_frame)
    kin = arm_kinematics(args, str(urdf), calibration, layout.joints)
    return dict(robot=robot, calibration=calibration, layout=layout, limits=limits, gripper=gripper, kin=kin)


def _summary(p: Dict[str, Any]) -> Dict[str, Any]:
    layout, cal = p["layout"], p["calibration"]
    return {
        "robot": p["robot"].name,
        "camera": layout.camera,
        "image_size": list(layout.image_size),
        "depth": layout.depth,
        "joints": layout.joints,
        "gripper": layout.gripper,
        "urdf": p["kin"].urdf_path,
        "ee_frame": cal.ee_frame,
        "limits": p["limits"].as_dict(),
    }


def _cmd_check(args: argparse.Namespace, robot_args: Sequence[str]) -> int:
    p = _prepare(args, robot_args)
    print(json.dumps({"check": "ok", **_summary(p)}))
    return EXIT_OK


def _cmd_sim_calibration(args: argparse.Namespace, robot_args: Sequence[str]) -> int:
    if robot_args:
        raise BridgeInputError("robot", f"sim-calibration takes no --robot.* options, got {list(robot_args)}")
    from .sim import write_sim_calibration

    cal = write_sim_calibration(args.out, args.image_size, args.fov)
    print(json.dumps({"out": os.path.abspath(args.out), **cal.to_json()}))
    return EXIT_OK


def _instruction(args: argparse.Namespace, robot: Any) -> str:
    own = str(getattr(robot, "instruction", "") or "")
    if args.task is None:
        if not own:
            raise BridgeInputError("task", "missing: give --task INSTRUCTION (the robot has no instruction of its own)")
        return own
    if own and own != args.task:
        log.warning("--task %r differs from the simulated robot's own instruction %r", args.task, own)
    return str(args.task)


def _cmd_run(args: argparse.Namespace, robot_args: Sequence[str]) -> int:
    from atlasvla_client.client import PolicyClient
    from atlasvla_client.executor import ActionChunkExecutor

    from .bridge import LeRobotArmEnv, run_lerobot_episode

    if args.max_steps < 1:
        raise BridgeInputError("max_steps", f"must be >= 1, got {args.max_steps}")
    for name in ("step_deadline", "timeout"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise BridgeInputError(name, f"must be finite and > 0 seconds, got {v}")
    p = _prepare(args, robot_args)
    robot = p["robot"]
    if args.task is None and not hasattr(type(robot), "instruction"):
        raise BridgeInputError("task", "missing: give --task INSTRUCTION (the robot has no instruction of its own)")
    robot_id = args.robot_id or robot.id or robot.name
    recorder = _recorder(args, robot, p) if args.record else None
    kw: Dict[str, Any] = {"retries": args.retries, "robot_id": robot_id, **client_options(args)}
    # StartEpisode / EndEpisode / GetServerInfo wait up to --timeout; a step's call no longer than its deadline
    with PolicyClient(args.target, timeout_s=args.timeout, **kw) as client:
        with PolicyClient(args.target, timeout_s=args.step_deadline, **kw) as step_client:
            info = client.server_info()  # the service answers before the robot is connected
            executor = ActionChunkExecutor.for_server(info, args.mode, **_executor_kwargs(args))
            robot.connect()
            try:
                env = LeRobotArmEnv(
                    robot,
                    p["layout"],
                    p["calibration"],
                    p["kin"],
                    p["limits"],
                    p["gripper"],
                    _instruction(args, robot),
                    fps=args.fps,
                    recorder=recorder,
                )
                result = _run_holding(
                    env,
                    lambda: run_lerobot_episode(
                        client,
                        env,
                        executor,
                        max_steps=args.max_steps,
                        deadline_s=args.step_deadline,
                        seed=args.seed,
                        robot_id=robot_id,
                        step_client=step_client,
                        judge=_ask_success if args.ask_success else None,
                    ),
                )
            finally:
                robot.disconnect()
                if recorder is not None:
                    recorder.discard()  # an episode cut short by an error is not saved
                    recorder.close()
    doc = result.to_json()
    doc.update(robot=robot.name, seed=args.seed, target=args.target)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)) or ".", exist_ok=True)
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=2)
    print(json.dumps(doc))
    if result.server_lost:
        print(f"error: {result.server_lost}", file=sys.stderr)
        return EXIT_SERVER_LOST
    return EXIT_OK


def _recorder(args: argparse.Namespace, robot: Any, p: Dict[str, Any]) -> Any:
    from .dataset import LeRobotRecorder

    fps = args.fps if args.fps > 0 else float(getattr(robot, "fps", 0) or 10)
    if float(fps).is_integer() is False:
        raise BridgeInputError("fps", f"a recording needs a whole number of frames a second, got {fps}")
    return LeRobotRecorder(
        args.record,
        repo_id=args.repo_id,
        fps=int(fps),
        image_size=p["layout"].image_size,
        joint_names=p["layout"].joints,
        depth=p["layout"].depth is not None,
        use_videos=not args.record_images,
        robot_type=robot.name,
        robot_action_names=list(robot.action_features),
    )


def _ask_success(result: Any) -> bool:
    answer = input(f"episode of {result.steps} steps: did it succeed? [y/N] ")
    return answer.strip().lower() in ("y", "yes")


def _cmd_capture(args: argparse.Namespace, robot_args: Sequence[str]) -> int:
    import time

    import cv2
    import numpy as np

    from .calibrate import write_session
    from .robots import make_robot

    if args.views < 1:
        raise BridgeInputError("views", f"must be >= 1, got {args.views}")
    robot = make_robot(robot_args)
    cams = [k for k, v in dict(robot.observation_features).items() if isinstance(v, tuple) and len(v) == 3]
    if args.camera not in cams:
        raise BridgeInputError("camera", f"the robot has no camera {args.camera!r}; its cameras: {cams or 'none'}")
    os.makedirs(args.out, exist_ok=True)
    views = []
    robot.connect()
    try:
        for k in range(args.views):
            if args.interval is None:
                input(f"view {k + 1}/{args.views}: move the arm (the board in view), then Enter ")
            elif k:
                time.sleep(args.interval)
            obs = robot.get_observation()
            name = f"view_{k:03d}.png"
            if not cv2.imwrite(
                os.path.join(args.out, name), np.ascontiguousarray(np.asarray(obs[args.camera])[..., ::-1])
            ):
                raise OSError(f"cannot write {os.path.join(args.out, name)}")
            joints = {key[: -len(".pos")]: float(v) for key, v in obs.items() if key.endswith(".pos")}
            views.append({"image": name, "joints": joints})
    finally:
        robot.disconnect()
    path = write_session(args.out, args.camera, views)
    print(json.dumps({"session": os.path.abspath(path), "views": len(views)}))
    return EXIT_OK


def _cmd_calibrate(args: argparse.Namespace, robot_args: Sequence[str]) -> int:
    if robot_args:
        raise BridgeInputError("robot", f"calibrate takes no --robot.* options, got {list(robot_args)}")
    from .calibrate import Board, calibrate_session

    board = Board.parse(args.board, args.square)
    fk = None
    if args.urdf:
        from .kinematics import ArmKinematics, check_urdf_joints, read_urdf

        model = read_urdf(args.urdf)
        chosen = joint_list(args.joints)
        joints = model.movable_chain(args.ee_frame) if chosen is None else chosen
        check_urdf_joints(model, joints, args.ee_frame)
        kin = ArmKinematics(args.urdf, args.ee_frame, joints, units=args.joint_units)

        def fk(reading: Dict[str, float]) -> Any:
            missing = [j for j in kin.joints if j not in reading]
            if missing:
                raise BridgeInputError("session.views", f"a view lacks the joints {missing}; it has {sorted(reading)}")
            return kin.fk([reading[j] for j in kin.joints])

    result = calibrate_session(args.session, board, ee_frame=args.ee_frame, out=args.out, fk=fk)
    for w in result.warnings:
        log.warning("%s", w)
    print(json.dumps({"out": os.path.abspath(args.out), **result.to_json()}))
    return EXIT_OK


def _cmd_export(args: argparse.Namespace, robot_args: Sequence[str]) -> int:
    if robot_args:
        raise BridgeInputError("robot", f"export-dataset takes no --robot.* options, got {list(robot_args)}")
    from .dataset import export_demonstrations

    doc = export_demonstrations(
        args.source,
        args.root,
        repo_id=args.repo_id,
        use_videos=not args.images,
        include_failed=args.include_failed,
        depth=not args.no_depth,
    )
    print(json.dumps(doc))
    return EXIT_OK


def _cmd_import(args: argparse.Namespace, robot_args: Sequence[str]) -> int:
    if robot_args:
        raise BridgeInputError("robot", f"import-dataset takes no --robot.* options, got {list(robot_args)}")
    from .dataset import JointSpaceSource, import_lerobot_dataset

    source = None
    if args.calibration or args.urdf:
        if not (args.calibration and args.urdf):
            raise BridgeInputError("urdf" if args.calibration else "calibration", "a joint-space recording needs both")
        from .calibration import load_calibration
        from .safety import GripperMapping

        cal = load_calibration(args.calibration)
        joints = chain_joints(args.urdf, cal, args.joints)
        kin = arm_kinematics(args, args.urdf, cal, joints)
        grip = GripperMapping(f"{args.gripper}.pos", args.gripper_open, args.gripper_closed)
        source = JointSpaceSource(kin, cal, grip, depth_key=args.depth_key)
    doc = import_lerobot_dataset(
        args.root, args.out, repo_id=args.repo_id, depth=args.depth, joint_space=source, task=args.task
    )
    print(json.dumps(doc))
    return EXIT_OK


def _executor_kwargs(args: argparse.Namespace) -> Dict[str, Any]:
    return {} if args.open_loop_steps is None else {"open_loop_steps": args.open_loop_steps}


def _run_holding(env: Any, fn: Callable[[], Any]) -> Any:
    """``fn()``; if it raises (Ctrl-C included) after actions were sent, hold the arm once, then let the error
    propagate (a bad input found then becomes a RuntimeError: actions were sent before it)."""
    try:
        return fn()
    except BaseException as exc:
        if env.steps == 0:
            raise
        try:
            env.hold()
        except Exception:  # the original error matters more; the failed hold is logged with its traceback
            log.exception("holding the arm after %s failed", type(exc).__name__)
        if isinstance(exc, BridgeInputError):
            raise RuntimeError(f"{exc} (after {env.steps} actions; the arm was held)") from exc
        raise


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["remote"]:  # a long-running server with its own parser and logging, no --robot.* options
        from .remote import main as remote_main

        return remote_main(argv[1:])
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    ours, robot_args = _split_robot_args(argv)
    args = _parser().parse_args(ours)
    try:
        return int(args.func(args, robot_args))
    except BridgeInputError as exc:
        moves = args.cmd in ("run", "check", "capture-calibration")  # the commands with a robot
        print(f"error: {exc}" + (" (no action was sent to the robot)" if moves else ""), file=sys.stderr)
        return EXIT_BAD_INPUT
    except (AtlasVLAClientError, OSError, ValueError, RuntimeError) as exc:
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("interrupted (an arm that had moved was held)", file=sys.stderr)
        return 130
