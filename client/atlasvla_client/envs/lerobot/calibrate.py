"""Measure the wrist camera's calibration file from a checkerboard session: the intrinsics (OpenCV's
``calibrateCamera``) and T_h2e (``calibrateHandEye``), written with :func:`~.calibration.write_calibration`.

A session is a folder with ``session.json`` and one image per view, the board fixed in the workspace and the arm
at a different pose for each view (``capture-calibration`` records one from a LeRobot robot)::

    {"format": "atlasvla-calibration-session", "version": 1, "camera": "wrist",
     "views": [{"image": "view_000.png", "joints": {"shoulder_pan": 3.1, ...}},    # robot units, or
               {"image": "view_001.png", "ee_pose": [[...4x4 row-major, base frame, metres...]]}, ...]}

``joints`` need the arm's kinematics (the URDF and ``ee_frame`` the bridge uses) to become end-effector poses;
``ee_pose`` is used as it is. Then, per view: the board's inner corners (``findChessboardCorners``, refined to
sub-pixel), the camera's intrinsics from every view that found them (radial k1, k2 and tangential distortion
fitted, k3 fixed at 0), each view's board pose in the camera
(``solvePnP``), and the camera's pose in the end-effector frame from the pairs of end-effector and board poses
(Tsai's method). OpenCV puts pixel centres at integer coordinates, the service at +0.5: the written ``cx``, ``cy``
are OpenCV's plus 0.5. The note records the views used, the reprojection error and the lens distortion OpenCV
measured (the service assumes none: a large one is reported as a warning in the result).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from atlasvla_client.camera import CameraIntrinsics

from .calibration import CameraCalibration, write_calibration
from .errors import BridgeInputError

__all__ = ["SESSION_FORMAT", "SESSION_VERSION", "Board", "CalibrationResult", "calibrate_session", "write_session"]

SESSION_FORMAT = "atlasvla-calibration-session"
SESSION_VERSION = 1
#: Fewer views with the board found than this cannot constrain T_h2e (and hardly the intrinsics).
MIN_VIEWS = 5


@dataclass(frozen=True)
class Board:
    """A printed checkerboard: ``cols`` x ``rows`` inner corners, squares of ``square_m`` metres."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise BridgeInputError("board", f"needs at least 3 x 3 inner corners, got {self.cols}x{self.rows}")
        if not (math.isfinite(self.square_m) and 0 < self.square_m < 1):
            raise BridgeInputError("square", f"the square side must be in (0, 1) metres, got {self.square_m}")

    @classmethod
    def parse(cls, text: str, square_m: float) -> "Board":
        """``"9x6"`` (inner corners, columns x rows) and the square side in metres."""
        try:
            cols, rows = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise BridgeInputError("board", f"expected COLSxROWS inner corners, e.g. 9x6, got {text!r}") from None
        return cls(cols, rows, float(square_m))

    def points(self) -> np.ndarray:
        """The inner corners in the board frame (z = 0), float32 [cols * rows, 3], metres, OpenCV's order."""
        p = np.zeros((self.cols * self.rows, 3), np.float32)
        p[:, :2] = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2) * self.square_m
        return p


@dataclass
class CalibrationResult:
    """What :func:`calibrate_session` measured and wrote."""

    calibration: CameraCalibration
    views: int  # views with the board found (used)
    skipped: List[str]  # images without the board
    rms_px: float  # calibrateCamera's reprojection error
    distortion: List[float]  # OpenCV's k1 k2 p1 p2 k3 (the service assumes 0)
    warnings: List[str]

    def to_json(self) -> Dict[str, Any]:
        return {
            **self.calibration.to_json(),
            "views": self.views,
            "skipped": self.skipped,
            "rms_px": round(self.rms_px, 4),
            "distortion": [round(v, 5) for v in self.distortion],
            "warnings": self.warnings,
        }


def write_session(folder: str, camera: str, views: Sequence[Dict[str, Any]]) -> str:
    """``session.json`` in ``folder`` for ``views`` (each ``{"image": NAME, "joints": {...}}`` or with
    ``"ee_pose"``); returns its path."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "session.json")
    doc = {"format": SESSION_FORMAT, "version": SESSION_VERSION, "camera": camera, "views": list(views)}
    with open(path, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    return path


def _read_session(folder: str) -> Dict[str, Any]:
    path = os.path.join(folder, "session.json")
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise BridgeInputError("session", f"{folder} has no session.json (capture-calibration writes one)") from None
    except json.JSONDecodeError as exc:
        raise BridgeInputError("session", f"{path} is not JSON: {exc.msg} at line {exc.lineno}") from exc
    if not isinstance(doc, dict) or doc.get("format") != SESSION_FORMAT or doc.get("version") != SESSION_VERSION:
        raise BridgeInputError("session", f"{path} is not a calibration session ({SESSION_FORMAT} v{SESSION_VERSION})")
    if not isinstance(doc.get("views"), list) or not doc["views"]:
        raise BridgeInputError("session.views", f"{path} lists no views")
    return doc


def _ee_pose(view: Dict[str, Any], i: int, fk: Optional[Callable[[Dict[str, float]], np.ndarray]]) -> np.ndarray:
    field = f"session.views[{i}]"
    if "ee_pose" in view:
        T = np.asarray(view["ee_pose"], dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise BridgeInputError(f"{field}.ee_pose", f"must be a finite 4x4 matrix, got shape {T.shape}")
        return T
    if "joints" in view:
        if fk is None:
            raise BridgeInputError(
                "urdf", f"{field} has joint readings: give --urdf (and --joints) to turn them into poses"
            )
        return fk({str(k): float(v) for k, v in dict(view["joints"]).items()})
    raise BridgeInputError(field, "needs joints (robot units) or ee_pose (4x4, base frame)")


def calibrate_session(
    folder: str,
    board: Board,
    *,
    ee_frame: str,
    out: Optional[str] = None,
    fk: Optional[Callable[[Dict[str, float]], np.ndarray]] = None,
) -> CalibrationResult:
    """Measure the calibration of the session in ``folder`` (module docstring) with ``board``; written to ``out``
    when given. ``fk``: joint readings -> end-effector pose (4x4, base frame), for views with ``joints``."""
    import cv2

    doc = _read_session(folder)
    camera = str(doc.get("camera") or "")
    if not camera:
        raise BridgeInputError("session.camera", "missing: the robot's camera key the session was taken with")
    pattern = (board.cols, board.rows)
    obj, img, ee, used, skipped = [], [], [], [], []
    size: Optional[Tuple[int, int]] = None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    for i, view in enumerate(doc["views"]):
        name = str(view.get("image", ""))
        gray = cv2.imread(os.path.join(folder, name), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise BridgeInputError(f"session.views[{i}].image", f"cannot read {os.path.join(folder, name)!r}")
        hw = (gray.shape[1], gray.shape[0])
        if size is not None and hw != size:
            raise BridgeInputError(f"session.views[{i}].image", f"{name} is {hw[0]}x{hw[1]}, the others {size}")
        size = hw
        T = _ee_pose(view, i, fk)
        found, corners = cv2.findChessboardCorners(gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH)
        if not found:
            skipped.append(name)
            continue
        obj.append(board.points())
        img.append(cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria))
        ee.append(T)
        used.append(name)
    if len(used) < MIN_VIEWS:
        raise BridgeInputError(
            "session.views",
            f"the {board.cols}x{board.rows} board was found in {len(used)} of {len(doc['views'])} views; at least "
            f"{MIN_VIEWS} are needed (check --board: inner corners, columns x rows)",
        )
    assert size is not None
    # k3 fixed at 0 (OpenCV's advice for lenses that are not fisheye: a free k3 trades off against k1, k2)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=cv2.CALIB_FIX_K3)
    # the board's pose in the camera from the intrinsics alone: the lens model the service uses (no distortion)
    r_t2c, t_t2c = [], []
    for p, c in zip(obj, img):
        ok, rvec, tvec = cv2.solvePnP(p, c, K, dist)
        r_t2c.append(cv2.Rodrigues(rvec)[0])
        t_t2c.append(tvec.reshape(3))
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in ee], [T[:3, 3] for T in ee], r_t2c, t_t2c, method=cv2.CALIB_HAND_EYE_TSAI
    )
    h2e = np.eye(4)
    h2e[:3, :3], h2e[:3, 3] = R, np.asarray(t).reshape(3)
    w, h = size
    intr = CameraIntrinsics(
        fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]) + 0.5, cy=float(K[1, 2]) + 0.5, width=w, height=h
    )
    distortion = [float(v) for v in np.asarray(dist).reshape(-1)[:5]]
    warnings = []
    if rms > 1.0:
        warnings.append(f"reprojection error {rms:.2f} px is high: blurred views, or the board is not flat")
    if max(abs(v) for v in distortion[:2]) > 0.1:
        warnings.append(
            f"the lens distortion (k1 {distortion[0]:.3f}, k2 {distortion[1]:.3f}) is large; the service assumes "
            "none, so its 3D memory is off by it: undistort the robot's images first"
        )
    note = f"calibrate: {len(used)} views, board {board.cols}x{board.rows} x {board.square_m} m, rms {rms:.3f} px"
    cal = (
        write_calibration(out, camera, ee_frame, intr, h2e, note)
        if out
        else CameraCalibration(camera, ee_frame, intr, h2e, note)
    )
    return CalibrationResult(cal, len(used), skipped, float(rms), distortion, warnings)
