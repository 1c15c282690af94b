"""The command-line options every LeRobot command shares, in one place: the arm (URDF, joints, units, inverse
kinematics), the gripper, and the safety limits, with the functions that turn them into their objects.
``run`` / ``check`` (:mod:`.cli`), ``import-dataset`` and ``remote`` (:mod:`.remote`) take them alike."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence

if TYPE_CHECKING:
    from .calibration import CameraCalibration
    from .kinematics import ArmKinematics
    from .safety import SafetyLimits

__all__ = [
    "add_arm_options",
    "add_safety_options",
    "arm_kinematics",
    "chain_joints",
    "client_options",
    "joint_list",
    "safety_limits",
]


def add_arm_options(p: argparse.ArgumentParser, *, joints_default: str, units_of: str = "the robot's") -> None:
    """``--gripper``, ``--gripper-open``, ``--gripper-closed``, ``--joints``, ``--joint-units``,
    ``--ik-orientation-weight``. ``joints_default`` says what an absent ``--joints`` means."""
    p.add_argument("--gripper", default="gripper", help="the gripper joint's name (feature NAME.pos; default gripper)")
    p.add_argument("--gripper-open", type=float, default=100.0, help="gripper position fully open (default 100)")
    p.add_argument("--gripper-closed", type=float, default=0.0, help="gripper position closed (default 0)")
    p.add_argument("--joints", default=None, help=f"comma-separated arm joints (default: {joints_default})")
    p.add_argument("--joint-units", choices=("deg", "rad"), default="deg", help=f"{units_of} joint units (deg)")
    p.add_argument(
        "--ik-orientation-weight",
        type=float,
        default=1.0,
        help="orientation weight of inverse kinematics against position 1 (default 1; e.g. 0.01 for a 5-joint arm)",
    )


def add_safety_options(p: argparse.ArgumentParser) -> None:
    """``--workspace`` (required) and the per-step limits ``--max-joint-step``, ``--max-translation``,
    ``--max-rotation``."""
    p.add_argument(
        "--workspace",
        type=float,
        nargs=6,
        required=True,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="box the end effector is kept in, base frame, metres",
    )
    p.add_argument("--max-joint-step", type=float, default=10.0, help="max joint change per step, joint units (10)")
    p.add_argument("--max-translation", type=float, default=0.05, help="max end-effector step, metres (0.05)")
    p.add_argument("--max-rotation", type=float, default=0.25, help="max end-effector rotation per step, rad (0.25)")


def safety_limits(args: argparse.Namespace) -> "SafetyLimits":
    """The :class:`~.safety.SafetyLimits` of :func:`add_safety_options`' options (validated there)."""
    from .safety import SafetyLimits

    return SafetyLimits(
        max_joint_step=args.max_joint_step,
        max_translation_m=args.max_translation,
        max_rotation_rad=args.max_rotation,
        workspace_low=tuple(args.workspace[:3]),
        workspace_high=tuple(args.workspace[3:]),
    )


def joint_list(value: Optional[str]) -> Optional[List[str]]:
    """``--joints a,b,c`` as a list (None when absent)."""
    return None if value is None else [j.strip() for j in value.split(",") if j.strip()]


def chain_joints(urdf: str, calibration: "CameraCalibration", joints: Optional[str]) -> List[str]:
    """The arm joints: ``--joints``, else the URDF's movable chain to the calibration's ``ee_frame``; checked
    against the URDF (:func:`~.kinematics.check_urdf_joints`)."""
    from .kinematics import check_urdf_joints, read_urdf

    model = read_urdf(urdf)
    chosen = joint_list(joints)
    arm = model.movable_chain(calibration.ee_frame) if chosen is None else chosen
    check_urdf_joints(model, arm, calibration.ee_frame)
    return arm


def arm_kinematics(
    args: argparse.Namespace, urdf: str, calibration: "CameraCalibration", joints: Sequence[str]
) -> "ArmKinematics":
    """Forward / inverse kinematics of ``joints`` to the calibration's ``ee_frame``, in ``--joint-units``, with
    ``--ik-orientation-weight`` (LeRobot's solver, made here)."""
    from .kinematics import ArmKinematics

    return ArmKinematics(
        str(urdf),
        calibration.ee_frame,
        list(joints),
        units=args.joint_units,
        orientation_weight=args.ik_orientation_weight,
    )


def client_options(args: argparse.Namespace) -> Dict[str, Any]:
    """The ``PolicyClient`` keywords of ``--token``, ``--tls-root-cert`` (when given) and ``--resize-to-model``."""
    kw: Dict[str, Any] = {"resize_to_model": bool(args.resize_to_model)}
    if args.token:
        kw["token"] = args.token
    if args.tls_root_cert:
        kw["tls_root_cert"] = args.tls_root_cert
    return kw
