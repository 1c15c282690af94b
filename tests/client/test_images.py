"""Image encode / decode: JPEG approximate, PNG / raw exact, and every failure names its field."""

from __future__ import annotations

import numpy as np
import pytest

from atlasvla_client import images
from atlasvla_client._proto import policy_pb2
from atlasvla_client.errors import ContractError
from atlasvla_client.images import decode_image, encode_image, jpeg_size, png_size
from atlasvla_client.tensors import numpy_to_tensor

cv2 = pytest.importorskip("cv2")


def smooth_rgb(h: int = 48, w: int = 64) -> np.ndarray:
    """A smooth, asymmetric RGB test image (JPEG-friendly), distinct per channel."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 255 * x / (w - 1)
    g = 255 * y / (h - 1)
    b = 127 + 100 * np.sin(x / 9.0) * np.cos(y / 7.0)
    return np.stack([r, g, b], axis=-1).round().clip(0, 255).astype(np.uint8)


def noise_rgb(h: int = 24, w: int = 40) -> np.ndarray:
    return np.random.default_rng(1).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _decode_err(img: policy_pb2.Image, field: str, **kw) -> ContractError:
    with pytest.raises(ContractError) as ei:
        decode_image(img, field="wrist_rgb", **kw)
    assert ei.value.field == field, ei.value
    return ei.value


@pytest.mark.parametrize("quality", [75, 90, 100])
def test_jpeg_round_trip_approx_and_rgb_order(quality: int) -> None:
    rgb = smooth_rgb()
    img = encode_image(rgb, "jpeg", quality=quality)
    assert img.WhichOneof("data") == "jpeg"
    assert img.jpeg[:2] == b"\xff\xd8"
    out = decode_image(img, expected_hw=(48, 64))
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8
    err = np.abs(out.astype(int) - rgb.astype(int))
    assert err.mean() < 3.0
    # channel order preserved (a BGR swap would make R and B differ by ~100 on average)
    assert np.abs(out[..., 0].astype(int) - rgb[..., 0]).mean() < 3.0


def test_jpeg_quality_changes_size() -> None:
    rgb = noise_rgb(64, 64)
    assert len(encode_image(rgb, "jpeg", quality=30).jpeg) < len(encode_image(rgb, "jpeg", quality=95).jpeg)


def test_jpeg_pure_colour_channels() -> None:
    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[..., 0] = 255  # pure red
    out = decode_image(encode_image(rgb, "jpeg", quality=95))
    assert out[..., 0].min() > 240 and out[..., 2].max() < 15


@pytest.mark.parametrize("encoding", ["png", "raw"])
def test_lossless_round_trip_exact(encoding: str) -> None:
    rgb = noise_rgb()
    img = encode_image(rgb, encoding)
    assert img.WhichOneof("data") == encoding
    img2 = policy_pb2.Image.FromString(img.SerializeToString())
    np.testing.assert_array_equal(decode_image(img2, expected_hw=(24, 40)), rgb)


def test_pure_python_png_writer_exact(monkeypatch: pytest.MonkeyPatch) -> None:
    rgb = noise_rgb()
    monkeypatch.setattr(images, "_cv2", lambda: None)
    img = encode_image(rgb, "png")
    monkeypatch.undo()
    np.testing.assert_array_equal(decode_image(img), rgb)


def test_pillow_fallback_decode(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("PIL")
    rgb = noise_rgb()
    img = encode_image(rgb, "png")
    monkeypatch.setattr(images, "_cv2", lambda: None)
    np.testing.assert_array_equal(decode_image(img), rgb)
    jimg = encode_image(smooth_rgb(), "jpeg")  # Pillow encoder
    assert np.abs(decode_image(jimg).astype(int) - smooth_rgb()).mean() < 3.0


def test_header_parsers() -> None:
    rgb = smooth_rgb(30, 50)
    assert jpeg_size(encode_image(rgb, "jpeg").jpeg, "f") == (30, 50, 3)
    assert png_size(encode_image(rgb, "png").png, "f") == (30, 50, 8, 2)


# ---- encoder input errors ----------------------------------------------------------------


@pytest.mark.parametrize(
    "arr",
    [
        np.zeros((8, 8, 3), np.float32),
        np.zeros((8, 8), np.uint8),
        np.zeros((8, 8, 4), np.uint8),
        np.zeros((0, 8, 3), np.uint8),
    ],
)
def test_encode_rejects_non_rgb_uint8(arr: np.ndarray) -> None:
    with pytest.raises(ContractError) as ei:
        encode_image(arr, "png")
    assert ei.value.field == "wrist_rgb"


def test_encode_rejects_bad_options() -> None:
    with pytest.raises(ValueError):
        encode_image(smooth_rgb(), "webp")
    with pytest.raises(ValueError):
        encode_image(smooth_rgb(), "jpeg", quality=0)


# ---- decoder contract errors --------------------------------------------------------------


def test_no_data_set() -> None:
    e = _decode_err(policy_pb2.Image(), "wrist_rgb")
    assert "no image data" in e.message


def test_empty_bytes() -> None:
    e = _decode_err(policy_pb2.Image(jpeg=b""), "wrist_rgb.jpeg")  # the oneof member is set, to b""
    assert "empty" in e.message
    img = policy_pb2.Image()
    img.png = b""
    assert img.WhichOneof("data") == "png"
    _decode_err(img, "wrist_rgb.png")


def test_garbage_jpeg() -> None:
    e = _decode_err(policy_pb2.Image(jpeg=b"not a jpeg at all"), "wrist_rgb.jpeg")
    assert "JPEG" in e.message


def test_png_bytes_sent_as_jpeg() -> None:
    png = encode_image(smooth_rgb(), "png").png
    _decode_err(policy_pb2.Image(jpeg=png), "wrist_rgb.jpeg")


def test_truncated_jpeg() -> None:
    data = encode_image(smooth_rgb(), "jpeg").jpeg
    e = _decode_err(policy_pb2.Image(jpeg=data[: len(data) // 2]), "wrist_rgb.jpeg")
    assert "truncated" in e.message
    _decode_err(policy_pb2.Image(jpeg=data[:40]), "wrist_rgb.jpeg")


def test_corrupt_jpeg_huffman_table() -> None:
    # libjpeg only warns about corrupt entropy-coded data (it still yields an image of the header
    # size, which passes); corrupt tables are hard errors and must surface as ContractError.
    data = bytearray(encode_image(smooth_rgb(), "jpeg").jpeg)
    i = data.index(b"\xff\xc4")
    data[i + 4 : i + 40] = b"\xff" * 36
    e = _decode_err(policy_pb2.Image(jpeg=bytes(data)), "wrist_rgb.jpeg")
    assert "undecodable" in e.message


def test_corrupt_jpeg_segment_length() -> None:
    data = bytearray(encode_image(smooth_rgb(), "jpeg").jpeg)
    i = data.index(b"\xff\xdb")
    data[i + 2 : i + 4] = b"\x00\x05"
    e = _decode_err(policy_pb2.Image(jpeg=bytes(data)), "wrist_rgb.jpeg")
    assert "corrupt JPEG" in e.message


def test_corrupt_png_payload() -> None:
    data = bytearray(encode_image(noise_rgb(), "png").png)
    data[60:120] = b"\x00" * 60
    _decode_err(policy_pb2.Image(png=bytes(data)), "wrist_rgb.png")


def test_greyscale_jpeg_rejected() -> None:
    ok, buf = cv2.imencode(".jpg", np.full((16, 16), 128, np.uint8))
    e = _decode_err(policy_pb2.Image(jpeg=buf.tobytes()), "wrist_rgb.jpeg")
    assert "1 channel" in e.message


@pytest.mark.parametrize("shape", [(16, 16), (16, 16, 4)])
def test_wrong_channel_png_rejected(shape: tuple) -> None:
    ok, buf = cv2.imencode(".png", np.full(shape, 128, np.uint8))
    e = _decode_err(policy_pb2.Image(png=buf.tobytes()), "wrist_rgb.png")
    assert "expected 8-bit RGB" in e.message


def test_16bit_png_rejected() -> None:
    ok, buf = cv2.imencode(".png", np.full((8, 8, 3), 1000, np.uint16))
    e = _decode_err(policy_pb2.Image(png=buf.tobytes()), "wrist_rgb.png")
    assert "16-bit" in e.message


@pytest.mark.parametrize("encoding", ["jpeg", "png", "raw"])
def test_wrong_size_rejected(encoding: str) -> None:
    img = encode_image(smooth_rgb(48, 64), encoding)
    e = _decode_err(img, f"wrist_rgb.{encoding}", expected_hw=(64, 48))
    assert "expected 64x48" in e.message or "[64, 48, 3]" in e.message


def test_max_pixels_guard() -> None:
    img = encode_image(smooth_rgb(48, 64), "png")
    _decode_err(img, "wrist_rgb.png", max_pixels=48 * 64 - 1)
    decode_image(img, max_pixels=48 * 64)


def test_raw_wrong_dtype_and_channels() -> None:
    img = policy_pb2.Image()
    numpy_to_tensor(np.zeros((4, 4, 3), np.float32), out=img.raw)
    e = _decode_err(img, "wrist_rgb.raw")
    assert "DTYPE_FLOAT32" in e.message
    numpy_to_tensor(np.zeros((4, 4, 4), np.uint8), out=img.raw)
    _decode_err(img, "wrist_rgb.raw")
    numpy_to_tensor(np.zeros((4, 12), np.uint8), out=img.raw)
    _decode_err(img, "wrist_rgb.raw")


def test_allowed_encodings() -> None:
    img = encode_image(smooth_rgb(), "raw")
    e = _decode_err(img, "wrist_rgb.raw", allowed_encodings=("jpeg", "png"))
    assert "not accepted" in e.message


def test_field_prefix_is_configurable() -> None:
    with pytest.raises(ContractError) as ei:
        decode_image(policy_pb2.Image(jpeg=b"xx"), field="frames[3]")
    assert ei.value.field == "frames[3].jpeg"
