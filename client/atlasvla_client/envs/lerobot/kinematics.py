"""The end-effector pose of a LeRobot arm from its joint readings, and joint targets for a pose, from its URDF.

Forward and inverse kinematics are LeRobot's own :class:`lerobot.model.kinematics.RobotKinematics` (placo), which
takes joint angles in degrees; :class:`ArmKinematics` converts from the robot's units (``deg``, what LeRobot's
arms report with ``use_degrees``, or ``rad``). The URDF's root link is the robot base frame the service's poses are
in, and ``ee_frame`` (a URDF link, the calibration file's ``ee_frame``) is the end-effector frame.

Before anything is solved, :func:`check_urdf_joints` reads the URDF (plain XML) and checks that the robot's arm
joints are exactly the movable joints on the URDF's chain from its root to ``ee_frame``, by name: a joint the robot
reports that the chain lacks, or a chain joint the robot does not report (which forward kinematics would hold at
zero), is refused with both lists. The robot's joint readings must use the URDF's zero and sign conventions, as
LeRobot's own end-effector pipelines assume (its SO-101 URDF is made for its calibration).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .errors import BridgeInputError

__all__ = ["ArmKinematics", "UrdfModel", "check_urdf_joints", "read_urdf"]

_MOVABLE = ("revolute", "continuous", "prismatic")
UNITS = ("deg", "rad")


@dataclass(frozen=True)
class UrdfModel:
    """A URDF's joints (name -> (type, parent link, child link)) and link names."""

    path: str
    joints: Dict[str, Tuple[str, str, str]]
    links: Tuple[str, ...]

    @property
    def root(self) -> str:
        """The link that is no joint's child (the robot base)."""
        children = {child for _, _, child in self.joints.values()}
        roots = [link for link in self.links if link not in children]
        if len(roots) != 1:
            raise BridgeInputError(f"urdf ({self.path})", f"expected one root link, found {roots}")
        return roots[0]

    def chain(self, link: str) -> List[str]:
        """The joints from the root to ``link``, root first."""
        by_child = {child: (name, parent) for name, (_, parent, child) in self.joints.items()}
        out: List[str] = []
        while link in by_child:
            name, link = by_child[link]
            out.append(name)
        return out[::-1]

    def movable_chain(self, link: str) -> List[str]:
        """The movable (revolute, continuous, prismatic) joints from the root to ``link``."""
        return [j for j in self.chain(link) if self.joints[j][0] in _MOVABLE]


def read_urdf(path: str) -> UrdfModel:
    """Parse the URDF at ``path`` (links and joints only; meshes are not read)."""
    field = f"urdf ({path})"
    if not os.path.isfile(path):
        raise BridgeInputError(field, "no such file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise BridgeInputError(field, f"is not valid XML: {exc}") from exc
    if root.tag != "robot":
        raise BridgeInputError(field, f"the root element is <{root.tag}>, not <robot>")
    joints: Dict[str, Tuple[str, str, str]] = {}
    for j in root.findall("joint"):
        parent, child = j.find("parent"), j.find("child")
        name = j.get("name")
        if not name or parent is None or child is None:
            raise BridgeInputError(f"{field}.joint", f"a <joint> lacks a name, <parent> or <child>: {j.attrib}")
        joints[name] = (str(j.get("type")), str(parent.get("link")), str(child.get("link")))
    links = tuple(str(link.get("name")) for link in root.findall("link"))
    if not joints or not links:
        raise BridgeInputError(field, "has no joints or no links")
    return UrdfModel(path=path, joints=joints, links=links)


def check_urdf_joints(model: UrdfModel, arm_joints: Sequence[str], ee_frame: str) -> List[str]:
    """Check the robot's ``arm_joints`` against the URDF's chain to ``ee_frame``; return that chain (root first).

    Raises :class:`BridgeInputError` (field ``urdf.ee_frame`` or ``urdf.joints``) naming what is missing where."""
    field = f"urdf ({model.path})"
    if ee_frame not in model.links:
        raise BridgeInputError(
            f"{field}.ee_frame", f"no link {ee_frame!r} (the calibration's ee_frame); links: {list(model.links)}"
        )
    chain = model.movable_chain(ee_frame)
    robot, urdf = list(arm_joints), set(chain)
    not_in_urdf = [j for j in robot if j not in urdf]
    not_reported = [j for j in chain if j not in set(robot)]
    if not_in_urdf or not_reported:
        parts = []
        if not_in_urdf:
            parts.append(f"the robot's joints {not_in_urdf} are not movable joints of the chain to {ee_frame!r}")
        if not_reported:
            parts.append(f"the chain's joints {not_reported} are not among the robot's joints")
        raise BridgeInputError(
            f"{field}.joints", f"{'; '.join(parts)} (robot: {robot}; URDF chain to {ee_frame!r}: {chain})"
        )
    prismatic = [j for j in chain if model.joints[j][0] == "prismatic"]
    if prismatic:
        raise BridgeInputError(
            f"{field}.joints", f"prismatic joints {prismatic} on the arm's chain (RobotKinematics takes angles only)"
        )
    return chain


class ArmKinematics:
    """Forward / inverse kinematics of the arm joints ``joints`` (robot order, robot ``units``) to ``ee_frame``.

    ``orientation_weight``: weight of the orientation against the position (1) in inverse kinematics; 1 for a
    6- or 7-joint arm, lower (LeRobot's SO-100 pipeline uses 0.01) for a 5-joint arm that cannot reach every
    orientation. ``solver``: a ``RobotKinematics``-like object (tests); default LeRobot's, made here."""

    def __init__(
        self,
        urdf_path: str,
        ee_frame: str,
        joints: Sequence[str],
        *,
        units: str = "deg",
        orientation_weight: float = 1.0,
        solver: Optional[Any] = None,
    ) -> None:
        if units not in UNITS:
            raise BridgeInputError("joint_units", f"must be one of {UNITS}, got {units!r}")
        if not (np.isfinite(orientation_weight) and orientation_weight >= 0):
            raise BridgeInputError("ik_orientation_weight", f"must be finite and >= 0, got {orientation_weight}")
        self.urdf_path = urdf_path
        self.ee_frame = ee_frame
        self.joints = list(joints)
        self.units = units
        self.orientation_weight = float(orientation_weight)
        if solver is None:
            from lerobot.model.kinematics import RobotKinematics

            solver = RobotKinematics(urdf_path, target_frame_name=ee_frame, joint_names=self.joints)
        self._solver = solver

    def _to_deg(self, q: Any) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape[0] != len(self.joints):
            raise ValueError(f"expected {len(self.joints)} joint positions ({self.joints}), got {q.shape[0]}")
        return q if self.units == "deg" else np.rad2deg(q)

    def _from_deg(self, q_deg: Any) -> np.ndarray:
        q = np.asarray(q_deg, dtype=np.float64).reshape(-1)
        return q if self.units == "deg" else np.deg2rad(q)

    def to_radians(self, q: Any) -> np.ndarray:
        """Joint positions in the robot's units -> radians."""
        return np.deg2rad(self._to_deg(q))

    def fk(self, q: Any) -> np.ndarray:
        """The pose of ``ee_frame`` in the base frame (float64 4x4, metres) at joint positions ``q``."""
        return np.array(self._solver.forward_kinematics(self._to_deg(q)), dtype=np.float64)

    def ik(self, q_now: Any, target: Any) -> Tuple[np.ndarray, float]:
        """Joint positions (robot units) bringing ``ee_frame`` to ``target`` (4x4, base frame), solved from
        ``q_now``, and the remaining position error of the solution (metres)."""
        T = np.asarray(target, dtype=np.float64)
        q_deg = self._solver.inverse_kinematics(
            self._to_deg(q_now), T, position_weight=1.0, orientation_weight=self.orientation_weight
        )
        q = self._from_deg(q_deg)
        err = float(np.linalg.norm(self.fk(q)[:3, 3] - T[:3, 3]))
        return q, err
