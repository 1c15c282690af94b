"""Intrinsics / proprio / depth validators and the ContractError / PolicyError types."""

from __future__ import annotations

import copy
from types import SimpleNamespace

import numpy as np
import pytest

from atlasvla_client._proto import policy_pb2
from atlasvla_client.contract import check_intrinsics, check_proprio, decode_depth, intrinsics_to_proto
from atlasvla_client.errors import ContractError, PolicyError
from atlasvla_client.tensors import matrix_to_proto, numpy_to_tensor

GOOD = {"fx": 193.99, "fy": 193.99, "cx": 112.0, "cy": 112.0, "width": 224, "height": 224}


def test_intrinsics_from_dict_object_and_proto() -> None:
    a = intrinsics_to_proto(GOOD)
    b = intrinsics_to_proto(SimpleNamespace(**GOOD))
    c = intrinsics_to_proto(a)
    assert a == b == c
    assert (a.fx, a.cy, a.width, a.height) == (193.99, 112.0, 224, 224)
    assert check_intrinsics(a) == (193.99, 193.99, 112.0, 112.0, 224, 224)


def test_intrinsics_missing_key() -> None:
    bad = dict(GOOD)
    del bad["cy"]
    with pytest.raises(ValueError, match="cy"):
        intrinsics_to_proto(bad)


@pytest.mark.parametrize(
    "key,value",
    [
        ("fx", 0.0),
        ("fy", -1.0),
        ("fx", float("nan")),
        ("cx", -0.5),
        ("cx", 225.0),
        ("cy", float("inf")),
        ("width", 0),
        ("height", 100000),
    ],
)
def test_intrinsics_errors_name_member(key: str, value: float) -> None:
    msg = intrinsics_to_proto(GOOD)
    setattr(msg, key, value)
    with pytest.raises(ContractError) as ei:
        check_intrinsics(msg, field="intrinsics")
    assert ei.value.field == f"intrinsics.{key}"


def _proprio(T=None, gripper=0.0, joints=()) -> policy_pb2.Proprio:
    p = policy_pb2.Proprio(gripper=gripper, joint_positions=list(joints))
    matrix_to_proto(np.eye(4) if T is None else T, out=p.ee_pose)
    return p


def test_proprio_ok() -> None:
    T = np.eye(4)
    T[:3, 3] = [0.4, 0.0, 0.3]
    pose, g, q = check_proprio(_proprio(T, 1.0, [0.1, -0.2]))
    np.testing.assert_array_equal(pose, T)
    assert g == 1.0 and q.tolist() == [0.1, -0.2]


def test_proprio_errors() -> None:
    with pytest.raises(ContractError) as ei:
        check_proprio(policy_pb2.Proprio(gripper=0.5))
    assert ei.value.field == "proprio.ee_pose" and "missing" in ei.value.message
    with pytest.raises(ContractError) as ei:
        check_proprio(_proprio(np.diag([1, 1, -1, 1.0])))
    assert ei.value.field == "proprio.ee_pose"
    for g in (-0.1, 1.5, float("nan")):
        with pytest.raises(ContractError) as ei:
            check_proprio(_proprio(gripper=g))
        assert ei.value.field == "proprio.gripper"
    with pytest.raises(ContractError) as ei:
        check_proprio(_proprio(joints=[0.0, float("inf")]))
    assert ei.value.field == "proprio.joint_positions"
    with pytest.raises(ContractError):
        check_proprio(_proprio(joints=[0.0] * 65))


def test_depth_float_metres_and_missing() -> None:
    d = np.array([[0.5, 0.0], [-1.0, np.nan]], np.float32)
    out = decode_depth(numpy_to_tensor(d), expected_hw=(2, 2))
    assert out.dtype == np.float32 and out.flags.writeable
    np.testing.assert_array_equal(out, [[0.5, 0.0], [0.0, 0.0]])


def test_depth_uint16_millimetres() -> None:
    d = np.array([[500, 0], [1234, 65535]], np.uint16)
    out = decode_depth(numpy_to_tensor(d))
    np.testing.assert_allclose(out, [[0.5, 0.0], [1.234, 65.535]], rtol=1e-6)


def test_depth_errors_name_field() -> None:
    for t, kw in [
        (numpy_to_tensor(np.zeros((2, 2), np.float64)), {}),  # dtype
        (numpy_to_tensor(np.zeros((2, 2, 1), np.float32)), {}),  # ndim
        (numpy_to_tensor(np.zeros((2, 3), np.float32)), {"expected_hw": (3, 2)}),  # size
        (numpy_to_tensor(np.array([[np.inf]], np.float32)), {}),  # inf
        (policy_pb2.Tensor(), {}),  # unset
    ]:
        with pytest.raises(ContractError) as ei:
            decode_depth(t, **kw)
        assert ei.value.field == "depth"


def test_error_types() -> None:
    e = ContractError("wrist_rgb.jpeg", "undecodable")
    assert isinstance(e, ValueError) and str(e) == "wrist_rgb.jpeg: undecodable"
    e2 = copy.deepcopy(e)  # rebuilt through __reduce__, as when it crosses a process boundary: field and message kept
    assert (e2.field, e2.message) == (e.field, e.message)
    p = PolicyError("NOT_FOUND", "no such episode", "Step")
    assert "Step" in str(p) and "no such episode" in str(p) and p.code == "NOT_FOUND"
