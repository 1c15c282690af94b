"""Tensor / Matrix4x4 codecs and the strict contract validators (used by the server)."""

from __future__ import annotations

import numpy as np
import pytest

from atlasvla_client._proto import policy_pb2
from atlasvla_client.errors import ContractError
from atlasvla_client.tensors import (
    check_rigid,
    dtype_to_numpy,
    matrix_to_proto,
    numpy_to_dtype,
    numpy_to_tensor,
    proto_to_matrix,
    tensor_to_numpy,
)

ALL_DTYPES = [
    (np.uint8, policy_pb2.DTYPE_UINT8),
    (np.uint16, policy_pb2.DTYPE_UINT16),
    (np.int32, policy_pb2.DTYPE_INT32),
    (np.int64, policy_pb2.DTYPE_INT64),
    (np.float32, policy_pb2.DTYPE_FLOAT32),
    (np.float64, policy_pb2.DTYPE_FLOAT64),
]


def _sample(dtype: type, shape: tuple) -> np.ndarray:
    rng = np.random.default_rng(0)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)
    return rng.standard_normal(shape).astype(dtype)


@pytest.mark.parametrize("dtype,code", ALL_DTYPES)
@pytest.mark.parametrize("shape", [(), (0,), (5,), (3, 4), (2, 3, 4), (2, 0, 3)])
def test_round_trip_every_dtype(dtype: type, code: int, shape: tuple) -> None:
    a = _sample(dtype, shape)
    t = numpy_to_tensor(a)
    assert t.dtype == code
    assert list(t.shape) == list(shape)
    assert len(t.data) == a.size * a.itemsize
    # survives serialisation
    t2 = policy_pb2.Tensor.FromString(t.SerializeToString())
    b = tensor_to_numpy(t2, field="x")
    assert b.dtype == np.dtype(dtype)
    assert b.shape == shape
    np.testing.assert_array_equal(a, b)


def test_wire_bytes_are_little_endian_c_order() -> None:
    a = np.array([[1, 2], [3, 256]], dtype=np.uint16)
    t = numpy_to_tensor(a)
    assert t.data == b"\x01\x00\x02\x00\x03\x00\x00\x01"
    # a Fortran-ordered or big-endian input produces the same bytes
    assert numpy_to_tensor(np.asfortranarray(a)).data == t.data
    assert numpy_to_tensor(a.astype(">u2")).data == t.data
    # a non-contiguous view too
    big = np.arange(16, dtype=np.float32).reshape(4, 4)
    view = big[::2, 1::2]
    np.testing.assert_array_equal(tensor_to_numpy(numpy_to_tensor(view), field="v"), view)


def test_decoded_array_is_read_only_unless_copy() -> None:
    t = numpy_to_tensor(np.zeros(3, np.float32))
    assert not tensor_to_numpy(t, field="x").flags.writeable
    c = tensor_to_numpy(t, field="x", copy=True)
    c[0] = 1.0  # writable
    assert c[0] == 1.0


def test_cast_and_fill_in_place() -> None:
    req = policy_pb2.StepRequest()
    numpy_to_tensor(np.ones((2, 2)), dtype="float32", out=req.depth)
    assert req.depth.dtype == policy_pb2.DTYPE_FLOAT32
    assert len(req.depth.data) == 16


@pytest.mark.parametrize("bad", [np.bool_, np.int8, np.float16, np.complex64, np.uint32])
def test_unsupported_numpy_dtype_rejected(bad: type) -> None:
    with pytest.raises(ValueError):
        numpy_to_tensor(np.zeros(2, dtype=bad))


def test_dtype_mapping_helpers() -> None:
    assert numpy_to_dtype("float32") == policy_pb2.DTYPE_FLOAT32
    assert numpy_to_dtype("DTYPE_INT64") == policy_pb2.DTYPE_INT64
    assert numpy_to_dtype(policy_pb2.DTYPE_UINT8) == policy_pb2.DTYPE_UINT8
    assert dtype_to_numpy(policy_pb2.DTYPE_UINT16) == np.dtype(np.uint16)
    with pytest.raises(ValueError):
        numpy_to_dtype(policy_pb2.DTYPE_UNSPECIFIED)
    with pytest.raises(ValueError):
        numpy_to_dtype("DTYPE_BOGUS")


def _err(t: policy_pb2.Tensor, field: str = "depth", **kw) -> ContractError:
    with pytest.raises(ContractError) as ei:
        tensor_to_numpy(t, field=field, **kw)
    assert ei.value.field == field
    assert str(ei.value).startswith(field + ": ")
    return ei.value


def test_unspecified_dtype() -> None:
    e = _err(policy_pb2.Tensor(shape=[2], data=b"\0\0"))
    assert "UNSPECIFIED" in e.message


def test_unknown_enum_value() -> None:
    t = policy_pb2.Tensor(shape=[1], data=b"\0")
    t.dtype = 99  # open enum in proto3: unknown values survive parsing
    e = _err(policy_pb2.Tensor.FromString(t.SerializeToString()))
    assert "99" in e.message


def test_dtype_not_allowed() -> None:
    t = numpy_to_tensor(np.zeros((2, 2), np.float64))
    e = _err(t, allowed_dtypes=(np.float32, "DTYPE_UINT16"))
    assert "DTYPE_FLOAT64" in e.message and "DTYPE_FLOAT32" in e.message
    tensor_to_numpy(t, field="depth", allowed_dtypes="float64")  # single dtype-like accepted


def test_negative_dim() -> None:
    t = policy_pb2.Tensor(dtype=policy_pb2.DTYPE_UINT8, shape=[-1, 2], data=b"")
    assert "negative" in _err(t).message


def test_byte_length_mismatch() -> None:
    t = numpy_to_tensor(np.zeros((2, 3), np.float32))
    t.data = t.data[:-1]
    e = _err(t)
    assert "23 bytes" in e.message and "expected 24" in e.message
    t.data = t.data + b"\0\0"
    _err(t)


def test_ndim_and_shape_expectations() -> None:
    t = numpy_to_tensor(np.zeros((4, 5), np.float32))
    assert "2" in _err(t, ndim=3).message
    _err(t, ndim=(1, 3))
    tensor_to_numpy(t, field="depth", ndim=(2, 3))
    e = _err(t, shape=(4, 6))
    assert "[4, 6]" in e.message and "[4, 5]" in e.message
    _err(t, shape=(None, 5, 1))
    assert "[*, 6]" in _err(t, shape=(None, 6)).message
    assert tensor_to_numpy(t, field="depth", shape=(None, 5)).shape == (4, 5)


def test_max_elements() -> None:
    t = numpy_to_tensor(np.zeros(10, np.uint8))
    assert "exceed" in _err(t, max_elements=9).message
    tensor_to_numpy(t, field="depth", max_elements=10)


def test_huge_declared_shape_rejected_without_allocation() -> None:
    t = policy_pb2.Tensor(dtype=policy_pb2.DTYPE_FLOAT64, shape=[2**40, 2**40], data=b"")
    _err(t)  # byte length mismatch, no overflow, no allocation
    _err(t, max_elements=1000)


def test_finite_check() -> None:
    t = numpy_to_tensor(np.array([1.0, np.nan], np.float32))
    assert "NaN" in _err(t, finite=True).message
    tensor_to_numpy(t, field="depth")  # not requested -> allowed


def test_not_a_tensor() -> None:
    with pytest.raises(ContractError) as ei:
        tensor_to_numpy(policy_pb2.Matrix4x4(), field="centers")  # type: ignore[arg-type]
    assert ei.value.field == "centers"


# ---- matrices --------------------------------------------------------------------------------


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _pose(R: np.ndarray, t=(0.1, -0.2, 0.3)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_matrix_round_trip_row_major() -> None:
    T = np.arange(16, dtype=np.float64).reshape(4, 4)
    m = matrix_to_proto(T)
    assert list(m.values) == list(range(16))  # m[row*4+col]
    np.testing.assert_array_equal(proto_to_matrix(m, field="ee_pose"), T)


def test_matrix_to_proto_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        matrix_to_proto(np.eye(3))
    bad = np.eye(4)
    bad[0, 3] = np.inf
    with pytest.raises(ValueError):
        matrix_to_proto(bad)


@pytest.mark.parametrize("n", [0, 15, 17, 9])
def test_proto_to_matrix_wrong_count(n: int) -> None:
    with pytest.raises(ContractError) as ei:
        proto_to_matrix(policy_pb2.Matrix4x4(values=[0.0] * n), field="hand_to_camera")
    assert ei.value.field == "hand_to_camera" and str(n) in ei.value.message


def test_proto_to_matrix_non_finite() -> None:
    vals = list(np.eye(4).reshape(16))
    vals[5] = float("nan")
    with pytest.raises(ContractError) as ei:
        proto_to_matrix(policy_pb2.Matrix4x4(values=vals), field="proprio.ee_pose")
    assert ei.value.field == "proprio.ee_pose"


def test_proto_to_matrix_rigid_flag() -> None:
    m = matrix_to_proto(np.diag([2.0, 1.0, 1.0, 1.0]))
    proto_to_matrix(m, field="p")  # not checked by default
    with pytest.raises(ContractError):
        proto_to_matrix(m, field="p", rigid=True)


@pytest.mark.parametrize("seed", range(10))
def test_rigid_accepts_random_rotations(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = _rotation(rng.standard_normal(3), rng.uniform(-np.pi, np.pi))
    T = _pose(R, rng.uniform(-2, 2, 3))
    out = check_rigid(T, field="ee_pose")
    np.testing.assert_array_equal(out, T)
    check_rigid(T.astype(np.float32), field="ee_pose")  # float32 precision is within the default tol


def test_rigid_rejects_reflection() -> None:
    T = _pose(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ContractError) as ei:
        check_rigid(T, field="hand_to_camera")
    assert ei.value.field == "hand_to_camera" and "reflection" in ei.value.message


@pytest.mark.parametrize("scale", [1.01, 0.5, 2.0])
def test_rigid_rejects_scaling(scale: float) -> None:
    T = _pose(_rotation(np.array([1.0, 2.0, 3.0]), 0.7) * scale)
    with pytest.raises(ContractError) as ei:
        check_rigid(T, field="ee_pose")
    assert ei.value.field == "ee_pose" and "orthonormal" in ei.value.message


def test_rigid_rejects_shear_and_bad_last_row() -> None:
    S = np.eye(3)
    S[0, 1] = 0.01
    with pytest.raises(ContractError):
        check_rigid(_pose(S), field="ee_pose")
    T = np.eye(4)
    T[3, 0] = 0.1
    with pytest.raises(ContractError) as ei:
        check_rigid(T, field="ee_pose")
    assert "last row" in ei.value.message
    T = np.eye(4)
    T[3, 3] = 2.0
    with pytest.raises(ContractError):
        check_rigid(T, field="ee_pose")


def test_rigid_tolerance_is_configurable() -> None:
    R = np.eye(3)
    R[0, 0] = 1.0 + 2e-4  # |R^T R - I| = 4e-4
    T = _pose(R)
    check_rigid(T, field="x")  # within the default 1e-3
    with pytest.raises(ContractError):
        check_rigid(T, field="x", tol=1e-4)
    R[0, 0] = 1.0 + 5e-3
    with pytest.raises(ContractError):
        check_rigid(_pose(R), field="x")
    check_rigid(_pose(R), field="x", tol=2e-2)


def test_rigid_rejects_wrong_shape_and_nan() -> None:
    with pytest.raises(ContractError):
        check_rigid(np.eye(3), field="x")
    T = np.eye(4)
    T[1, 1] = np.nan
    with pytest.raises(ContractError) as ei:
        check_rigid(T, field="x")
    assert "NaN" in ei.value.message
