"""Episode snapshots: live episodes written to ``--state-dir`` and resumed by the next server started on it.

One episode is two files in the state directory:

- ``<episode_id>.<sha16>.safetensors``: every tensor of its ``PolicyState`` (named by dataclass field path,
  ``state.memory.world.key`` ...), the array fields of its ``EpisodeSpec`` (``spec.hand_to_camera``), its step
  latencies (``episode.latencies_ms``) and the serialized last ``StepResponse`` (``episode.last_response``,
  uint8 protobuf bytes, so a retry of the last step is still answered after a restart);
- ``<episode_id>.json``: the manifest: format name and version, the model's checkpoint id, episode id, owner,
  robot id, the spec's other fields, the next step index, the tensors file's name, size and sha256, and the
  sha256 of the manifest itself.

Each file is written to a temporary name, fsynced and renamed into place, tensors first: a crash at any moment
leaves the previous complete snapshot or the new one. Nothing here uses pickle: safetensors and JSON only.

A snapshot that cannot be trusted (unparseable, truncated, checksum mismatch, another format version, another
checkpoint, tensors that do not match the model's state) is refused with one log line and moved to
``<state-dir>/rejected/``; it is never partly loaded.

``SnapshotStore`` does the writing on one background thread (writes of one episode stay in order, a newer
pending write replaces an older one) so the event loop only captures references to the episode's tensors.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import hashlib
import json
import logging
import os
import re
import threading
import time
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
from google.protobuf.message import DecodeError
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from atlasvla.model.policy import EpisodeSpec, PolicyState
from atlasvla_client._proto import policy_pb2

from .episode_store import LiveEpisode

__all__ = [
    "SNAPSHOT_FORMAT",
    "SNAPSHOT_FORMAT_VERSION",
    "EpisodeSnapshot",
    "LoadedSnapshot",
    "SnapshotRejected",
    "SnapshotStore",
    "capture",
    "flatten_tensors",
    "manifest_checksum",
    "read_snapshot",
    "rebuild_state",
    "write_snapshot",
]

log = logging.getLogger("atlasvla.server.snapshots")

SNAPSHOT_FORMAT = "atlasvla-episode-snapshot"
SNAPSHOT_FORMAT_VERSION = 1
REJECTED_DIR = "rejected"

_ID_RE = re.compile(r"^ep_[A-Za-z0-9_-]{1,64}$")
_TENSORS_RE = re.compile(r"^(ep_[A-Za-z0-9_-]{1,64})\.[0-9a-f]{16}\.safetensors$")
_STATE = "state."
_SPEC = "spec."
_LATENCIES = "episode.latencies_ms"
_LAST_RESPONSE = "episode.last_response"


class SnapshotRejected(ValueError):
    """A snapshot that is not loaded; the message says why."""


# -- tensors of a dataclass tree ---------------------------------------------------------------------
def flatten_tensors(obj: Any, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor of a (nested) dataclass, keyed by its dotted field path; fails on any other field type."""
    out: dict[str, torch.Tensor] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = prefix + f.name
        if isinstance(value, torch.Tensor):
            out[name] = value
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            out.update(flatten_tensors(value, name + "."))
        else:
            raise TypeError(f"{name}: cannot snapshot a {type(value).__name__} (tensors and dataclasses only)")
    return out


def rebuild_state(template: PolicyState, tensors: dict[str, torch.Tensor]) -> PolicyState:
    """``template`` (a fresh state of the same spec) with every tensor replaced by the snapshot's.

    The snapshot must hold exactly the template's tensor names, each with its dtype and shape, so a state
    written by a model with other fields or sizes is refused instead of silently losing or inventing state.
    """
    expected = flatten_tensors(template)
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise SnapshotRejected(f"state tensors do not match this model: missing {missing[:4]}, unexpected {extra[:4]}")
    for name, ref in expected.items():
        got = tensors[name]
        if got.dtype != ref.dtype or tuple(got.shape) != tuple(ref.shape):
            raise SnapshotRejected(
                f"state tensor {name} is {got.dtype} {tuple(got.shape)}, this model has {ref.dtype} {tuple(ref.shape)}"
            )

    def build(obj: Any, prefix: str) -> Any:
        values: dict[str, Any] = {}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            name = prefix + f.name
            if isinstance(value, torch.Tensor):
                values[f.name] = tensors[name].to(value.device)
            else:
                values[f.name] = build(value, name + ".")
        return dataclasses.replace(obj, **values)

    rebuilt: PolicyState = build(template, "")
    return rebuilt


# -- capture (event loop) -----------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeSnapshot:
    """What a snapshot holds, taken from a live episode on the event loop (tensors by reference: the
    policy returns new state tensors on every step and never changes them in place)."""

    episode_id: str
    owner: str
    robot_id: str
    spec: EpisodeSpec
    state: PolicyState
    next_step: int
    last_response: bytes  # serialized StepResponse of step next_step - 1; b"" before the first step
    latencies_ms: bytes  # float64 array of the step latencies so far
    world_tokens: int
    age_s: float  # seconds since the episode started


def capture(ep: LiveEpisode, now: float) -> EpisodeSnapshot:
    """The snapshot of ``ep`` as it stands (after its last committed step)."""
    return EpisodeSnapshot(
        episode_id=ep.episode_id,
        owner=ep.owner,
        robot_id=ep.robot_id,
        spec=ep.spec,
        state=ep.state,
        next_step=ep.next_step,
        last_response=b"" if ep.last_response is None else ep.last_response.SerializeToString(),
        latencies_ms=ep.latencies_ms.tobytes(),
        world_tokens=ep.world_tokens,
        age_s=max(0.0, now - ep.created),
    )


# -- files ------------------------------------------------------------------------------------------
def manifest_checksum(manifest: dict[str, Any]) -> str:
    """sha256 of the manifest's canonical JSON without its own ``manifest_sha256`` entry."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def _write_atomic(path: Path, data: bytes) -> None:
    """``data`` to ``path`` through a temporary name: write, fsync, rename (owner-only permissions)."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _spec_fields(spec: EpisodeSpec) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The spec's scalar fields (JSON) and array fields (tensors, exact)."""
    scalars: dict[str, Any] = {}
    arrays: dict[str, torch.Tensor] = {}
    for f in dataclasses.fields(spec):
        value = getattr(spec, f.name)
        if isinstance(value, np.ndarray):
            arrays[_SPEC + f.name] = torch.from_numpy(np.ascontiguousarray(value).copy())
        elif isinstance(value, (str, int, float, bool)):
            scalars[f.name] = value
        else:
            raise TypeError(f"spec.{f.name}: cannot snapshot a {type(value).__name__}")
    return scalars, arrays


def write_snapshot(directory: Path, snap: EpisodeSnapshot, checkpoint_id: str) -> int:
    """Write ``snap`` into ``directory`` (tensors, then the manifest, each atomically); returns bytes written."""
    tensors = {_STATE + k: v.detach().cpu().contiguous() for k, v in flatten_tensors(snap.state).items()}
    scalars, arrays = _spec_fields(snap.spec)
    tensors.update(arrays)
    tensors[_LATENCIES] = torch.from_numpy(np.frombuffer(snap.latencies_ms, dtype=np.float64).copy())
    tensors[_LAST_RESPONSE] = torch.from_numpy(np.frombuffer(snap.last_response, dtype=np.uint8).copy())
    data = save_tensors(tensors, metadata={"format": SNAPSHOT_FORMAT, "episode_id": snap.episode_id})
    digest = hashlib.sha256(data).hexdigest()
    tensors_name = f"{snap.episode_id}.{digest[:16]}.safetensors"
    _write_atomic(directory / tensors_name, data)
    manifest: dict[str, Any] = {
        "format": SNAPSHOT_FORMAT,
        "format_version": SNAPSHOT_FORMAT_VERSION,
        "checkpoint_id": checkpoint_id,
        "episode_id": snap.episode_id,
        "owner": snap.owner,
        "robot_id": snap.robot_id,
        "spec": scalars,
        "next_step": snap.next_step,
        "world_tokens": snap.world_tokens,
        "age_s": snap.age_s,
        "written_unix_s": time.time(),
        "tensors": {"file": tensors_name, "bytes": len(data), "sha256": digest},
    }
    manifest["manifest_sha256"] = manifest_checksum(manifest)
    text = json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False).encode("ascii")
    _write_atomic(directory / f"{snap.episode_id}.json", text)
    _fsync_dir(directory)
    for old in directory.glob(f"{snap.episode_id}.*.safetensors"):
        if old.name != tensors_name:
            old.unlink(missing_ok=True)
    return len(data) + len(text)


def delete_snapshot(directory: Path, episode_id: str) -> None:
    """Remove an episode's manifest (first: without it the tensors are never loaded) and tensors."""
    (directory / f"{episode_id}.json").unlink(missing_ok=True)
    for f in directory.glob(f"{episode_id}.*.safetensors"):
        f.unlink(missing_ok=True)


@dataclass(frozen=True)
class LoadedSnapshot:
    """A checked snapshot read back from disk; ``state_tensors`` still need :func:`rebuild_state`."""

    manifest_path: Path
    tensors_path: Path
    episode_id: str
    owner: str
    robot_id: str
    spec: EpisodeSpec
    next_step: int
    world_tokens: int
    age_s: float
    state_tensors: dict[str, torch.Tensor]
    latencies_ms: array
    last_response: Optional[policy_pb2.StepResponse]


def _field(manifest: dict[str, Any], name: str, kind: type | tuple[type, ...]) -> Any:
    """``manifest[name]``, which must be a ``kind`` (a JSON ``true`` is not taken for a number)."""
    value = manifest.get(name)
    if isinstance(value, bool) or not isinstance(value, kind):
        raise SnapshotRejected(f"manifest field {name!r} is missing or of the wrong type")
    return value


def _rebuild_spec(scalars: Any, arrays: dict[str, torch.Tensor]) -> EpisodeSpec:
    if not isinstance(scalars, dict):
        raise SnapshotRejected("manifest field 'spec' is not an object")
    values: dict[str, Any] = dict(scalars)
    names = {f.name for f in dataclasses.fields(EpisodeSpec)}
    for key, tensor in arrays.items():
        values[key[len(_SPEC) :]] = tensor.numpy().copy()
    unknown = sorted(set(values) - names)
    if unknown:
        raise SnapshotRejected(f"spec fields unknown to this server: {unknown}")
    try:
        return EpisodeSpec(**values)
    except TypeError as exc:
        raise SnapshotRejected(f"spec does not match this server: {exc}") from None


def read_snapshot(manifest_path: Path, checkpoint_id: str) -> LoadedSnapshot:
    """Read and check one snapshot; ``SnapshotRejected`` says why it cannot be used."""
    try:
        raw = manifest_path.read_bytes()
    except OSError as exc:
        raise SnapshotRejected(f"manifest unreadable: {exc.strerror or exc}") from None
    try:
        manifest = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SnapshotRejected(f"manifest is not valid JSON ({exc.__class__.__name__}: corrupt or truncated)") from None
    if not isinstance(manifest, dict) or manifest.get("format") != SNAPSHOT_FORMAT:
        raise SnapshotRejected(f"not an {SNAPSHOT_FORMAT} manifest")
    version = manifest.get("format_version")
    if version != SNAPSHOT_FORMAT_VERSION:
        raise SnapshotRejected(f"format version {version!r}; this server reads version {SNAPSHOT_FORMAT_VERSION}")
    if manifest.get("manifest_sha256") != manifest_checksum(manifest):
        raise SnapshotRejected("manifest checksum mismatch (corrupt)")
    written_by = manifest.get("checkpoint_id")
    if written_by != checkpoint_id:
        raise SnapshotRejected(f"written by checkpoint {written_by!r}; this server serves {checkpoint_id!r}")
    episode_id = _field(manifest, "episode_id", str)
    if not _ID_RE.match(episode_id) or manifest_path.name != f"{episode_id}.json":
        raise SnapshotRejected(f"episode id {episode_id!r} does not match the file name {manifest_path.name}")
    info = _field(manifest, "tensors", dict)
    name, size, digest = info.get("file"), info.get("bytes"), info.get("sha256")
    match = _TENSORS_RE.match(name) if isinstance(name, str) else None
    if match is None or match.group(1) != episode_id or not isinstance(size, int) or not isinstance(digest, str):
        raise SnapshotRejected("manifest names no valid tensors file")
    tensors_path = manifest_path.with_name(name)
    try:
        data = tensors_path.read_bytes()
    except OSError as exc:
        raise SnapshotRejected(f"tensors file {name} unreadable: {exc.strerror or exc}") from None
    if len(data) != size:
        raise SnapshotRejected(f"tensors file {name} truncated or padded: {len(data)} bytes, manifest says {size}")
    if hashlib.sha256(data).hexdigest() != digest:
        raise SnapshotRejected(f"tensors file {name} checksum mismatch (corrupt)")
    try:
        tensors = load_tensors(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise SnapshotRejected(f"tensors file {name} unreadable as safetensors: {exc}") from None
    arrays = {k: v for k, v in tensors.items() if k.startswith(_SPEC)}
    spec = _rebuild_spec(manifest.get("spec"), arrays)
    next_step = _field(manifest, "next_step", int)
    if next_step < 0:
        raise SnapshotRejected(f"next_step {next_step} is negative")
    latencies = tensors.get(_LATENCIES)
    blob = tensors.get(_LAST_RESPONSE)
    if latencies is None or latencies.dtype != torch.float64 or blob is None or blob.dtype != torch.uint8:
        raise SnapshotRejected("episode tensors missing")
    last: Optional[policy_pb2.StepResponse] = None
    if blob.numel():
        last = policy_pb2.StepResponse()
        try:
            last.ParseFromString(blob.numpy().tobytes())
        except DecodeError as exc:
            raise SnapshotRejected(f"last response does not parse: {exc}") from None
    if (last is None) != (next_step == 0) or (last is not None and last.step_index != next_step - 1):
        raise SnapshotRejected(f"last response does not belong to step_index {next_step - 1}")
    known = {_LATENCIES, _LAST_RESPONSE}
    stray = sorted(k for k in tensors if k not in known and not k.startswith((_STATE, _SPEC)))
    if stray:
        raise SnapshotRejected(f"unexpected tensors {stray[:4]}")
    return LoadedSnapshot(
        manifest_path=manifest_path,
        tensors_path=tensors_path,
        episode_id=episode_id,
        owner=_field(manifest, "owner", str),
        robot_id=_field(manifest, "robot_id", str),
        spec=spec,
        next_step=next_step,
        world_tokens=_field(manifest, "world_tokens", int),
        age_s=float(_field(manifest, "age_s", (int, float))),
        state_tensors={k[len(_STATE) :]: v for k, v in tensors.items() if k.startswith(_STATE)},
        latencies_ms=array("d", latencies.numpy().tobytes()),
        last_response=last,
    )


# -- the store ----------------------------------------------------------------------------------------
class SnapshotStore:
    """Snapshots of the live episodes in ``directory``, written on one background thread.

    ``save(ep)`` and ``delete(episode_id)`` are called on the event loop and return at once; ``flush()``
    waits until everything submitted is on disk. ``load_all()`` reads every snapshot in the directory
    (refusing the bad ones) for a server that starts.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        checkpoint_id: str,
        *,
        clock: Callable[[], float] = time.monotonic,
        on_written: Optional[Callable[[int, float], None]] = None,
        on_failed: Optional[Callable[[], None]] = None,
    ) -> None:
        self.directory = Path(directory)
        self.checkpoint_id = checkpoint_id
        self.clock = clock
        self.on_written = on_written  # (bytes, seconds), called on the writer thread
        self.on_failed = on_failed
        self.directory.mkdir(parents=True, exist_ok=True)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="atlasvla-snapshot")
        self._lock = threading.Lock()
        self._pending: dict[str, EpisodeSnapshot] = {}

    # -- writing ----------------------------------------------------------------------------------
    def save(self, ep: LiveEpisode) -> None:
        """Queue a snapshot of ``ep`` as it stands now (a newer one replaces a queued older one)."""
        snap = capture(ep, self.clock())
        with self._lock:
            queued = snap.episode_id in self._pending
            self._pending[snap.episode_id] = snap
        if not queued:
            self._pool.submit(self._write_pending, snap.episode_id)

    def delete(self, episode_id: str) -> None:
        """Queue the removal of an episode's snapshot (after any write of it already running)."""
        with self._lock:
            self._pending.pop(episode_id, None)
        self._pool.submit(self._delete, episode_id)

    def _write_pending(self, episode_id: str) -> None:
        with self._lock:
            snap = self._pending.pop(episode_id, None)
        if snap is None:  # deleted meanwhile
            return
        t0 = time.perf_counter()
        try:
            size = write_snapshot(self.directory, snap, self.checkpoint_id)
        except Exception:
            log.exception("snapshot of episode %s (step %d) could not be written", episode_id, snap.next_step)
            if self.on_failed is not None:
                self.on_failed()
            return
        if self.on_written is not None:
            self.on_written(size, time.perf_counter() - t0)

    def _delete(self, episode_id: str) -> None:
        try:
            delete_snapshot(self.directory, episode_id)
        except OSError:
            log.exception("snapshot of episode %s could not be deleted", episode_id)

    async def flush(self) -> None:
        """Wait until every queued write and delete is done."""
        await asyncio.wrap_future(self._pool.submit(lambda: None))

    async def close(self) -> None:
        await self.flush()
        await asyncio.get_running_loop().run_in_executor(None, self._pool.shutdown)

    # -- reading ----------------------------------------------------------------------------------
    def manifests(self) -> list[Path]:
        return sorted(p for p in self.directory.glob("ep_*.json") if p.is_file())

    def reject(self, manifest_path: Path, reason: str) -> None:
        """Log why a snapshot is refused (one line) and move its files into ``rejected/``."""
        episode_id = manifest_path.stem
        where = self.directory / REJECTED_DIR
        moved = [manifest_path, *self.directory.glob(f"{episode_id}.*.safetensors")]
        try:
            where.mkdir(exist_ok=True)
            for f in moved:
                if f.exists():
                    os.replace(f, where / f.name)
            note = f"moved to {where}"
        except OSError as exc:
            note = f"could not be moved to {where}: {exc.strerror or exc}"
        log.warning("snapshot %s refused: %s; %s", manifest_path.name, reason, note)

    def remove_strays(self) -> None:
        """Delete temporary files and tensors files that no manifest names (a write cut short)."""
        named: set[str] = set()
        for m in self.manifests():
            try:
                info = json.loads(m.read_text(encoding="utf-8")).get("tensors", {})
                named.add(str(info.get("file")))
            except (OSError, ValueError, AttributeError):
                continue
        for f in self.directory.glob("ep_*"):
            if f.is_file() and (f.name.endswith(".tmp") or (_TENSORS_RE.match(f.name) and f.name not in named)):
                f.unlink(missing_ok=True)
