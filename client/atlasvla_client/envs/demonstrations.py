"""The project's demonstration files, read and written with numpy and h5py only (no torch), so simulator and robot
venvs without torch (LIBERO's, LeRobot's) read and write exactly what training reads.

Demonstration dataset: one HDF5 file per episode, plus a small JSON index per directory.

Layout of a dataset directory::

    DIR/episode_000000.h5      one episode each, numbered by episode index
    DIR/episode_000001.h5
    DIR/index.json             summary of every complete episode (rebuilt by write_index)

Schema of ``episode_NNNNNN.h5`` (``SCHEMA_VERSION`` = 1). T = number of control steps; row t holds
the observation at step t and the action taken from it (LIBERO-style obs/action pairs, the last
action is the one that completed the task)::

    file attributes
        format           "atlasvla-episode"
        schema_version   int, 1
        complete         bool, True (written last: a file without it is an aborted write)
        task             str, e.g. "pick-place"
        instruction      str, e.g. "put the red cube in the tray"
        seed             int, layout seed of the episode (env.reset(seed))
        success          bool, task success judged from simulator state
        num_steps        int, T
        control_dt       float, seconds per control step
        action_mode      "delta_ee" (ACTION_MODE_DELTA_EE of policy.proto)
        action_names     JSON list ["dx","dy","dz","drx","dry","drz","gripper"]
        has_depth        bool, whether ``depth`` is recorded (absent in files before it: True)
        source           str, who produced the actions: "scripted-expert" (the expert drove), "dagger"
                         (a policy drove; actions are the expert's labels of the visited states)
        metadata         JSON object, free-form (env settings, expert parameters, timings)
    datasets
        wrist_rgb        uint8   [T, H, W, 3]  RGB, row 0 = top; chunked per frame, gzip
        depth            uint16  [T, H, W]     millimetres along the optical axis, 0 = missing
                         (or float32 metres; attribute ``units`` = "mm" | "m"); chunked, gzip.
                         Absent when the file attribute ``has_depth`` is False: a camera without
                         depth, whose episodes train (and are served) through the learned depth head
        ee_pose          float64 [T, 4, 4]     end-effector pose in the base frame
        gripper          float32 [T]           gripper state, 0 = open, 1 = closed
        joints           float32 [T, 7]        arm joint angles, radians
        actions          float32 [T, 7]        DELTA_EE: dx dy dz (m, base), drx dry drz (rotation
                                               vector, base, R' = Exp(dr) R), gripper 0 open / 1 close
        action_chunks    float32 [T, K, 7]     optional: step t's target chunk (e.g. the expert's own
                                               plan from a state an on-policy episode visited); absent,
                                               training takes actions[t : t + K]
        intrinsics       float64 [6]           fx, fy, cx, cy, width, height (also as attributes
                                               fx, fy, cx, cy, width, height of this dataset)
        hand_to_camera   float64 [4, 4]        T_h2e: camera pose (OpenCV axes) in the EE frame

    Camera pose at step t: ``T_ex = ee_pose[t] @ hand_to_camera``; a pixel (u, v) with depth d lifts
    to ``T_ex @ [d (u - cx)/fx, d (v - cy)/fy, d, 1]``.

``index.json``::

    {"schema_version": 1, "episodes": [{"file": "episode_000000.h5", "task": ..., "seed": ...,
      "success": ..., "num_steps": ..., "instruction": ..., "image_size": [H, W]}, ...],
     "num_episodes": N, "num_steps": total, "tasks": {"pick-place": n, ...}}

API: writing :func:`write_episode`, :func:`write_index`, :func:`is_complete`, :func:`episode_path`,
:func:`remove_stale_temporaries`; reading :func:`read_episode` (-> :class:`RecordedEpisode`),
:func:`read_episode_attrs`, :func:`read_header`, :func:`list_episodes`, :func:`load_index`, :func:`trainable`;
:class:`DatasetError` for anything the schema does not allow, naming the file. Reading validates the schema version
and every shape. Writes go to a temporary file in the same directory and are renamed into place, so a reader never
sees half a file. The format name, schema version and action names come from :mod:`atlasvla_client.contract`; h5py is
imported by the functions that open files, not at import.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Mapping, Optional

import numpy as np
from numpy.typing import ArrayLike

from atlasvla_client.contract import ACTION_NAMES, EPISODE_FORMAT, EPISODE_SCHEMA_VERSION

__all__ = [
    "ALL_FIELDS",
    "DatasetError",
    "RecordedEpisode",
    "SOURCE_DAGGER",
    "list_episodes",
    "load_index",
    "read_episode",
    "read_episode_attrs",
    "trainable",
    "INDEX_NAME",
    "INTRINSICS_KEYS",
    "episode_path",
    "is_complete",
    "read_header",
    "remove_stale_temporaries",
    "write_episode",
    "write_index",
]

INDEX_NAME = "index.json"
INTRINSICS_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
_EPISODE_RE = re.compile(r"^episode_(\d{6,})\.h5$")
_TMP_RE = re.compile(r"^\.episode_\d{6,}\.h5\..*\.tmp$")
ALL_FIELDS = ("wrist_rgb", "depth", "ee_pose", "gripper", "joints", "actions")
SOURCE_DAGGER = "dagger"


class DatasetError(ValueError):
    """An episode file is missing, incomplete, of another schema version, or malformed."""


def episode_path(directory: str, index: int) -> str:
    """``DIR/episode_NNNNNN.h5`` of episode ``index``."""
    return os.path.join(directory, f"episode_{int(index):06d}.h5")


def _intrinsics(intrinsics: Any) -> Dict[str, float]:
    if hasattr(intrinsics, "as_dict"):
        intrinsics = intrinsics.as_dict()
    if isinstance(intrinsics, Mapping):
        d = {k: float(intrinsics[k]) for k in INTRINSICS_KEYS}
    else:
        arr = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
        if arr.shape != (6,):
            raise DatasetError(f"intrinsics must have fx, fy, cx, cy, width, height; got {arr.shape}")
        d = dict(zip(INTRINSICS_KEYS, map(float, arr)))
    return d


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return str(o)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_episode(
    path: str,
    *,
    wrist_rgb: ArrayLike,
    depth: Optional[ArrayLike],
    ee_pose: ArrayLike,
    gripper: ArrayLike,
    joints: ArrayLike,
    actions: ArrayLike,
    intrinsics: Any,
    hand_to_camera: ArrayLike,
    instruction: str,
    task: str,
    seed: int,
    success: bool,
    control_dt: float = 0.1,
    source: str = "",
    metadata: Optional[Dict[str, Any]] = None,
    depth_format: str = "uint16",
    compression_level: int = 4,
    action_chunks: Optional[ArrayLike] = None,
) -> str:
    """Validate and write one episode atomically; returns ``path``.

    ``depth`` is float metres [T, H, W], or None for a camera without depth (``has_depth`` False);
    ``depth_format`` "uint16" stores millimetres (rounded, clipped to
    65.535 m, non-positive / non-finite -> 0), "float32" stores metres. Raises on a shape or dtype
    that the schema does not allow (``DatasetError``). ``action_chunks`` (optional, float32 [T, K, 7]): a
    K-action target chunk per step, e.g. the expert's own plan from each state an on-policy episode
    visited; without it a step's chunk is ``actions[t : t + K]``.
    """
    import h5py

    if depth_format not in ("uint16", "float32"):
        raise ValueError("depth_format must be 'uint16' or 'float32'")
    rgb = np.ascontiguousarray(wrist_rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise DatasetError(f"wrist_rgb must be uint8 [T,H,W,3], got {rgb.dtype} {rgb.shape}")
    n, h, w = rgb.shape[:3]
    if n == 0:
        raise DatasetError("an episode needs at least one step")
    arrays: Dict[str, np.ndarray] = dict(
        ee_pose=np.asarray(ee_pose, dtype=np.float64),
        gripper=np.asarray(gripper, dtype=np.float32),
        joints=np.asarray(joints, dtype=np.float32),
        actions=np.asarray(actions, dtype=np.float32),
    )
    if depth is not None:
        arrays["depth"] = np.asarray(depth, dtype=np.float32)
    expect = dict(depth=(n, h, w), ee_pose=(n, 4, 4), gripper=(n,), joints=(n, 7), actions=(n, 7))
    for name, shape in expect.items():
        if name in arrays and arrays[name].shape != shape:
            raise DatasetError(f"{name} must have shape {list(shape)}, got {list(arrays[name].shape)}")
    intr = _intrinsics(intrinsics)
    if (int(intr["height"]), int(intr["width"])) != (h, w):
        raise DatasetError(f"intrinsics are for {int(intr['width'])}x{int(intr['height'])} but frames are {w}x{h}")
    if action_chunks is not None:
        chunks = np.asarray(action_chunks, dtype=np.float32)
        if chunks.ndim != 3 or chunks.shape[0] != n or chunks.shape[1] < 1 or chunks.shape[2] != 7:
            raise DatasetError(f"action_chunks must have shape [{n}, K, 7], got {list(chunks.shape)}")
        if not np.all(np.isfinite(chunks)):
            raise DatasetError("action_chunks must be finite")
        arrays["action_chunks"] = chunks
    t_h2e = np.asarray(hand_to_camera, dtype=np.float64)
    if t_h2e.shape != (4, 4):
        raise DatasetError(f"hand_to_camera must be 4x4, got {list(t_h2e.shape)}")

    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=directory)
    os.close(fd)
    comp: Dict[str, Any] = dict(compression="gzip", compression_opts=int(compression_level), shuffle=True)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = EPISODE_FORMAT
            f.attrs["schema_version"] = EPISODE_SCHEMA_VERSION
            f.attrs["task"] = str(task)
            f.attrs["instruction"] = str(instruction)
            f.attrs["seed"] = int(seed)
            f.attrs["success"] = bool(success)
            f.attrs["num_steps"] = int(n)
            f.attrs["control_dt"] = float(control_dt)
            f.attrs["action_mode"] = "delta_ee"
            f.attrs["action_names"] = json.dumps(list(ACTION_NAMES))
            f.attrs["has_depth"] = depth is not None
            f.attrs["source"] = str(source)
            f.attrs["metadata"] = json.dumps(metadata or {}, default=_json_default)
            f.create_dataset("wrist_rgb", data=rgb, chunks=(1, h, w, 3), **comp)
            d = arrays.get("depth")
            if d is None:
                pass
            elif depth_format == "uint16":
                mm = np.where(np.isfinite(d) & (d > 0), np.rint(d * 1000.0), 0.0)
                ds = f.create_dataset("depth", data=np.clip(mm, 0, 65535).astype(np.uint16), chunks=(1, h, w), **comp)
                ds.attrs["units"] = "mm"
            else:
                ds = f.create_dataset("depth", data=d, chunks=(1, h, w), **comp)
                ds.attrs["units"] = "m"
            for name in ("ee_pose", "gripper", "joints", "actions"):
                f.create_dataset(name, data=arrays[name])
            if "action_chunks" in arrays:
                f.create_dataset("action_chunks", data=arrays["action_chunks"], **comp)
            ds = f.create_dataset("intrinsics", data=np.array([intr[k] for k in INTRINSICS_KEYS], np.float64))
            for k in INTRINSICS_KEYS:
                ds.attrs[k] = int(intr[k]) if k in ("width", "height") else intr[k]
            f.create_dataset("hand_to_camera", data=t_h2e)
            f.attrs["complete"] = True
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _attr(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    return v.item() if hasattr(v, "item") else v


def read_header(path: str) -> Optional[Dict[str, Any]]:
    """The attributes of a complete episode file of this schema version (``metadata`` decoded, plus
    ``image_size``), or ``None`` for a missing, unreadable, foreign or unfinished file."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            attrs = {k: _attr(v) for k, v in f.attrs.items()}
            size = [int(x) for x in f["wrist_rgb"].shape[1:3]] if "wrist_rgb" in f else None
    except OSError:
        return None
    if attrs.get("format") != EPISODE_FORMAT or attrs.get("schema_version") != EPISODE_SCHEMA_VERSION:
        return None
    if not attrs.get("complete", False):
        return None
    attrs["metadata"] = json.loads(attrs.get("metadata") or "{}")
    attrs["image_size"] = size
    return attrs


def is_complete(path: str) -> bool:
    """True when ``path`` is a completely written episode of this schema version."""
    return os.path.isfile(path) and read_header(path) is not None


def remove_stale_temporaries(directory: str) -> List[str]:
    """Delete the temporary files an interrupted write left in ``directory``; returns their names."""
    if not os.path.isdir(directory):
        return []
    stale = sorted(n for n in os.listdir(directory) if _TMP_RE.match(n))
    for n in stale:
        os.unlink(os.path.join(directory, n))
    return stale


def write_index(directory: str) -> Dict[str, Any]:
    """Scan ``directory`` and atomically write ``index.json`` over its complete episodes (the structure
    ``atlasvla.training.dataset.load_index`` reads)."""
    os.makedirs(directory, exist_ok=True)
    numbered = sorted((int(m.group(1)), n) for n in os.listdir(directory) if (m := _EPISODE_RE.match(n)) is not None)
    entries = []
    tasks: Dict[str, int] = {}
    for _, name in numbered:
        a = read_header(os.path.join(directory, name))
        if a is None:
            continue
        entries.append(
            dict(
                file=name,
                task=a["task"],
                seed=int(a["seed"]),
                success=bool(a["success"]),
                num_steps=int(a["num_steps"]),
                instruction=a["instruction"],
                image_size=a["image_size"],
            )
        )
        tasks[a["task"]] = tasks.get(a["task"], 0) + 1
    index: Dict[str, Any] = dict(
        schema_version=EPISODE_SCHEMA_VERSION,
        num_episodes=len(entries),
        num_steps=int(sum(e["num_steps"] for e in entries)),
        num_successful=int(sum(e["success"] for e in entries)),
        tasks=tasks,
        episodes=entries,
    )
    fd, tmp = tempfile.mkstemp(prefix="." + INDEX_NAME + ".", suffix=".tmp", dir=directory)
    with os.fdopen(fd, "w") as fh:
        json.dump(index, fh, indent=1)
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, os.path.join(directory, INDEX_NAME))
    return index


@dataclass
class RecordedEpisode:
    """One demonstration. Arrays are indexed by control step t = 0..T-1 (see module docstring).

    ``depth`` is always float32 metres here (0 = missing), whatever the on-disk encoding; None when the episode
    has no depth (``has_depth`` False) or it was not requested.
    Fields not requested from :func:`read_episode` are ``None``.
    """

    wrist_rgb: Optional[np.ndarray]
    depth: Optional[np.ndarray]
    ee_pose: Optional[np.ndarray]
    gripper: Optional[np.ndarray]
    joints: Optional[np.ndarray]
    actions: Optional[np.ndarray]
    intrinsics: Dict[str, float]
    hand_to_camera: np.ndarray
    instruction: str
    task: str
    seed: int
    success: bool
    num_steps: int
    control_dt: float = 0.1
    source: str = ""
    metadata: Dict[str, Any] = field(default_factory=dict)
    path: Optional[str] = None
    action_chunks: Optional[np.ndarray] = None  # float32 [T, K, 7] when the file has them (read with actions)

    @property
    def image_size(self) -> tuple:
        return (int(self.intrinsics["height"]), int(self.intrinsics["width"]))

    def __len__(self) -> int:
        return self.num_steps


def _attr_str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _check_header(f: Any, path: str) -> None:
    if _attr_str(f.attrs.get("format", "")) != EPISODE_FORMAT:
        raise DatasetError(f"{path}: not an AtlasVLA episode file (format attribute missing)")
    version = f.attrs.get("schema_version")
    if version is None:
        raise DatasetError(f"{path}: no schema_version attribute")
    if int(version) != EPISODE_SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema version {int(version)}, this reader supports {EPISODE_SCHEMA_VERSION}")
    if not bool(f.attrs.get("complete", False)):
        raise DatasetError(f"{path}: incomplete episode (the write was interrupted)")


def read_episode_attrs(path: str) -> Dict[str, Any]:
    """The file attributes (header only, no arrays), validated; ``metadata`` decoded."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            _check_header(f, path)
            attrs = {
                k: (_attr_str(v) if isinstance(v, (bytes, str)) else v.item() if hasattr(v, "item") else v)
                for k, v in f.attrs.items()
            }
            attrs["image_size"] = [int(x) for x in f["wrist_rgb"].shape[1:3]] if "wrist_rgb" in f else None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot open as HDF5 ({exc})") from exc
    attrs["metadata"] = json.loads(attrs.get("metadata") or "{}")
    attrs["action_names"] = json.loads(attrs.get("action_names") or "[]")
    return attrs


def read_episode(path: str, fields: Optional[Iterable[str]] = None) -> RecordedEpisode:
    """Read and validate one episode. ``fields`` limits which per-step arrays are loaded
    (default all of ``wrist_rgb, depth, ee_pose, gripper, joints, actions``)."""
    want = set(ALL_FIELDS if fields is None else fields)
    unknown = want - set(ALL_FIELDS)
    if unknown:
        raise ValueError(f"unknown fields {sorted(unknown)}; known: {ALL_FIELDS}")
    import h5py

    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no such episode file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot open as HDF5 ({exc})") from exc
    with f:
        _check_header(f, path)
        has_depth = bool(f.attrs.get("has_depth", True))
        needed = [k for k in (*ALL_FIELDS, "intrinsics", "hand_to_camera") if has_depth or k != "depth"]
        missing = [k for k in needed if k not in f]
        if missing:
            raise DatasetError(f"{path}: missing datasets {missing}")
        T = int(f.attrs["num_steps"])
        rgb_shape = f["wrist_rgb"].shape
        if len(rgb_shape) != 4 or rgb_shape[0] != T or rgb_shape[3] != 3:
            raise DatasetError(f"{path}: wrist_rgb has shape {list(rgb_shape)}, expected [{T}, H, W, 3]")
        H, W = int(rgb_shape[1]), int(rgb_shape[2])
        expect = dict(
            wrist_rgb=(T, H, W, 3),
            depth=(T, H, W),
            ee_pose=(T, 4, 4),
            gripper=(T,),
            joints=(T, 7),
            actions=(T, 7),
            intrinsics=(6,),
            hand_to_camera=(4, 4),
        )
        dtypes = dict(wrist_rgb=(np.uint8,), depth=(np.uint16, np.float32))
        if not has_depth:
            del expect["depth"]
        for name, shape in expect.items():
            if f[name].shape != shape:
                raise DatasetError(f"{path}: {name} has shape {list(f[name].shape)}, expected {list(shape)}")
            if name in dtypes and f[name].dtype not in dtypes[name]:
                raise DatasetError(
                    f"{path}: {name} has dtype {f[name].dtype}, expected one of "
                    f"{[np.dtype(d).name for d in dtypes[name]]}"
                )
        chunks = None
        if "action_chunks" in f:
            cs = f["action_chunks"].shape
            if len(cs) != 3 or cs[0] != T or cs[1] < 1 or cs[2] != 7:
                raise DatasetError(f"{path}: action_chunks has shape {list(cs)}, expected [{T}, K, 7]")
            if "actions" in want:
                chunks = f["action_chunks"][()].astype(np.float32)
        intr_arr = f["intrinsics"][()]
        intr = dict(zip(INTRINSICS_KEYS, map(float, intr_arr)))
        intr["width"], intr["height"] = int(intr["width"]), int(intr["height"])
        if (intr["height"], intr["width"]) != (H, W):
            raise DatasetError(f"{path}: intrinsics are for {intr['width']}x{intr['height']}, frames are {W}x{H}")
        out: Dict[str, Optional[np.ndarray]] = {k: None for k in ALL_FIELDS}
        for name in want - (set() if has_depth else {"depth"}):
            arr = f[name][()]
            if name == "depth":
                units = _attr_str(f[name].attrs.get("units", "m" if arr.dtype == np.float32 else "mm"))
                arr = arr.astype(np.float32) / 1000.0 if units == "mm" else arr.astype(np.float32)
            out[name] = arr
        return RecordedEpisode(
            **out,
            intrinsics=intr,
            hand_to_camera=f["hand_to_camera"][()],
            instruction=_attr_str(f.attrs["instruction"]),
            task=_attr_str(f.attrs["task"]),
            seed=int(f.attrs["seed"]),
            success=bool(f.attrs["success"]),
            num_steps=T,
            control_dt=float(f.attrs.get("control_dt", 0.1)),
            source=_attr_str(f.attrs.get("source", "")),
            metadata=json.loads(_attr_str(f.attrs.get("metadata", "{}")) or "{}"),
            path=path,
            action_chunks=chunks,
        )


def trainable(attrs: Dict[str, Any]) -> bool:
    """Whether an episode's actions are fit to imitate: a successful demonstration, or an on-policy
    episode (source "dagger") whatever its outcome: its actions are the expert's labels, not what the
    failing policy did."""
    return bool(attrs["success"]) or attrs.get("source") == SOURCE_DAGGER


def list_episodes(
    directory: str, success_only: bool = False, task: Optional[str] = None, trainable_only: bool = False
) -> List[str]:
    """Paths of the complete episode files in ``directory``, sorted by episode index.

    Temporary files of writes in progress are ignored; ``success_only`` / ``task`` /
    ``trainable_only`` (:func:`trainable`) filter on the file attributes (which means opening each
    file's header)."""
    if not os.path.isdir(directory):
        return []
    numbered = sorted(
        ((int(m.group(1)), n) for n in os.listdir(directory) if (m := _EPISODE_RE.match(n)) is not None),
        key=lambda item: item[0],
    )
    paths = []
    for _, n in numbered:
        p = os.path.join(directory, n)
        if success_only or trainable_only or task is not None:
            try:
                a = read_episode_attrs(p)
            except DatasetError:
                continue
            if success_only and not a["success"]:
                continue
            if trainable_only and not trainable(a):
                continue
            if task is not None and a["task"] != task:
                continue
        paths.append(p)
    return paths


def load_index(directory: str) -> dict:
    """Read ``index.json`` (rebuild it with :func:`write_index` if missing)."""
    path = os.path.join(directory, INDEX_NAME)
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no index; run write_index({directory!r}) or `atlasvla collect`")
    with open(path) as fh:
        index = json.load(fh)
    if int(index.get("schema_version", -1)) != EPISODE_SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema version {index.get('schema_version')!r}, expected {EPISODE_SCHEMA_VERSION}")
    return index


def actions_sha256(directory: str) -> str:
    """sha256 of every complete episode's ``actions`` (float32 bytes, C order), in episode order: the
    fingerprint that says a re-collection (seeded) gave the same demonstrations, without their images."""
    import hashlib

    import h5py

    digest = hashlib.sha256()
    for path in list_episodes(directory):
        with h5py.File(path, "r") as f:
            if not bool(f.attrs.get("complete", False)):
                continue
            digest.update(np.ascontiguousarray(f["actions"][...], np.float32).tobytes())
    return digest.hexdigest()
