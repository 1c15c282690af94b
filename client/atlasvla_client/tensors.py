"""numpy <-> ``Tensor`` / ``Matrix4x4`` conversion and strict wire-contract validators.

Wire format (``proto/atlasvla/v1/policy.proto``): a ``Tensor`` holds ``prod(shape)`` elements of
``dtype`` as little-endian, C-order bytes; a ``Matrix4x4`` holds 16 doubles, row-major
(``m[row*4+col]``), a rigid transform in metres. Nothing is ever pickled.

The server imports the validators here (``tensor_to_numpy``, ``proto_to_matrix``, ``check_rigid``);
each raises :class:`~atlasvla_client.errors.ContractError` naming the offending field.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from atlasvla_client._proto import policy_pb2
from atlasvla_client.errors import ContractError

__all__ = [
    "DTYPE_TO_NUMPY",
    "NUMPY_TO_DTYPE",
    "DTypeLike",
    "dtype_to_numpy",
    "numpy_to_dtype",
    "numpy_to_tensor",
    "tensor_to_numpy",
    "matrix_to_proto",
    "proto_to_matrix",
    "check_rigid",
    "DEFAULT_RIGID_TOL",
]

#: Wire enum value -> little-endian numpy dtype.
DTYPE_TO_NUMPY: Mapping[int, np.dtype] = {
    policy_pb2.DTYPE_UINT8: np.dtype("<u1"),
    policy_pb2.DTYPE_UINT16: np.dtype("<u2"),
    policy_pb2.DTYPE_INT32: np.dtype("<i4"),
    policy_pb2.DTYPE_INT64: np.dtype("<i8"),
    policy_pb2.DTYPE_FLOAT32: np.dtype("<f4"),
    policy_pb2.DTYPE_FLOAT64: np.dtype("<f8"),
}
#: numpy dtype kind+itemsize (e.g. ``"f4"``) -> wire enum value.
NUMPY_TO_DTYPE: Mapping[str, int] = {dt.kind + str(dt.itemsize): code for code, dt in DTYPE_TO_NUMPY.items()}

#: A dtype as a wire enum value (``policy_pb2.DTYPE_FLOAT32``), enum name (``"DTYPE_FLOAT32"``),
#: numpy dtype / type / string (``np.float32``, ``"float32"``).
DTypeLike = Union[int, str, np.dtype, type]

#: Default tolerance of :func:`check_rigid`: max abs deviation of R^T R from I, of det(R) from 1 and
#: of the last row from (0, 0, 0, 1). Loose enough for float32 poses from simulators (and the same
#: as the server's ``RIGID_TOL``, so client-side checks never reject what the server accepts).
DEFAULT_RIGID_TOL = 1e-3


def numpy_to_dtype(dtype: DTypeLike) -> int:
    """Map a dtype-like to its wire ``DType`` enum value; ``ValueError`` if the wire has no such dtype."""
    if isinstance(dtype, (int, np.integer)) and not isinstance(dtype, bool):
        if int(dtype) in DTYPE_TO_NUMPY:
            return int(dtype)
        raise ValueError(f"unsupported wire dtype enum value {int(dtype)}")
    if isinstance(dtype, str) and dtype.startswith("DTYPE_"):
        try:
            code = policy_pb2.DType.Value(dtype)
        except ValueError as exc:
            raise ValueError(f"unknown wire dtype {dtype!r}") from exc
        if code not in DTYPE_TO_NUMPY:
            raise ValueError(f"unsupported wire dtype {dtype!r}")
        return code
    if isinstance(dtype, bool):
        raise ValueError(f"not a dtype: {dtype!r}")
    try:
        dt = np.dtype(dtype)
    except TypeError as exc:
        raise ValueError(f"not a dtype: {dtype!r}") from exc
    key = dt.kind + str(dt.itemsize)
    if key not in NUMPY_TO_DTYPE:
        supported = ", ".join(str(d.newbyteorder("=")) for d in DTYPE_TO_NUMPY.values())
        raise ValueError(f"numpy dtype {dt} has no wire equivalent (supported: {supported})")
    return NUMPY_TO_DTYPE[key]


def dtype_to_numpy(code: int) -> np.dtype:
    """Map a wire ``DType`` enum value to the native-byte-order numpy dtype."""
    if code not in DTYPE_TO_NUMPY:
        raise ValueError(f"unsupported wire dtype enum value {code}")
    return DTYPE_TO_NUMPY[code].newbyteorder("=")


def numpy_to_tensor(
    array: Any,
    dtype: Optional[DTypeLike] = None,
    out: Optional[policy_pb2.Tensor] = None,
) -> policy_pb2.Tensor:
    """Encode an array as a ``Tensor``: little-endian C-order bytes plus shape.

    Args:
        array: anything ``np.asarray`` accepts; its dtype must be one of uint8, uint16, int32,
            int64, float32, float64 unless ``dtype`` is given (then the values are cast with
            ``astype``, which may lose precision: the caller asked for it).
        dtype: optional target dtype.
        out: optional message to fill in place (e.g. ``request.depth``); a new one otherwise.

    Returns:
        The filled ``Tensor`` (``out`` if given).
    """
    arr = np.asarray(array)
    if dtype is not None:
        code = numpy_to_dtype(dtype)
        arr = arr.astype(DTYPE_TO_NUMPY[code], copy=False)
    else:
        code = numpy_to_dtype(arr.dtype)
    le = DTYPE_TO_NUMPY[code]
    arr = np.asarray(arr, dtype=le, order="C")  # byte-swaps non-LE input, C order; keeps 0-d shape
    msg = out if out is not None else policy_pb2.Tensor()
    msg.Clear()
    msg.dtype = code  # type: ignore[assignment]  # the stub types the enum as a class; the field holds its int value
    msg.shape.extend(int(s) for s in arr.shape)
    msg.data = arr.tobytes(order="C")
    return msg


def _normalise_allowed(allowed: Optional[Iterable[DTypeLike]]) -> Optional[Tuple[int, ...]]:
    if allowed is None:
        return None
    if isinstance(allowed, (str, int, np.dtype, type)):
        allowed = (allowed,)
    return tuple(numpy_to_dtype(a) for a in allowed)


def _dtype_name(code: int) -> str:
    try:
        return policy_pb2.DType.Name(code)
    except ValueError:
        return f"DType({code})"


def tensor_to_numpy(
    t: policy_pb2.Tensor,
    *,
    field: str,
    allowed_dtypes: Optional[Iterable[DTypeLike]] = None,
    ndim: Optional[Union[int, Sequence[int]]] = None,
    shape: Optional[Sequence[Optional[int]]] = None,
    max_elements: Optional[int] = None,
    finite: bool = False,
    copy: bool = False,
) -> np.ndarray:
    """Decode a ``Tensor`` with strict contract checks.

    Checks, in order (the first failure raises ``ContractError(field, ...)``):
    dtype is set and supported, and in ``allowed_dtypes`` if given; no negative dims; ``ndim``
    matches (an int or a set of ints); ``shape`` matches (``None`` entries are wildcards, the length
    must match); ``prod(shape) <= max_elements``; ``len(data) == prod(shape) * itemsize``;
    all values finite if ``finite`` (float dtypes only).

    Args:
        t: the message.
        field: dotted field path for error messages, e.g. ``"depth"``.
        allowed_dtypes: accepted dtypes (dtype-likes, see :data:`DTypeLike`); ``None`` = any supported.
        ndim: expected number of dimensions, or a sequence of accepted values.
        shape: expected shape with ``None`` wildcards, e.g. ``(480, 640)`` or ``(None, 3)``.
        max_elements: upper bound on ``prod(shape)``.
        finite: reject NaN / inf in float tensors.
        copy: return a writable copy; otherwise a read-only view of the message bytes (zero copy).

    Returns:
        An array of the native-byte-order dtype with the tensor's shape.
    """
    if not isinstance(t, policy_pb2.Tensor):
        raise ContractError(field, f"expected a Tensor message, got {type(t).__name__}")
    code = int(t.dtype)
    if code == policy_pb2.DTYPE_UNSPECIFIED:
        raise ContractError(field, "dtype is DTYPE_UNSPECIFIED (tensor missing or dtype not set)")
    if code not in DTYPE_TO_NUMPY:
        raise ContractError(field, f"unsupported dtype enum value {code}")
    allowed = _normalise_allowed(allowed_dtypes)
    if allowed is not None and code not in allowed:
        names = ", ".join(_dtype_name(a) for a in allowed)
        raise ContractError(field, f"dtype {_dtype_name(code)} not allowed (expected one of: {names})")
    dims = [int(s) for s in t.shape]
    if any(d < 0 for d in dims):
        raise ContractError(field, f"shape {dims} has a negative dimension")
    if ndim is not None:
        accepted = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if len(dims) not in accepted:
            want = accepted[0] if len(accepted) == 1 else f"one of {list(accepted)}"
            raise ContractError(field, f"expected {want} dimensions, got {len(dims)} (shape {dims})")
    if shape is not None:
        want_shape = list(shape)
        if len(want_shape) != len(dims) or any(w is not None and int(w) != d for w, d in zip(want_shape, dims)):
            pretty = "[" + ", ".join("*" if w is None else str(int(w)) for w in want_shape) + "]"
            raise ContractError(field, f"expected shape {pretty}, got {dims}")
    n = math.prod(dims)  # python ints: no overflow
    if max_elements is not None and n > max_elements:
        raise ContractError(field, f"{n} elements exceed the limit of {max_elements} (shape {dims})")
    le = DTYPE_TO_NUMPY[code]
    expected_bytes = n * le.itemsize
    if len(t.data) != expected_bytes:
        raise ContractError(
            field,
            f"data has {len(t.data)} bytes, expected {expected_bytes} "
            f"(prod(shape {dims}) = {n} x {le.itemsize}-byte {_dtype_name(code)})",
        )
    arr = np.frombuffer(t.data, dtype=le, count=n).reshape(dims)
    native = le.newbyteorder("=")
    if native != le:  # big-endian host: swap into native order (copies)
        arr = arr.astype(native)
    elif copy:
        arr = arr.copy()
    if finite and le.kind == "f" and n and not np.isfinite(arr).all():
        raise ContractError(field, "contains NaN or infinite values")
    return arr


def matrix_to_proto(T: Any, out: Optional[policy_pb2.Matrix4x4] = None) -> policy_pb2.Matrix4x4:
    """Encode a 4x4 matrix (row-major, metres) as ``Matrix4x4``.

    Raises ``ValueError`` if ``T`` is not 4x4 or not finite. Rigidity is not checked here; call
    :func:`check_rigid` for poses (the server does).
    """
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("matrix contains NaN or infinite values")
    msg = out if out is not None else policy_pb2.Matrix4x4()
    msg.Clear()
    msg.values.extend(arr.reshape(16).tolist())
    return msg


def proto_to_matrix(
    m: policy_pb2.Matrix4x4,
    *,
    field: str,
    rigid: bool = False,
    tol: float = DEFAULT_RIGID_TOL,
) -> np.ndarray:
    """Decode a ``Matrix4x4`` into a float64 [4, 4] array (row-major).

    Raises ``ContractError(field, ...)`` unless exactly 16 finite values are present; with
    ``rigid=True`` also runs :func:`check_rigid` with ``tol``.
    """
    if not isinstance(m, policy_pb2.Matrix4x4):
        raise ContractError(field, f"expected a Matrix4x4 message, got {type(m).__name__}")
    vals = list(m.values)
    if len(vals) != 16:
        raise ContractError(field, f"expected 16 values (4x4 row-major), got {len(vals)}")
    if not all(map(math.isfinite, vals)):
        raise ContractError(field, "contains NaN or infinite values")
    if rigid:
        _check_rigid_values(vals, field, tol)
    return np.array(vals, dtype=np.float64).reshape(4, 4)


def check_rigid(T: Any, field: str, tol: float = DEFAULT_RIGID_TOL) -> np.ndarray:
    """Check that ``T`` is a rigid homogeneous transform; return it as float64 [4, 4].

    Rigid means: shape 4x4, finite, rotation block ``R`` orthonormal (``max|R^T R - I| <= tol``)
    with ``|det R - 1| <= tol`` (so reflections, det -1, and scalings are rejected), last row
    ``(0, 0, 0, 1)`` within ``tol``. The translation is unconstrained (metres).

    Raises:
        ContractError: naming ``field`` and the violated property.
    """
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ContractError(field, f"expected a 4x4 matrix, got shape {arr.shape}")
    vals = arr.ravel().tolist()
    if not all(map(math.isfinite, vals)):
        raise ContractError(field, "contains NaN or infinite values")
    _check_rigid_values(vals, field, tol)
    return arr


def _check_rigid_values(v: List[float], field: str, tol: float) -> None:
    """:func:`check_rigid` on 16 finite row-major floats, as plain arithmetic: a step validates one pose, and
    a dozen small numpy calls cost more than the sums (0.2 ms a step in the server, from cold caches)."""
    last = v[12:16]
    if max(abs(last[0]), abs(last[1]), abs(last[2]), abs(last[3] - 1.0)) > tol:
        raise ContractError(field, f"last row must be (0, 0, 0, 1), got {tuple(float(x) for x in last)}")
    cols = ((v[0], v[4], v[8]), (v[1], v[5], v[9]), (v[2], v[6], v[10]))  # the columns of R
    ortho_err = 0.0
    for i in range(3):
        for j in range(i, 3):
            a, b = cols[i], cols[j]
            dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]  # (R^T R)_ij
            ortho_err = max(ortho_err, abs(dot - (1.0 if i == j else 0.0)))
    det = v[0] * (v[5] * v[10] - v[6] * v[9]) - v[1] * (v[4] * v[10] - v[6] * v[8]) + v[2] * (v[4] * v[9] - v[5] * v[8])
    if det < 0:
        raise ContractError(field, f"rotation is a reflection (det {det:.6g}); expected det +1")
    if ortho_err > tol:
        raise ContractError(
            field, f"rotation block is not orthonormal (max |R^T R - I| = {ortho_err:.3g} > tol {tol:g})"
        )
    if abs(det - 1.0) > tol:
        raise ContractError(field, f"rotation determinant {det:.6g} is not +1 (tol {tol:g})")
