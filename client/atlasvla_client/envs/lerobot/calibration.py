"""The wrist camera's calibration file: intrinsics and the hand-to-camera transform T_h2e, as JSON.

Format (``format`` and ``version`` are required, so a file of another kind is refused rather than misread)::

    {
      "format": "atlasvla-camera-calibration",
      "version": 1,
      "camera": "wrist",                     # the LeRobot camera key (robot.observation_features) it calibrates
      "ee_frame": "panda_grasptarget",       # the URDF link T_h2e is expressed in: the end-effector frame
      "intrinsics": {"fx": 110.85, "fy": 110.85, "cx": 64.0, "cy": 64.0, "width": 128, "height": 128},
      "hand_to_camera": [[0, -0.98481, -0.17365, 0.06], [1, 0, 0, 0], [0, -0.17365, 0.98481, -0.08], [0, 0, 0, 1]],
      "note": "optional free text: who measured it, when, the reprojection error"
    }

``intrinsics``
    Pinhole intrinsics of the images the camera delivers to the robot's observation (after any resizing or
    rotation LeRobot's camera config applies), in pixels: focal lengths ``fx``, ``fy`` (finite, > 0), principal
    point ``cx`` in ``[0, width]``, ``cy`` in ``[0, height]`` (pixel (row r, col c) has its centre at
    ``(c + 0.5, r + 0.5)``), and the image size ``width`` x ``height``, which must equal the camera's
    ``(height, width, 3)`` feature. The service assumes an undistorted image (no distortion coefficients).
``hand_to_camera``
    T_h2e, 4x4 row-major: the camera's pose in the end-effector frame ``ee_frame``, with the OpenCV camera frame
    (x right, y down, z forward along the optical axis), translation in METRES. It must be rigid: finite, rotation
    orthonormal with determinant +1 (no reflection, no scale), last row (0, 0, 0, 1), and the camera within
    ``MAX_HAND_TO_CAMERA_M`` of the frame's origin (a larger translation is almost always millimetres).
    The camera's pose in the robot base frame is then ``T_base_ee @ T_h2e``.

Unknown keys are refused (a misspelt key would otherwise be ignored). Every error is a
:class:`~atlasvla_client.envs.lerobot.errors.BridgeInputError` naming the field, e.g. ``calibration.intrinsics.fx``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional

import numpy as np

from atlasvla_client.camera import CameraIntrinsics
from atlasvla_client.errors import ContractError
from atlasvla_client.tensors import DEFAULT_RIGID_TOL, check_rigid

from .errors import BridgeInputError

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "MAX_HAND_TO_CAMERA_M",
    "CameraCalibration",
    "load_calibration",
    "parse_calibration",
    "write_calibration",
]

CALIBRATION_FORMAT = "atlasvla-camera-calibration"
CALIBRATION_VERSION = 1
#: Largest camera offset from the end-effector frame's origin accepted, metres.
MAX_HAND_TO_CAMERA_M = 1.0
_KEYS = {"format", "version", "camera", "ee_frame", "intrinsics", "hand_to_camera", "note"}
_INTRINSICS_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


@dataclass(frozen=True)
class CameraCalibration:
    """A validated calibration: ``camera`` (LeRobot camera key), ``ee_frame`` (URDF link), ``intrinsics``
    (pixels) and ``hand_to_camera`` (T_h2e, float64 4x4, metres, OpenCV camera frame in ``ee_frame``)."""

    camera: str
    ee_frame: str
    intrinsics: CameraIntrinsics
    hand_to_camera: np.ndarray
    note: str = ""

    def to_json(self) -> Dict[str, Any]:
        """The file's JSON document."""
        doc: Dict[str, Any] = {
            "format": CALIBRATION_FORMAT,
            "version": CALIBRATION_VERSION,
            "camera": self.camera,
            "ee_frame": self.ee_frame,
            "intrinsics": self.intrinsics.as_dict(),
            "hand_to_camera": np.asarray(self.hand_to_camera, dtype=np.float64).tolist(),
        }
        if self.note:
            doc["note"] = self.note
        return doc


def _name(doc: Mapping[str, Any], key: str, field: str) -> str:
    v = doc.get(key)
    if not isinstance(v, str) or not v.strip():
        raise BridgeInputError(f"{field}.{key}", f"must be a non-empty string, got {v!r}")
    return v


def _number(v: Any, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BridgeInputError(field, f"must be a number, got {v!r}")
    if not math.isfinite(float(v)):
        raise BridgeInputError(field, f"must be finite, got {v!r}")
    return float(v)


def _intrinsics(v: Any, field: str) -> CameraIntrinsics:
    if not isinstance(v, Mapping):
        raise BridgeInputError(field, f"must be an object with {', '.join(_INTRINSICS_KEYS)}, got {v!r}")
    unknown = sorted(set(v) - set(_INTRINSICS_KEYS))
    if unknown:
        raise BridgeInputError(f"{field}.{unknown[0]}", f"unknown key (expected {', '.join(_INTRINSICS_KEYS)})")
    for key in _INTRINSICS_KEYS:
        if key not in v:
            raise BridgeInputError(f"{field}.{key}", "missing")
    size: Dict[str, int] = {}
    for key in ("width", "height"):
        s = v[key]
        if isinstance(s, bool) or not isinstance(s, int) or s < 1:
            raise BridgeInputError(f"{field}.{key}", f"must be a positive integer number of pixels, got {s!r}")
        size[key] = s
    fx, fy = (_number(v[k], f"{field}.{k}") for k in ("fx", "fy"))
    for key, f in (("fx", fx), ("fy", fy)):
        if f <= 0:
            raise BridgeInputError(f"{field}.{key}", f"focal length must be > 0 pixels, got {f}")
    cx, cy = _number(v["cx"], f"{field}.cx"), _number(v["cy"], f"{field}.cy")
    for key, c, bound in (("cx", cx, size["width"]), ("cy", cy, size["height"])):
        if not 0 <= c <= bound:
            raise BridgeInputError(f"{field}.{key}", f"principal point must be in [0, {bound}] pixels, got {c}")
    return CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=size["width"], height=size["height"])


def _hand_to_camera(v: Any, field: str, tol: float) -> np.ndarray:
    rows = v if isinstance(v, list) else None
    if rows is None or len(rows) != 4 or any(not isinstance(r, list) or len(r) != 4 for r in rows):
        raise BridgeInputError(field, "must be a 4x4 matrix, a list of 4 rows of 4 numbers (row-major)")
    for i, row in enumerate(rows):
        for j, x in enumerate(row):
            _number(x, f"{field}[{i}][{j}]")
    try:
        T = check_rigid(np.array(rows, dtype=np.float64), field, tol=tol)
    except ContractError as exc:
        raise BridgeInputError(exc.field, f"{exc.message} (a rigid transform: rotation orthonormal, det +1)") from exc
    offset = float(np.linalg.norm(T[:3, 3]))
    if offset > MAX_HAND_TO_CAMERA_M:
        raise BridgeInputError(
            f"{field}[:3, 3]",
            f"the camera is {offset:.3g} from the end-effector frame; the translation is in metres and must be "
            f"within {MAX_HAND_TO_CAMERA_M} m (millimetres given?)",
        )
    return T


def parse_calibration(doc: Any, field: str = "calibration", *, tol: float = DEFAULT_RIGID_TOL) -> CameraCalibration:
    """Validate a calibration document (the parsed JSON) and return it; errors name ``field.<key>``."""
    if not isinstance(doc, Mapping):
        raise BridgeInputError(field, f"must be a JSON object, got {type(doc).__name__}")
    unknown = sorted(set(doc) - _KEYS)
    if unknown:
        raise BridgeInputError(f"{field}.{unknown[0]}", f"unknown key (expected {', '.join(sorted(_KEYS))})")
    if doc.get("format") != CALIBRATION_FORMAT:
        raise BridgeInputError(f"{field}.format", f"must be {CALIBRATION_FORMAT!r}, got {doc.get('format')!r}")
    if doc.get("version") != CALIBRATION_VERSION:
        raise BridgeInputError(f"{field}.version", f"must be {CALIBRATION_VERSION}, got {doc.get('version')!r}")
    for key in ("intrinsics", "hand_to_camera"):
        if key not in doc:
            raise BridgeInputError(f"{field}.{key}", "missing")
    note = doc.get("note", "")
    if not isinstance(note, str):
        raise BridgeInputError(f"{field}.note", f"must be a string, got {note!r}")
    return CameraCalibration(
        camera=_name(doc, "camera", field),
        ee_frame=_name(doc, "ee_frame", field),
        intrinsics=_intrinsics(doc["intrinsics"], f"{field}.intrinsics"),
        hand_to_camera=_hand_to_camera(doc["hand_to_camera"], f"{field}.hand_to_camera", tol),
        note=note,
    )


def load_calibration(path: str, *, tol: float = DEFAULT_RIGID_TOL) -> CameraCalibration:
    """Read and validate the calibration file at ``path``; errors name the file and the field."""
    field = f"calibration ({path})"
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise BridgeInputError(field, f"cannot be read: {exc.strerror or exc}") from exc
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BridgeInputError(field, f"is not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from exc
    return parse_calibration(doc, field, tol=tol)


def write_calibration(
    path: str,
    camera: str,
    ee_frame: str,
    intrinsics: CameraIntrinsics,
    hand_to_camera: Any,
    note: Optional[str] = None,
) -> CameraCalibration:
    """Validate and write a calibration file (the parent folder is created); returns what was written."""
    cal = CameraCalibration(camera, ee_frame, intrinsics, np.asarray(hand_to_camera, dtype=np.float64), note or "")
    checked = parse_calibration(json.loads(json.dumps(cal.to_json())))  # what a reader will get, validated
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(checked.to_json(), f, indent=2)
        f.write("\n")
    return checked
