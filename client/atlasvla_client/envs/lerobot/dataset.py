"""LeRobotDataset v3.0 in and out: this project's demonstrations exported to LeRobot's format, LeRobot datasets
imported for training, and served episodes recorded as they run (LeRobot 0.7.1's writer and reader; the lerobot venv).

The features an AtlasVLA episode has in a LeRobotDataset (``atlas_features``; T frames, one per control step, row
t = the observation at step t and the action taken from it, as in the demonstration files)::

    observation.images.wrist         video  (H, W, 3)  the wrist camera, RGB
    observation.images.wrist_depth   video  (H, W, 1)  the wrist camera's depth map, millimetres (uint16 frames,
                                                       ``is_depth_map``); absent for a camera without depth
    observation.state                float32 [n + 1]   the arm joints (radians, robot order), then the gripper
                                                       state (0 open, 1 closed): what a LeRobot policy reads
    observation.ee_pose              float64 [16]      the end-effector pose in the base frame, 4x4 row-major, m
    action                           float32 [7]       DELTA_EE: dx dy dz (m, base), drx dry drz (rotation vector,
                                                       base, R' = Exp(dr) R), gripper 0 open / 1 close
    action.joints                    float32 [m]       recordings only: the joint-space action the robot applied,
                                                       in its own units and ``action_features`` order
    camera.intrinsics                float64 [6]       fx, fy, cx, cy, width, height (pixels): constant per episode
    camera.hand_to_camera            float64 [16]      T_h2e, the camera pose (OpenCV axes) in the EE frame, 4x4
                                                       row-major: constant per episode
    episode.seed                     int64   [1]       the episode's layout seed (0 for a real arm)
    next.success                     bool    [1]       True on the last frame of a successful episode
    task                             (LeRobot's own)   the instruction

The per-episode constants are columns (repeated on every frame) rather than side files, so LeRobot's own tools
(merge, split, delete episodes) keep them; keys outside ``observation.*`` / ``action*`` are ignored by LeRobot
policies. Video frames are lossy for RGB (AV1) and close to lossless for depth (12-bit log-quantised HEVC, about 1 mm
at 1 m); ``use_videos=False`` stores PNG frames instead and round-trips both exactly (docs/lerobot.md has the figures).

API: :func:`atlas_features`, :class:`LeRobotRecorder` (frames in as they happen, episodes out),
:func:`export_demonstrations` (demonstration files -> LeRobotDataset), :func:`import_lerobot_dataset` (LeRobotDataset
-> demonstration files, from either this layout or a plain joint-space LeRobot recording with the arm's URDF and a
calibration file). LeRobot (and torch) is imported inside the functions that read or write, not at import.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from atlasvla_client.contract import ACTION_NAMES
from atlasvla_client.envs.demonstrations import INTRINSICS_KEYS

from .errors import BridgeInputError

if TYPE_CHECKING:
    from .calibration import CameraCalibration
    from .kinematics import ArmKinematics
    from .safety import GripperMapping

__all__ = [
    "KEY_ACTION",
    "KEY_DEPTH",
    "KEY_EE_POSE",
    "KEY_HAND_TO_CAMERA",
    "KEY_INTRINSICS",
    "KEY_RGB",
    "KEY_ROBOT_ACTION",
    "KEY_SEED",
    "KEY_STATE",
    "KEY_SUCCESS",
    "JointSpaceSource",
    "LeRobotRecorder",
    "atlas_features",
    "delta_ee",
    "export_demonstrations",
    "import_lerobot_dataset",
]

KEY_RGB = "observation.images.wrist"
KEY_DEPTH = "observation.images.wrist_depth"
KEY_STATE = "observation.state"
KEY_EE_POSE = "observation.ee_pose"
KEY_ACTION = "action"
KEY_ROBOT_ACTION = "action.joints"
KEY_INTRINSICS = "camera.intrinsics"
KEY_HAND_TO_CAMERA = "camera.hand_to_camera"
KEY_SEED = "episode.seed"
KEY_SUCCESS = "next.success"
_IMAGE_NAMES = ["height", "width", "channels"]
_POSE_NAMES = [f"T{r}{c}" for r in range(4) for c in range(4)]


def atlas_features(
    image_size: Tuple[int, int],
    joint_names: Sequence[str],
    *,
    depth: bool = True,
    use_videos: bool = True,
    robot_action_names: Optional[Sequence[str]] = None,
) -> Dict[str, Dict[str, Any]]:
    """The LeRobot feature specification of an AtlasVLA episode (module docstring) for frames of ``image_size``
    (height, width), the arm ``joint_names``; ``robot_action_names`` adds ``action.joints``."""
    h, w = int(image_size[0]), int(image_size[1])
    kind = "video" if use_videos else "image"
    f: Dict[str, Dict[str, Any]] = {KEY_RGB: {"dtype": kind, "shape": (h, w, 3), "names": _IMAGE_NAMES}}
    if depth:
        f[KEY_DEPTH] = {"dtype": kind, "shape": (h, w, 1), "names": _IMAGE_NAMES, "info": {"is_depth_map": True}}
    f[KEY_STATE] = {"dtype": "float32", "shape": (len(joint_names) + 1,), "names": [*joint_names, "gripper"]}
    f[KEY_EE_POSE] = {"dtype": "float64", "shape": (16,), "names": _POSE_NAMES}
    f[KEY_ACTION] = {"dtype": "float32", "shape": (7,), "names": list(ACTION_NAMES)}
    if robot_action_names is not None:
        names = list(robot_action_names)
        f[KEY_ROBOT_ACTION] = {"dtype": "float32", "shape": (len(names),), "names": names}
    f[KEY_INTRINSICS] = {"dtype": "float64", "shape": (6,), "names": list(INTRINSICS_KEYS)}
    f[KEY_HAND_TO_CAMERA] = {"dtype": "float64", "shape": (16,), "names": _POSE_NAMES}
    f[KEY_SEED] = {"dtype": "int64", "shape": (1,), "names": None}
    f[KEY_SUCCESS] = {"dtype": "bool", "shape": (1,), "names": None}
    return f


def _depth_mm(depth: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """A depth map as LeRobot stores it here: uint16 millimetres [H, W, 1] (float metres rounded, 0 = missing)."""
    if depth is None:
        return None
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.dtype == np.uint16:
        return d[..., None]
    mm = np.where(np.isfinite(d) & (d > 0), np.rint(d.astype(np.float64) * 1000.0), 0.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)[..., None]


class LeRobotRecorder:
    """Write AtlasVLA episodes into a LeRobotDataset at ``root`` as they happen: :meth:`add` per control step,
    :meth:`end_episode` with the outcome, :meth:`close` at the end. An existing dataset at ``root`` is appended to
    (its features must be these). One frame is held back until the next arrives, so the last frame of an episode
    carries ``next.success``. ``fps``: the control rate (an integer, LeRobot's)."""

    def __init__(
        self,
        root: str,
        *,
        repo_id: str,
        fps: int,
        image_size: Tuple[int, int],
        joint_names: Sequence[str],
        depth: bool = True,
        use_videos: bool = True,
        robot_type: Optional[str] = None,
        robot_action_names: Optional[Sequence[str]] = None,
    ) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if int(fps) != fps or fps <= 0:
            raise BridgeInputError(
                "fps", f"a LeRobotDataset needs a positive whole number of frames a second, got {fps}"
            )
        self.features = atlas_features(
            image_size, joint_names, depth=depth, use_videos=use_videos, robot_action_names=robot_action_names
        )
        self.root = os.path.abspath(root)
        if os.path.isfile(os.path.join(self.root, "meta", "info.json")):
            self.dataset = LeRobotDataset.resume(repo_id, root=self.root)
            _check_same_features(self.dataset.meta.features, self.features, self.root)
        else:
            self.dataset = LeRobotDataset.create(
                repo_id, fps=int(fps), features=self.features, root=self.root, robot_type=robot_type,
                use_videos=use_videos,
            )  # fmt: skip
        self._held: Optional[Dict[str, Any]] = None
        self.frames = 0
        self.episodes_written: List[int] = []

    def add(
        self,
        *,
        rgb: np.ndarray,
        depth: Optional[np.ndarray],
        ee_pose: np.ndarray,
        joints: np.ndarray,
        gripper: float,
        action: np.ndarray,
        intrinsics: Any,
        hand_to_camera: np.ndarray,
        instruction: str,
        seed: int = 0,
        robot_action: Optional[np.ndarray] = None,
    ) -> None:
        """One control step: the observation (wrist ``rgb`` uint8 [H, W, 3], ``depth`` metres or uint16 mm or
        None, ``ee_pose`` 4x4, ``joints`` rad, ``gripper`` [0, 1]) and the DELTA_EE ``action`` executed from it."""
        intr = intrinsics.as_dict() if hasattr(intrinsics, "as_dict") else dict(intrinsics)
        frame: Dict[str, Any] = {
            KEY_RGB: np.ascontiguousarray(rgb, dtype=np.uint8),
            KEY_STATE: np.append(np.asarray(joints, np.float32), np.float32(gripper)).astype(np.float32),
            KEY_EE_POSE: np.asarray(ee_pose, np.float64).reshape(16),
            KEY_ACTION: np.asarray(action, np.float32).reshape(7),
            KEY_INTRINSICS: np.array([float(intr[k]) for k in INTRINSICS_KEYS], np.float64),
            KEY_HAND_TO_CAMERA: np.asarray(hand_to_camera, np.float64).reshape(16),
            KEY_SEED: np.array([int(seed)], np.int64),
            "task": str(instruction),
        }
        if KEY_DEPTH in self.features:
            if depth is None:
                raise BridgeInputError("depth", "this dataset records depth but the step has none")
            frame[KEY_DEPTH] = _depth_mm(depth)
        if KEY_ROBOT_ACTION in self.features:
            if robot_action is None:
                raise BridgeInputError("robot_action", "this dataset records action.joints but the step has none")
            frame[KEY_ROBOT_ACTION] = np.asarray(robot_action, np.float32)
        self._flush(success=False)
        self._held = frame

    def _flush(self, success: bool) -> None:
        if self._held is not None:
            self._held[KEY_SUCCESS] = np.array([bool(success)])
            self.dataset.add_frame(self._held)
            self._held = None
            self.frames += 1

    def end_episode(self, success: bool) -> Optional[int]:
        """Save the episode (the last frame's ``next.success`` = ``success``); its episode index, or None when it
        had no frame (nothing is written)."""
        self._flush(success=bool(success))
        if not self.dataset.has_pending_frames():
            return None
        index = int(self.dataset.meta.total_episodes)
        self.dataset.save_episode()
        self.episodes_written.append(index)
        return index

    def discard(self) -> None:
        """Drop the episode in progress."""
        self._held = None
        if self.dataset.has_pending_frames():
            self.dataset.clear_episode_buffer()

    def close(self) -> None:
        """Finalize the dataset (LeRobot's footer metadata); idempotent."""
        self.dataset.finalize()


def _check_same_features(have: Dict[str, Any], want: Dict[str, Any], root: str) -> None:
    for key, spec in want.items():
        got = have.get(key)
        if got is None or got["dtype"] != spec["dtype"] or tuple(got["shape"]) != tuple(spec["shape"]):
            raise BridgeInputError(
                "record",
                f"{root} holds a LeRobotDataset whose feature {key!r} is "
                f"{None if got is None else (got['dtype'], tuple(got['shape']))}, this recording's is "
                f"{(spec['dtype'], tuple(spec['shape']))}: record into a new folder",
            )


# -- export: demonstration files -> LeRobotDataset ------------------------------------------------------------


def export_demonstrations(
    source: str,
    root: str,
    *,
    repo_id: str,
    use_videos: bool = True,
    include_failed: bool = False,
    depth: bool = True,
    robot_type: Optional[str] = None,
) -> Dict[str, Any]:
    """Every complete demonstration file of ``source`` (``episode_NNNNNN.h5``) into a new LeRobotDataset at
    ``root``. Failed episodes are skipped unless ``include_failed`` (their ``next.success`` stays False).
    ``depth=False`` leaves the depth map out. Returns a summary (episodes, frames, skipped)."""
    from atlasvla_client.envs.demonstrations import list_episodes, read_episode

    if os.path.exists(os.path.join(root, "meta", "info.json")):
        raise BridgeInputError("root", f"{root} already holds a LeRobotDataset: export into a new folder")
    paths = list_episodes(source)
    if not paths:
        raise BridgeInputError("source", f"no demonstration files (episode_NNNNNN.h5) in {source}")
    recorder: Optional[LeRobotRecorder] = None
    skipped: List[str] = []
    frames = 0
    try:
        for path in paths:
            ep = read_episode(path)
            assert ep.wrist_rgb is not None and ep.actions is not None and ep.joints is not None
            assert ep.ee_pose is not None and ep.gripper is not None
            if not ep.success and not include_failed:
                skipped.append(os.path.basename(path))
                continue
            with_depth = depth and ep.depth is not None
            fps = 1.0 / ep.control_dt
            if recorder is None:
                recorder = LeRobotRecorder(
                    root,
                    repo_id=repo_id,
                    fps=int(round(fps)),
                    image_size=ep.image_size,
                    joint_names=[f"joint_{i + 1}" for i in range(ep.joints.shape[1])],
                    depth=with_depth,
                    use_videos=use_videos,
                    robot_type=robot_type,
                )
                first = os.path.basename(path)
            if abs(fps - recorder.dataset.meta.fps) > 1e-6 or (KEY_DEPTH in recorder.features) != with_depth:
                raise BridgeInputError(
                    "source",
                    f"{path}: {fps:g} frames a second, depth {with_depth}; {first} (the dataset's first episode): "
                    f"{recorder.dataset.meta.fps}, depth {KEY_DEPTH in recorder.features}. One dataset, one rate",
                )
            for t in range(ep.num_steps):
                recorder.add(
                    rgb=ep.wrist_rgb[t],
                    depth=None if not with_depth else ep.depth[t],  # type: ignore[index]
                    ee_pose=ep.ee_pose[t],
                    joints=ep.joints[t],
                    gripper=float(ep.gripper[t]),
                    action=ep.actions[t],
                    intrinsics=ep.intrinsics,
                    hand_to_camera=ep.hand_to_camera,
                    instruction=ep.instruction,
                    seed=ep.seed,
                )
            recorder.end_episode(ep.success)
            frames += ep.num_steps
    finally:
        if recorder is not None:
            recorder.close()
    if recorder is None:
        raise BridgeInputError("source", f"every episode of {source} failed; give --include-failed to export them")
    return {
        "root": os.path.abspath(root),
        "repo_id": repo_id,
        "episodes": len(recorder.episodes_written),
        "frames": frames,
        "skipped_failed": skipped,
        "videos": bool(use_videos),
        "depth": KEY_DEPTH in recorder.features,
    }


# -- import: LeRobotDataset -> demonstration files ------------------------------------------------------------


def _so3_log(R: np.ndarray) -> np.ndarray:
    """The rotation vector of a rotation matrix (inverse of Exp), float64 [3]."""
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * v
    if np.pi - angle < 1e-6:  # near pi: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        axis *= np.sign(np.where(v == 0, 1.0, v))
        return angle * axis / max(float(np.linalg.norm(axis)), 1e-12)
    return angle / (2.0 * np.sin(angle)) * v


def delta_ee(pose_now: np.ndarray, pose_target: np.ndarray, gripper: float) -> np.ndarray:
    """The DELTA_EE action moving ``pose_now`` to ``pose_target`` (4x4, base frame): dp = p' - p, dr = Log(R' R^T),
    and the ``gripper`` command; float32 [7]."""
    a, b = np.asarray(pose_now, np.float64), np.asarray(pose_target, np.float64)
    dr = _so3_log(b[:3, :3] @ a[:3, :3].T)
    return np.concatenate([b[:3, 3] - a[:3, 3], dr, [float(gripper)]]).astype(np.float32)


@dataclass(frozen=True)
class JointSpaceSource:
    """How to read a plain joint-space LeRobot recording (``lerobot-record``: ``observation.state`` and
    ``action`` are joint positions, one ``observation.images.<camera>``) as AtlasVLA episodes: the arm's
    ``kinematics`` (URDF, end-effector frame, joint units), the wrist camera's ``calibration`` (camera key,
    intrinsics, T_h2e), the ``gripper`` mapping, and optionally the depth map's key."""

    kinematics: "ArmKinematics"
    calibration: "CameraCalibration"
    gripper: "GripperMapping"
    depth_key: Optional[str] = None


def _names(features: Dict[str, Any], key: str) -> List[str]:
    names = features[key].get("names")
    if isinstance(names, dict):  # some LeRobot datasets nest them: {"motors": [...]}
        names = next(iter(names.values()))
    return [str(n) for n in names] if names else []


def _column_index(names: List[str], wanted: Sequence[str], key: str) -> List[int]:
    out = []
    for j in wanted:
        for cand in (j, f"{j}.pos"):
            if cand in names:
                out.append(names.index(cand))
                break
        else:
            raise BridgeInputError("joints", f"{key} has no column {j!r} (nor {j}.pos); its names: {names}")
    return out


def import_lerobot_dataset(
    root: str,
    out: str,
    *,
    repo_id: str = "local/dataset",
    depth: str = "auto",
    joint_space: Optional[JointSpaceSource] = None,
    task: str = "lerobot",
    episodes: Optional[Sequence[int]] = None,
) -> Dict[str, Any]:
    """Every episode (or ``episodes``) of the LeRobotDataset at ``root`` as demonstration files in ``out``
    (``episode_NNNNNN.h5`` numbered by LeRobot episode index, then ``index.json``), ready for ``atlasvla train
    --data OUT``.

    A dataset in this module's layout carries everything. Any other (a plain joint-space recording) needs
    ``joint_space``: the end-effector pose is forward kinematics of ``observation.state``'s arm joints, the
    DELTA_EE action the motion from that pose to the forward kinematics of ``action``'s joint targets, the gripper
    from the mapping. ``depth``: ``auto`` (this layout's depth map when present, or ``joint_space.depth_key``),
    ``none`` (the episodes train through the learned depth head, as a camera without depth is served). Episodes
    already written in ``out`` are kept."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from atlasvla_client.envs.demonstrations import episode_path, is_complete, write_episode, write_index

    if depth not in ("auto", "none"):
        raise BridgeInputError("depth", f"must be auto or none, got {depth!r}")
    if not os.path.isfile(os.path.join(root, "meta", "info.json")):
        raise BridgeInputError("root", f"{root} holds no LeRobotDataset (no meta/info.json)")
    ds = LeRobotDataset(repo_id, root=root, return_uint8=True, depth_output_unit="m")
    feats = ds.meta.features
    ours = all(k in feats for k in (KEY_RGB, KEY_EE_POSE, KEY_INTRINSICS, KEY_HAND_TO_CAMERA, KEY_ACTION))
    if ours:
        cam_key, depth_key = KEY_RGB, (KEY_DEPTH if KEY_DEPTH in feats else None)
    elif joint_space is None:
        raise BridgeInputError(
            "root",
            f"{root} is not in AtlasVLA's layout (it lacks {KEY_EE_POSE}, {KEY_INTRINSICS} ...): a joint-space "
            "recording needs --urdf and --calibration (docs/lerobot.md)",
        )
    else:
        cam_key = f"observation.images.{joint_space.calibration.camera}"
        if cam_key not in feats:
            cams = [k for k in feats if k.startswith("observation.images.")]
            raise BridgeInputError("camera", f"{root} has no camera {cam_key!r}; its cameras: {cams}")
        depth_key = None if joint_space.depth_key is None else f"observation.images.{joint_space.depth_key}"
        if depth_key is not None and depth_key not in feats:
            raise BridgeInputError("depth", f"{root} has no depth map {depth_key!r}")
        for key in ("observation.state", "action"):
            if key not in feats:
                raise BridgeInputError("root", f"{root} has no {key!r}")
    if depth == "none":
        depth_key = None
    h, w = int(feats[cam_key]["shape"][0]), int(feats[cam_key]["shape"][1])
    arrow = ds.hf_dataset.with_format(None).data.table  # the parquet columns in their stored dtypes (float64 poses)
    wanted = range(int(ds.meta.total_episodes)) if episodes is None else [int(e) for e in episodes]
    written, kept, frames = [], [], 0
    os.makedirs(out, exist_ok=True)
    for e in wanted:
        meta = ds.meta.episodes[e]
        lo, hi = int(meta["dataset_from_index"]), int(meta["dataset_to_index"])
        path = episode_path(out, e)
        if is_complete(path):
            kept.append(e)
            continue
        cols = {k: _column(arrow, k, lo, hi) for k in arrow.column_names if not k.startswith("observation.images.")}
        rgb = np.empty((hi - lo, h, w, 3), np.uint8)
        dep = None if depth_key is None else np.empty((hi - lo, h, w), np.float32)
        for i in range(lo, hi):
            item = ds[i]
            rgb[i - lo] = _uint8_frame(item[cam_key].numpy())
            if dep is not None:
                dep[i - lo] = item[depth_key].numpy()[0]
        instruction = str(ds[lo]["task"])
        success = bool(np.asarray(cols[KEY_SUCCESS]).any()) if KEY_SUCCESS in cols else False
        if ours:
            pose = np.asarray(cols[KEY_EE_POSE], np.float64).reshape(-1, 4, 4)
            state = np.asarray(cols[KEY_STATE], np.float32)
            actions = np.asarray(cols[KEY_ACTION], np.float32)
            intr_rows = np.asarray(cols[KEY_INTRINSICS], np.float64)
            h2e_rows = np.asarray(cols[KEY_HAND_TO_CAMERA], np.float64)
            for name, rows in (("camera.intrinsics", intr_rows), ("camera.hand_to_camera", h2e_rows)):
                if not np.all(rows == rows[0]):
                    raise BridgeInputError(name, f"{root} episode {e}: changes within the episode")
            intrinsics = dict(zip(INTRINSICS_KEYS, intr_rows[0].tolist()))
            hand_to_camera = h2e_rows[0].reshape(4, 4)
            joints, gripper = state[:, :-1], state[:, -1]
            seed = int(np.asarray(cols[KEY_SEED]).reshape(-1)[0]) if KEY_SEED in cols else int(e)
        else:
            assert joint_space is not None
            kin, grip_map = joint_space.kinematics, joint_space.gripper
            s_names, a_names = _names(feats, "observation.state"), _names(feats, "action")
            s_idx = _column_index(s_names, kin.joints, "observation.state")
            a_idx = _column_index(a_names, kin.joints, "action")
            g = grip_map.key[: -len(".pos")] if grip_map.key.endswith(".pos") else grip_map.key
            gs, ga = _column_index(s_names, [g], "observation.state")[0], _column_index(a_names, [g], "action")[0]
            state_q = np.asarray(cols["observation.state"], np.float64)
            act_q = np.asarray(cols["action"], np.float64)
            pose = np.stack([kin.fk(q[s_idx]) for q in state_q])
            target = np.stack([kin.fk(q[a_idx]) for q in act_q])
            gripper = np.array([grip_map.state(v) for v in state_q[:, gs]], np.float32)
            closes = [1.0 if grip_map.state(v) >= 0.5 else 0.0 for v in act_q[:, ga]]
            actions = np.stack([delta_ee(pose[t], target[t], closes[t]) for t in range(len(pose))])
            joints = np.stack([kin.to_radians(q[s_idx]) for q in state_q]).astype(np.float32)
            intrinsics = joint_space.calibration.intrinsics.as_dict()
            hand_to_camera = joint_space.calibration.hand_to_camera
            seed = int(e)
        if joints.shape[1] != 7:
            joints = _pad_joints(joints)
        write_episode(
            path,
            wrist_rgb=rgb,
            depth=dep,
            ee_pose=pose,
            gripper=gripper,
            joints=joints,
            actions=actions,
            intrinsics=intrinsics,
            hand_to_camera=hand_to_camera,
            instruction=instruction,
            task=task,
            seed=seed,
            success=success,
            control_dt=1.0 / float(ds.meta.fps),
            source="lerobot-dataset",
            metadata={
                "lerobot_root": os.path.abspath(root),
                "lerobot_episode": e,
                "layout": "atlasvla" if ours else "joint-space",
            },
        )
        written.append(e)
        frames += hi - lo
    index = write_index(out)
    return {
        "out": os.path.abspath(out),
        "written": written,
        "kept": kept,
        "frames": frames,
        "layout": "atlasvla" if ours else "joint-space",
        "depth": depth_key is not None,
        "index_episodes": index["num_episodes"],
        "index_successful": index["num_successful"],
    }


def _column(table: Any, key: str, lo: int, hi: int) -> np.ndarray:
    """Rows ``lo:hi`` of a parquet column as numpy in its stored dtype ([n] or [n, k] for a fixed-size list)."""
    import pyarrow as pa

    col = table.column(key).slice(lo, hi - lo).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).reshape(hi - lo, col.type.list_size)
    return col.to_numpy(zero_copy_only=False)


def _uint8_frame(chw: np.ndarray) -> np.ndarray:
    """A frame as LeRobot's reader returns it ([C, H, W]: uint8 from video, float in [0, 1] from PNG frames) as uint8
    [H, W, C]; the float values are k / 255 exactly, so rounding gives back the stored bytes."""
    if chw.dtype != np.uint8:
        chw = np.clip(np.rint(chw.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
    return chw.transpose(1, 2, 0)


def _pad_joints(joints: np.ndarray) -> np.ndarray:
    """The demonstration files hold 7 joint angles (informational: the model reads the end-effector pose): an arm
    with fewer is padded with zeros, one with more keeps its first 7."""
    out = np.zeros((joints.shape[0], 7), np.float32)
    n = min(7, joints.shape[1])
    out[:, :n] = joints[:, :n]
    return out
