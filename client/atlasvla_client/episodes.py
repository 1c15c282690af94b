"""The project's demonstration schema, written with numpy and h5py only (no torch): one HDF5 file per episode
plus ``index.json``.

The schema is documented (and read: ``read_episode``, ``load_index``) by :mod:`atlasvla.training.dataset`, which
writes through this module; its format name, schema version and action names come from
:mod:`atlasvla_client.contract`. It lives in the client so that simulator venvs without torch (LIBERO's) write
the same files.

API: :func:`write_episode`, :func:`is_complete`, :func:`episode_path`, :func:`remove_stale_temporaries`,
:func:`write_index`, :func:`read_header`; :class:`DatasetError` for anything the schema does not allow.
Writes go to a temporary file in the same directory and are renamed into place, so a reader never sees half a file.
h5py is imported by the functions that open files, not at import.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from typing import Any, Dict, List, Mapping, Optional

import numpy as np
from numpy.typing import ArrayLike

from atlasvla_client.contract import ACTION_NAMES, EPISODE_FORMAT, EPISODE_SCHEMA_VERSION

__all__ = [
    "DatasetError",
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
    action_chunks: Optional[ArrayLike] = None,
) -> str:
    """Validate and write one episode atomically; returns ``path``.

    ``depth`` is float metres [T, H, W]; ``depth_format`` "uint16" stores millimetres (rounded, clipped to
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
        depth=np.asarray(depth, dtype=np.float32),
        ee_pose=np.asarray(ee_pose, dtype=np.float64),
        gripper=np.asarray(gripper, dtype=np.float32),
        joints=np.asarray(joints, dtype=np.float32),
        actions=np.asarray(actions, dtype=np.float32),
    )
    expect = dict(depth=(n, h, w), ee_pose=(n, 4, 4), gripper=(n,), joints=(n, 7), actions=(n, 7))
    for name, shape in expect.items():
        if arrays[name].shape != shape:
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
            f.attrs["source"] = str(source)
            f.attrs["metadata"] = json.dumps(metadata or {}, default=_json_default)
            f.create_dataset("wrist_rgb", data=rgb, chunks=(1, h, w, 3), **comp)
            d = arrays["depth"]
            if depth_format == "uint16":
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
