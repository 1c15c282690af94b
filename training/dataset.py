"""Demonstration dataset: one HDF5 file per episode, plus a small JSON index per directory.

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
        source           str, who produced the actions: "scripted-expert" (the expert drove), "dagger"
                         (a policy drove; actions are the expert's labels of the visited states)
        metadata         JSON object, free-form (env settings, expert parameters, timings)
    datasets
        wrist_rgb        uint8   [T, H, W, 3]  RGB, row 0 = top; chunked per frame, gzip
        depth            uint16  [T, H, W]     millimetres along the optical axis, 0 = missing
                         (or float32 metres; attribute ``units`` = "mm" | "m"); chunked, gzip
        ee_pose          float64 [T, 4, 4]     end-effector pose in the base frame
        gripper          float32 [T]           gripper state, 0 = open, 1 = closed
        joints           float32 [T, 7]        arm joint angles, radians
        actions          float32 [T, 7]        DELTA_EE: dx dy dz (m, base), drx dry drz (rotation
                                               vector, base, R' = Exp(dr) R), gripper 0 open / 1 close
        intrinsics       float64 [6]           fx, fy, cx, cy, width, height (also as attributes
                                               fx, fy, cx, cy, width, height of this dataset)
        hand_to_camera   float64 [4, 4]        T_h2e: camera pose (OpenCV axes) in the EE frame

    Camera pose at step t: ``T_ex = ee_pose[t] @ hand_to_camera``; a pixel (u, v) with depth d lifts
    to ``T_ex @ [d (u - cx)/fx, d (v - cy)/fy, d, 1]``.

``index.json``::

    {"schema_version": 1, "episodes": [{"file": "episode_000000.h5", "task": ..., "seed": ...,
      "success": ..., "num_steps": ..., "instruction": ..., "image_size": [H, W]}, ...],
     "num_episodes": N, "num_steps": total, "tasks": {"pick-place": n, ...}}

API: :func:`write_episode`, :func:`read_episode` (-> :class:`Episode`), :func:`read_episode_attrs`,
:func:`is_complete`, :func:`list_episodes`, :func:`episode_path`, :func:`write_index`,
:func:`load_index`. Reading validates the schema version and every shape and raises
:class:`DatasetError` with the file name on any mismatch. Writes go to a temporary file in the same
directory and are renamed into place, so a reader never sees half a file.

Imports numpy and h5py only (no torch); the format, schema version and action names are the client's contract
(`atlasvla_client.contract`), which the torch-free LIBERO writer (`atlasvla_client.libero.writer`) shares.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Optional

import h5py
import numpy as np
from numpy.typing import ArrayLike

from atlasvla_client.contract import ACTION_NAMES
from atlasvla_client.contract import EPISODE_FORMAT as FORMAT
from atlasvla_client.contract import EPISODE_SCHEMA_VERSION as SCHEMA_VERSION

__all__ = [
    "SCHEMA_VERSION",
    "FORMAT",
    "ACTION_NAMES",
    "DatasetError",
    "Episode",
    "write_episode",
    "read_episode",
    "read_episode_attrs",
    "is_complete",
    "list_episodes",
    "trainable",
    "SOURCE_DAGGER",
    "episode_path",
    "write_index",
    "load_index",
    "INDEX_NAME",
]

INDEX_NAME = "index.json"
_EPISODE_RE = re.compile(r"^episode_(\d{6,})\.h5$")
_INTR_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
ALL_FIELDS = ("wrist_rgb", "depth", "ee_pose", "gripper", "joints", "actions")


class DatasetError(ValueError):
    """An episode file is missing, incomplete, of another schema version, or malformed."""


@dataclass
class Episode:
    """One demonstration. Arrays are indexed by control step t = 0..T-1 (see module docstring).

    ``depth`` is always float32 metres here (0 = missing), whatever the on-disk encoding.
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

    @property
    def image_size(self) -> tuple:
        return (int(self.intrinsics["height"]), int(self.intrinsics["width"]))

    def __len__(self) -> int:
        return self.num_steps


def episode_path(directory: str, index: int) -> str:
    return os.path.join(directory, f"episode_{int(index):06d}.h5")


def _intrinsics_dict(intrinsics: Any) -> Dict[str, float]:
    if hasattr(intrinsics, "as_dict"):
        intrinsics = intrinsics.as_dict()
    if isinstance(intrinsics, dict):
        d = {k: float(intrinsics[k]) for k in _INTR_KEYS}
    else:
        arr = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
        if arr.shape != (6,):
            raise DatasetError(f"intrinsics must have fx, fy, cx, cy, width, height; got {arr.shape}")
        d = dict(zip(_INTR_KEYS, map(float, arr)))
    d["width"], d["height"] = int(d["width"]), int(d["height"])
    return d


def write_episode(
    path: str,
    *,
    wrist_rgb: ArrayLike,
    depth: ArrayLike,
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
) -> str:
    """Validate and write one episode atomically (temp file in the same directory, then rename).

    ``depth`` is float metres [T,H,W]; ``depth_format`` "uint16" stores millimetres (rounded,
    clipped to 65.535 m, non-positive/non-finite -> 0) and "float32" stores metres exactly.
    Returns ``path``.
    """
    if depth_format not in ("uint16", "float32"):
        raise ValueError("depth_format must be 'uint16' or 'float32'")
    rgb = np.ascontiguousarray(wrist_rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise DatasetError(f"wrist_rgb must be uint8 [T,H,W,3], got {rgb.dtype} {rgb.shape}")
    T, H, W = rgb.shape[:3]
    arrays: Dict[str, np.ndarray] = dict(
        depth=np.asarray(depth, dtype=np.float32),
        ee_pose=np.asarray(ee_pose, dtype=np.float64),
        gripper=np.asarray(gripper, dtype=np.float32),
        joints=np.asarray(joints, dtype=np.float32),
        actions=np.asarray(actions, dtype=np.float32),
    )
    expect = dict(depth=(T, H, W), ee_pose=(T, 4, 4), gripper=(T,), joints=(T, 7), actions=(T, 7))
    for name, shape in expect.items():
        if arrays[name].shape != shape:
            raise DatasetError(f"{name} must have shape {list(shape)}, got {list(arrays[name].shape)}")
    intr = _intrinsics_dict(intrinsics)
    if (intr["height"], intr["width"]) != (H, W):
        raise DatasetError(f"intrinsics are for {intr['width']}x{intr['height']} but frames are {W}x{H}")
    T_h2e = np.asarray(hand_to_camera, dtype=np.float64)
    if T_h2e.shape != (4, 4):
        raise DatasetError(f"hand_to_camera must be 4x4, got {list(T_h2e.shape)}")
    if T == 0:
        raise DatasetError("an episode needs at least one step")

    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=directory)
    os.close(fd)
    comp = dict(compression="gzip", compression_opts=int(compression_level), shuffle=True)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["task"] = str(task)
            f.attrs["instruction"] = str(instruction)
            f.attrs["seed"] = int(seed)
            f.attrs["success"] = bool(success)
            f.attrs["num_steps"] = int(T)
            f.attrs["control_dt"] = float(control_dt)
            f.attrs["action_mode"] = "delta_ee"
            f.attrs["action_names"] = json.dumps(list(ACTION_NAMES))
            f.attrs["source"] = str(source)
            f.attrs["metadata"] = json.dumps(metadata or {}, default=_json_default)
            f.create_dataset("wrist_rgb", data=rgb, chunks=(1, H, W, 3), **comp)
            if depth_format == "uint16":
                d = arrays["depth"]
                mm = np.where(np.isfinite(d) & (d > 0), np.rint(d * 1000.0), 0.0)
                ds = f.create_dataset("depth", data=np.clip(mm, 0, 65535).astype(np.uint16), chunks=(1, H, W), **comp)
                ds.attrs["units"] = "mm"
            else:
                ds = f.create_dataset("depth", data=arrays["depth"], chunks=(1, H, W), **comp)
                ds.attrs["units"] = "m"
            for name in ("ee_pose", "gripper", "joints", "actions"):
                f.create_dataset(name, data=arrays[name])
            ds = f.create_dataset("intrinsics", data=np.array([intr[k] for k in _INTR_KEYS], np.float64))
            for k in _INTR_KEYS:
                ds.attrs[k] = intr[k]
            f.create_dataset("hand_to_camera", data=T_h2e)
            f.attrs["complete"] = True
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    return str(o)


def _attr_str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _check_header(f: h5py.File, path: str) -> None:
    if _attr_str(f.attrs.get("format", "")) != FORMAT:
        raise DatasetError(f"{path}: not an AtlasVLA episode file (format attribute missing)")
    version = f.attrs.get("schema_version")
    if version is None:
        raise DatasetError(f"{path}: no schema_version attribute")
    if int(version) != SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema version {int(version)}, this reader supports {SCHEMA_VERSION}")
    if not bool(f.attrs.get("complete", False)):
        raise DatasetError(f"{path}: incomplete episode (the write was interrupted)")


def read_episode_attrs(path: str) -> Dict[str, Any]:
    """The file attributes (header only, no arrays), validated; ``metadata`` decoded."""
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


def is_complete(path: str) -> bool:
    """True when ``path`` is a readable, completely written episode of this schema version."""
    if not os.path.isfile(path):
        return False
    try:
        read_episode_attrs(path)
        return True
    except DatasetError:
        return False


def read_episode(path: str, fields: Optional[Iterable[str]] = None) -> Episode:
    """Read and validate one episode. ``fields`` limits which per-step arrays are loaded
    (default all of ``wrist_rgb, depth, ee_pose, gripper, joints, actions``)."""
    want = set(ALL_FIELDS if fields is None else fields)
    unknown = want - set(ALL_FIELDS)
    if unknown:
        raise ValueError(f"unknown fields {sorted(unknown)}; known: {ALL_FIELDS}")
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no such episode file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: cannot open as HDF5 ({exc})") from exc
    with f:
        _check_header(f, path)
        missing = [k for k in (*ALL_FIELDS, "intrinsics", "hand_to_camera") if k not in f]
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
        for name, shape in expect.items():
            if f[name].shape != shape:
                raise DatasetError(f"{path}: {name} has shape {list(f[name].shape)}, expected {list(shape)}")
            if name in dtypes and f[name].dtype not in dtypes[name]:
                raise DatasetError(
                    f"{path}: {name} has dtype {f[name].dtype}, expected one of "
                    f"{[np.dtype(d).name for d in dtypes[name]]}"
                )
        intr_arr = f["intrinsics"][()]
        intr = dict(zip(_INTR_KEYS, map(float, intr_arr)))
        intr["width"], intr["height"] = int(intr["width"]), int(intr["height"])
        if (intr["height"], intr["width"]) != (H, W):
            raise DatasetError(f"{path}: intrinsics are for {intr['width']}x{intr['height']}, frames are {W}x{H}")
        out: Dict[str, Optional[np.ndarray]] = {k: None for k in ALL_FIELDS}
        for name in want:
            arr = f[name][()]
            if name == "depth":
                units = _attr_str(f[name].attrs.get("units", "m" if arr.dtype == np.float32 else "mm"))
                arr = arr.astype(np.float32) / 1000.0 if units == "mm" else arr.astype(np.float32)
            out[name] = arr
        return Episode(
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
        )


SOURCE_DAGGER = "dagger"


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


def write_index(directory: str) -> dict:
    """Scan ``directory`` and (atomically) write ``index.json`` summarising every complete episode."""
    entries = []
    tasks: Dict[str, int] = {}
    for p in list_episodes(directory):
        try:
            a = read_episode_attrs(p)
        except DatasetError:
            continue
        entries.append(
            dict(
                file=os.path.basename(p),
                task=a["task"],
                seed=int(a["seed"]),
                success=bool(a["success"]),
                num_steps=int(a["num_steps"]),
                instruction=a["instruction"],
                image_size=a["image_size"],
            )
        )
        tasks[a["task"]] = tasks.get(a["task"], 0) + 1
    index = dict(
        schema_version=SCHEMA_VERSION,
        num_episodes=len(entries),
        num_steps=int(sum(e["num_steps"] for e in entries)),
        num_successful=int(sum(e["success"] for e in entries)),
        tasks=tasks,
        episodes=entries,
    )
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + INDEX_NAME + ".", suffix=".tmp", dir=directory)
    with os.fdopen(fd, "w") as fh:
        json.dump(index, fh, indent=1)
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, os.path.join(directory, INDEX_NAME))
    return index


def load_index(directory: str) -> dict:
    """Read ``index.json`` (rebuild it with :func:`write_index` if missing)."""
    path = os.path.join(directory, INDEX_NAME)
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: no index; run write_index({directory!r}) or `atlasvla collect`")
    with open(path) as fh:
        index = json.load(fh)
    if int(index.get("schema_version", -1)) != SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema version {index.get('schema_version')!r}, expected {SCHEMA_VERSION}")
    return index
