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

API: :func:`write_episode`, :func:`read_episode` (-> :class:`RecordedEpisode`), :func:`read_episode_attrs`,
:func:`is_complete`, :func:`list_episodes`, :func:`episode_path`, :func:`write_index`,
:func:`load_index`. Reading validates the schema version and every shape and raises
:class:`DatasetError` with the file name on any mismatch. Writes go to a temporary file in the same
directory and are renamed into place, so a reader never sees half a file.

Imports numpy and h5py only (no torch). Writing (`write_episode`, `write_index`, `is_complete`, `episode_path`,
`DatasetError`) is the client's torch-free `atlasvla_client.episodes`, re-exported here, so simulator venvs without
torch (LIBERO's) write exactly these files; the format, schema version and action names are the client's contract.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Optional

import h5py
import numpy as np

from atlasvla_client.contract import ACTION_NAMES
from atlasvla_client.contract import EPISODE_FORMAT as FORMAT
from atlasvla_client.contract import EPISODE_SCHEMA_VERSION as SCHEMA_VERSION
from atlasvla_client.episodes import INDEX_NAME, DatasetError, episode_path, is_complete, write_episode, write_index

__all__ = [
    "SCHEMA_VERSION",
    "FORMAT",
    "ACTION_NAMES",
    "DatasetError",
    "RecordedEpisode",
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

_EPISODE_RE = re.compile(r"^episode_(\d{6,})\.h5$")
_INTR_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
ALL_FIELDS = ("wrist_rgb", "depth", "ee_pose", "gripper", "joints", "actions")


@dataclass
class RecordedEpisode:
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
    action_chunks: Optional[np.ndarray] = None  # float32 [T, K, 7] when the file has them (read with actions)

    @property
    def image_size(self) -> tuple:
        return (int(self.intrinsics["height"]), int(self.intrinsics["width"]))

    def __len__(self) -> int:
        return self.num_steps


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


def read_episode(path: str, fields: Optional[Iterable[str]] = None) -> RecordedEpisode:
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
        chunks = None
        if "action_chunks" in f:
            cs = f["action_chunks"].shape
            if len(cs) != 3 or cs[0] != T or cs[1] < 1 or cs[2] != 7:
                raise DatasetError(f"{path}: action_chunks has shape {list(cs)}, expected [{T}, K, 7]")
            if "actions" in want:
                chunks = f["action_chunks"][()].astype(np.float32)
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
