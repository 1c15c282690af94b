"""safetensors files read and written one tensor at a time, for weights the size of host memory.

The format (huggingface/safetensors): an 8-byte little-endian header length n, n bytes of JSON
{name: {"dtype": "BF16", "shape": [...], "data_offsets": [begin, end]}, "__metadata__": {...}} padded with
spaces, then the tensors' bytes, contiguous, offsets counted from the end of the header.

Why not `safetensors.safe_open`: it maps the file, and every page a `get_tensor` touches stays resident (it
counts in the process's RSS) until the file is closed, so loading a 5 GB shard into 18 GB of weights peaks at
23 GB. `read_tensors` reads each tensor with `readinto` straight into the memory of the tensor it returns (no
map, no second copy when the stored dtype is the wanted one), and `write_safetensors` writes each tensor's
bytes as they are, where `safetensors.torch.save_file` first copies a whole file's tensors to bytes.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

DTYPES: dict[str, torch.dtype] = {
    "BF16": torch.bfloat16,
    "F16": torch.float16,
    "F32": torch.float32,
    "F64": torch.float64,
    "I64": torch.int64,
    "I32": torch.int32,
    "I16": torch.int16,
    "I8": torch.int8,
    "U8": torch.uint8,
    "BOOL": torch.bool,
}
NAMES = {v: k for k, v in DTYPES.items()}
MAX_HEADER = 100_000_000  # bytes: the reference implementation's limit


class SafetensorsError(ValueError):
    """A file is not a readable safetensors file (says which and why)."""


@dataclass(frozen=True)
class Entry:
    name: str
    dtype: torch.dtype
    shape: tuple[int, ...]
    begin: int  # offset of the first byte in the file
    end: int

    @property
    def nbytes(self) -> int:
        return self.end - self.begin


@dataclass(frozen=True)
class Header:
    path: Path
    entries: dict[str, Entry]  # in file order
    metadata: dict[str, str]
    data_start: int
    size: int  # of the file, bytes


def read_header(path: str | Path) -> Header:
    """The tensors a file holds (names, dtypes, shapes, where), from its header alone."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            raw = f.read(8)
            if len(raw) != 8:
                raise SafetensorsError(f"{path}: shorter than a safetensors header")
            (n,) = struct.unpack("<Q", raw)
            if n > MAX_HEADER or 8 + n > size:
                raise SafetensorsError(f"{path}: header length {n} does not fit the file ({size} bytes)")
            header = json.loads(f.read(n))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SafetensorsError(f"{path}: unreadable safetensors header: {e}") from e
    if not isinstance(header, dict):
        raise SafetensorsError(f"{path}: the header is not a JSON object")
    start = 8 + n
    meta = header.pop("__metadata__", None) or {}
    entries: list[Entry] = []
    for name, v in header.items():
        try:
            dtype = DTYPES[v["dtype"]]
            shape = tuple(int(x) for x in v["shape"])
            begin, end = (int(x) for x in v["data_offsets"])
        except (KeyError, TypeError, ValueError) as err:
            raise SafetensorsError(f"{path}: tensor {name!r}: bad header entry {v!r} ({err})") from err
        want = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        if end - begin != want or begin < 0 or start + end > size:
            raise SafetensorsError(
                f"{path}: tensor {name!r} {v['dtype']}{list(shape)} has a bad byte range [{begin}, {end})"
            )
        entries.append(Entry(name, dtype, shape, start + begin, start + end))
    entries.sort(key=lambda x: x.begin)
    return Header(path, {x.name: x for x in entries}, {str(k): str(v) for k, v in meta.items()}, start, size)


def _read_into(f: Any, out: memoryview, path: Path, name: str) -> None:
    done = 0
    while done < len(out):
        n = f.readinto(out[done:])
        if not n:
            raise SafetensorsError(f"{path}: ends inside tensor {name!r}")
        done += n


def read_tensors(
    header: Header,
    wanted: Mapping[str, torch.dtype | None],
    device: torch.device | str = "cpu",
    hasher: Any = None,
) -> Iterator[tuple[str, torch.Tensor]]:
    """(name, tensor) for each tensor of `header` named in `wanted`, in file order, each converted to the dtype
    `wanted` gives it (None: as stored) and placed on `device`. Tensors not wanted are skipped unread, unless a
    `hasher` (hashlib object) is given: then every byte of the file is read and fed to it, in order."""
    device = torch.device(device)
    path = header.path
    with open(path, "rb", buffering=0) as f:
        head = f.read(header.data_start)  # the file's position is then where the data start
        if hasher is not None:
            hasher.update(head)
        pos = header.data_start
        for x in header.entries.values():
            if x.name not in wanted and hasher is None:
                continue
            if x.begin != pos:
                if hasher is not None:  # bytes between tensors (none in files this module writes)
                    f.seek(pos)
                    hasher.update(f.read(x.begin - pos))
                f.seek(x.begin)
            buf = torch.empty(x.nbytes, dtype=torch.uint8)
            if x.nbytes:
                _read_into(f, memoryview(buf.numpy()), path, x.name)  # type: ignore[arg-type]
            pos = x.end
            if hasher is not None:
                hasher.update(buf.numpy())
            if x.name not in wanted:
                continue
            t = buf.view(x.dtype).view(x.shape) if x.nbytes else torch.empty(x.shape, dtype=x.dtype)
            want = wanted[x.name]
            if want is not None and want != t.dtype:
                t = t.to(want)
            if t.device != device:
                t = t.to(device)
            yield x.name, t
        if hasher is not None and pos < header.size:
            f.seek(pos)
            hasher.update(f.read())


def write_safetensors(
    path: str | Path,
    tensors: Mapping[str, torch.Tensor] | Callable[[], Iterator[tuple[str, torch.Tensor]]],
    metadata: Mapping[str, str] | None = None,
    layout: Mapping[str, tuple[torch.dtype, tuple[int, ...]]] | None = None,
) -> int:
    """Write a safetensors file one tensor at a time (through `<path>.tmp`, then renamed); returns its size.
    `tensors`: a mapping name -> tensor (any device; each is brought to the CPU as it is written), or, with
    `layout` (name -> (dtype, shape), in file order), a function yielding the tensors in that order, so that
    a file can be written while its tensors are made (never all in memory)."""
    path = Path(path)
    if layout is None:
        if callable(tensors):
            raise ValueError("write_safetensors: a generator of tensors needs their layout")
        mapping = tensors
        layout = {k: (v.dtype, tuple(v.shape)) for k, v in mapping.items()}

        def items() -> Iterator[tuple[str, torch.Tensor]]:
            yield from mapping.items()

        source: Callable[[], Iterator[tuple[str, torch.Tensor]]] = items
    else:
        if not callable(tensors):
            mapping = tensors

            def items() -> Iterator[tuple[str, torch.Tensor]]:
                yield from ((k, mapping[k]) for k in layout)

            source = items
        else:
            source = tensors
    header: dict[str, Any] = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    offset = 0
    for name, (dtype, shape) in layout.items():
        n = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        header[name] = {"dtype": NAMES[dtype], "shape": list(shape), "data_offsets": [offset, offset + n]}
        offset += n
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        names = iter(layout.items())
        for name, t in source():
            expected = next(names, None)
            if expected is None or name != expected[0] or (t.dtype, tuple(t.shape)) != expected[1]:
                said = None if expected is None else expected[0]
                raise ValueError(f"write_safetensors: got {name!r} {t.dtype}{list(t.shape)}, the layout says {said!r}")
            data = t.detach().to("cpu").contiguous().reshape(-1)
            if data.numel():
                f.write(memoryview(data.view(torch.uint8).numpy()))  # type: ignore[arg-type]
        if next(names, None) is not None:
            raise ValueError(f"write_safetensors: fewer tensors than the layout's {len(layout)}")
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    return path.stat().st_size
