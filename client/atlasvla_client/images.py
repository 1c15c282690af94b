"""RGB frame encoding to / strict decoding from the ``Image`` proto.

Arrays are RGB ``uint8`` of shape ``[H, W, 3]``, row 0 at the top of the image. Encodings:
``"jpeg"`` (lossy, ``quality`` 1..100), ``"png"`` (lossless) and ``"raw"`` (a ``Tensor``).
OpenCV (``opencv-python-headless``, the ``jpeg`` extra) is used when installed (it works in BGR, so
channels are swapped here); Pillow is the fallback. PNG encoding also works with neither.

The server calls :func:`decode_image`; every failure raises ``ContractError`` naming the field
with the oneof member, e.g. ``"wrist_rgb.jpeg"``.
"""

from __future__ import annotations

import io
import struct
import zlib
from typing import Any, Optional, Sequence, Tuple

import numpy as np

from atlasvla_client._proto import policy_pb2
from atlasvla_client.errors import ContractError
from atlasvla_client.tensors import numpy_to_tensor, tensor_to_numpy

__all__ = [
    "ENCODINGS",
    "DEFAULT_MAX_PIXELS",
    "encode_image",
    "decode_image",
    "image_encoding",
    "jpeg_size",
    "png_size",
]

#: Encodings the ``Image`` oneof can carry.
ENCODINGS: Tuple[str, ...] = ("jpeg", "png", "raw")
#: Upper bound on decoded pixels when no ``expected_hw`` is given (guards against decompression bombs).
DEFAULT_MAX_PIXELS = 4096 * 4096

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
# Start-of-frame markers carrying the frame size (all except DHT C4, JPG C8, DAC CC).
_SOF_MARKERS = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:
        return None
    return cv2


def _pil() -> Any:
    try:
        from PIL import Image as PILImage
    except ImportError:
        return None
    return PILImage


def _check_rgb(rgb: Any, field: str) -> np.ndarray:
    arr = np.asarray(rgb)
    if arr.dtype != np.uint8:
        raise ContractError(field, f"expected a uint8 RGB array, got dtype {arr.dtype}")
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ContractError(field, f"expected shape [H, W, 3], got {list(arr.shape)}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ContractError(field, f"empty image, shape {list(arr.shape)}")
    return np.ascontiguousarray(arr)


def _png_encode_pure(rgb: np.ndarray, level: int = 1) -> bytes:
    """Minimal 8-bit RGB PNG writer (filter 0 on every row), for hosts without cv2 / Pillow."""
    h, w, _ = rgb.shape
    raw = np.zeros((h, 1 + w * 3), dtype=np.uint8)
    raw[:, 1:] = rgb.reshape(h, w * 3)

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return _PNG_MAGIC + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + chunk(b"IEND", b"")


def encode_image(
    rgb: Any,
    encoding: str = "jpeg",
    *,
    quality: int = 90,
    out: Optional[policy_pb2.Image] = None,
    field: str = "wrist_rgb",
) -> policy_pb2.Image:
    """Encode an RGB ``uint8 [H, W, 3]`` frame into an ``Image`` message.

    Args:
        rgb: the frame, RGB channel order.
        encoding: ``"jpeg"``, ``"png"`` or ``"raw"``.
        quality: JPEG quality 1..100 (ignored otherwise).
        out: optional message to fill in place (e.g. ``request.wrist_rgb``).
        field: name used in errors for a malformed input array.

    Raises:
        ContractError: the array is not uint8 [H, W, 3].
        ValueError: unknown encoding or quality out of range.
        RuntimeError: JPEG requested but neither OpenCV nor Pillow is installed, or the encoder failed.
    """
    arr = _check_rgb(rgb, field)
    msg = out if out is not None else policy_pb2.Image()
    if encoding == "raw":
        numpy_to_tensor(arr, out=msg.raw)
        return msg
    if encoding == "jpeg":
        q = int(quality)
        if not 1 <= q <= 100:
            raise ValueError(f"jpeg quality must be in 1..100, got {quality}")
        cv2 = _cv2()
        if cv2 is not None:
            ok, buf = cv2.imencode(".jpg", arr[:, :, ::-1], [int(cv2.IMWRITE_JPEG_QUALITY), q])
            if not ok:
                raise RuntimeError("cv2.imencode failed to encode JPEG")
            msg.jpeg = buf.tobytes()
            return msg
        pil = _pil()
        if pil is not None:
            bio = io.BytesIO()
            pil.fromarray(arr, mode="RGB").save(bio, format="JPEG", quality=q)
            msg.jpeg = bio.getvalue()
            return msg
        raise RuntimeError("JPEG encoding needs opencv-python-headless or pillow: pip install 'atlasvla-client[jpeg]'")
    if encoding == "png":
        cv2 = _cv2()
        if cv2 is not None:
            ok, buf = cv2.imencode(".png", arr[:, :, ::-1], [int(cv2.IMWRITE_PNG_COMPRESSION), 1])
            if not ok:
                raise RuntimeError("cv2.imencode failed to encode PNG")
            msg.png = buf.tobytes()
        else:
            msg.png = _png_encode_pure(arr)
        return msg
    raise ValueError(f"unknown image encoding {encoding!r} (expected one of {ENCODINGS})")


def image_encoding(img: policy_pb2.Image) -> Optional[str]:
    """The oneof member set in ``img`` (``"jpeg"``, ``"png"``, ``"raw"``) or ``None``."""
    return img.WhichOneof("data")


def png_size(data: bytes, field: str) -> Tuple[int, int, int, int]:
    """Parse the PNG IHDR: returns ``(height, width, bit_depth, color_type)``; ContractError if malformed."""
    if len(data) < 33 or data[:8] != _PNG_MAGIC or data[12:16] != b"IHDR":
        raise ContractError(field, "not a PNG stream (bad signature or missing IHDR)")
    w, h, depth, color = struct.unpack(">IIBB", data[16:26])
    return h, w, depth, color


def jpeg_size(data: bytes, field: str) -> Tuple[int, int, int]:
    """Parse the JPEG frame header: returns ``(height, width, components)``; ContractError if malformed."""
    if len(data) < 4 or data[:2] != _JPEG_SOI:
        raise ContractError(field, "not a JPEG stream (missing SOI marker)")
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ContractError(field, f"corrupt JPEG: expected a marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD7:  # standalone markers
            i += 2
            continue
        if marker in (0xD9, 0xDA):
            break  # EOI / start of scan before any frame header
        seg_len = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if seg_len < 2 or i + 2 + seg_len > n:
            raise ContractError(field, "corrupt JPEG: truncated segment")
        if marker in _SOF_MARKERS:
            if seg_len < 8:
                raise ContractError(field, "corrupt JPEG: short frame header")
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            comps = data[i + 9]
            return h, w, comps
        i += 2 + seg_len
    raise ContractError(field, "corrupt JPEG: no frame header (SOF) found")


def _check_hw(h: int, w: int, expected_hw: Optional[Sequence[int]], max_pixels: int, field: str) -> None:
    if h <= 0 or w <= 0:
        raise ContractError(field, f"image has zero size ({h}x{w})")
    if expected_hw is not None:
        eh, ew = int(expected_hw[0]), int(expected_hw[1])
        if (h, w) != (eh, ew):
            raise ContractError(field, f"image is {h}x{w} (HxW), expected {eh}x{ew} from the episode intrinsics")
    elif h * w > max_pixels:
        raise ContractError(field, f"image of {h}x{w} exceeds {max_pixels} pixels")


def _decode_compressed(data: bytes, kind: str, field: str) -> np.ndarray:
    cv2 = _cv2()
    if cv2 is not None:
        buf = np.frombuffer(data, dtype=np.uint8)
        try:
            dec = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        except cv2.error as exc:
            raise ContractError(field, f"undecodable {kind}: {exc}") from exc
        if dec is None:
            raise ContractError(field, f"undecodable {kind} bytes")
        if dec.ndim == 3 and dec.shape[2] == 3 and dec.dtype == np.uint8:
            dec = cv2.cvtColor(dec, cv2.COLOR_BGR2RGB)  # a new C-contiguous array, no further copy
        elif dec.ndim == 3 and dec.shape[2] == 3:
            dec = dec[:, :, ::-1]  # BGR -> RGB
        return dec
    pil = _pil()
    if pil is None:
        raise RuntimeError("image decoding needs opencv-python-headless or pillow")
    try:
        with pil.open(io.BytesIO(data)) as im:
            im.load()
            mode = im.mode
            dec = np.asarray(im)
    except Exception as exc:  # Pillow raises many types (OSError, SyntaxError, ValueError...)
        raise ContractError(field, f"undecodable {kind}: {exc}") from exc
    if mode not in ("RGB",):
        raise ContractError(field, f"{kind} has mode {mode}, expected 8-bit RGB")
    return dec


def decode_image(
    img: policy_pb2.Image,
    *,
    field: str = "wrist_rgb",
    expected_hw: Optional[Sequence[int]] = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    allowed_encodings: Optional[Sequence[str]] = None,
) -> np.ndarray:
    """Decode an ``Image`` message into RGB ``uint8 [H, W, 3]`` with strict checks.

    The header size is checked before the pixels are decoded (cheap rejection of wrong-size or
    oversized frames). JPEG must start with SOI and end with EOI (truncation is detected), and have
    3 components; PNG must be 8-bit RGB (colour type 2; no alpha, grey or palette); raw must be a
    ``DTYPE_UINT8 [H, W, 3]`` tensor.

    Args:
        img: the message.
        field: base field path for errors; the oneof member is appended, e.g. ``"wrist_rgb.jpeg"``.
        expected_hw: ``(height, width)`` in pixels the frame must have (the episode intrinsics).
        max_pixels: bound on ``H * W`` when ``expected_hw`` is ``None``.
        allowed_encodings: accepted oneof members; ``None`` = all of :data:`ENCODINGS`.

    Returns:
        A C-contiguous (possibly read-only for raw) RGB array.

    Raises:
        ContractError: naming ``field.<encoding>`` (or ``field`` when nothing is set).
    """
    if not isinstance(img, policy_pb2.Image):
        raise ContractError(field, f"expected an Image message, got {type(img).__name__}")
    kind = img.WhichOneof("data")
    if kind is None:
        raise ContractError(field, "no image data set (one of jpeg, png, raw is required)")
    sub = f"{field}.{kind}"
    if allowed_encodings is not None and kind not in allowed_encodings:
        raise ContractError(sub, f"encoding {kind!r} not accepted (server accepts {list(allowed_encodings)})")
    if kind == "raw":
        hw: Sequence[Optional[int]] = (
            (None, None) if expected_hw is None else (int(expected_hw[0]), int(expected_hw[1]))
        )
        limit = None if expected_hw is not None else max_pixels * 3
        arr = tensor_to_numpy(
            img.raw, field=sub, allowed_dtypes=("DTYPE_UINT8",), ndim=3, shape=(hw[0], hw[1], 3), max_elements=limit
        )
        _check_hw(arr.shape[0], arr.shape[1], expected_hw, max_pixels, sub)
        return arr
    data = img.jpeg if kind == "jpeg" else img.png
    if not data:
        raise ContractError(sub, "empty bytes")
    if kind == "jpeg":
        h, w, comps = jpeg_size(data, sub)
        if comps != 3:
            raise ContractError(sub, f"JPEG has {comps} channel(s), expected 3 (RGB)")
        if not data.rstrip(b"\x00").endswith(_JPEG_EOI):
            raise ContractError(sub, "truncated JPEG (missing EOI marker)")
    else:
        h, w, depth, color = png_size(data, sub)
        if depth != 8 or color != 2:
            names = {0: "grey", 2: "RGB", 3: "palette", 4: "grey+alpha", 6: "RGBA"}
            raise ContractError(
                sub, f"PNG is {depth}-bit {names.get(color, f'colour type {color}')}, expected 8-bit RGB (3 channels)"
            )
    _check_hw(h, w, expected_hw, max_pixels, sub)
    dec = _decode_compressed(data, kind.upper(), sub)
    if dec.dtype != np.uint8:
        raise ContractError(sub, f"decoded to dtype {dec.dtype}, expected 8-bit")
    if dec.ndim != 3 or dec.shape[2] != 3:
        ch = 1 if dec.ndim == 2 else dec.shape[2]
        raise ContractError(sub, f"decoded to {ch} channel(s), expected 3 (RGB)")
    if dec.shape[:2] != (h, w):
        raise ContractError(sub, f"decoded size {dec.shape[0]}x{dec.shape[1]} differs from its header {h}x{w}")
    return np.ascontiguousarray(dec)
