"""Every malformed request is rejected with INVALID_ARGUMENT naming the field, before the model; the
episode keeps working afterwards (unary and stream)."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from atlasvla_client._proto import policy_pb2 as pb
from atlasvla_client.images import encode_image
from atlasvla_client.tensors import numpy_to_tensor

from .server_helpers import H, W, frame, rpc_error, start_request, step_request, stub_for


def _no_rgb(r):
    r.ClearField("wrist_rgb")


def _wrong_size_jpeg(r):
    encode_image(np.zeros((H + 8, W, 3), np.uint8), "jpeg", out=r.wrist_rgb)


def _wrong_size_raw(r):
    numpy_to_tensor(np.zeros((H, W - 1, 3), np.uint8), out=r.wrist_rgb.raw)


def _four_channels_raw(r):
    numpy_to_tensor(np.zeros((H, W, 4), np.uint8), out=r.wrist_rgb.raw)


def _raw_float(r):
    numpy_to_tensor(np.zeros((H, W, 3), np.float32), out=r.wrist_rgb.raw)


def _grey_png(r):
    import cv2

    ok, buf = cv2.imencode(".png", np.zeros((H, W), np.uint8))
    r.wrist_rgb.png = buf.tobytes()


def _garbage_jpeg(r):
    r.wrist_rgb.jpeg = b"\xff\xd8\xff\xe0 definitely not a jpeg"


def _truncated_jpeg(r):
    encode_image(frame(0, 0), "jpeg", out=r.wrist_rgb)
    r.wrist_rgb.jpeg = r.wrist_rgb.jpeg[: len(r.wrist_rgb.jpeg) // 2]


def _raw_short_data(r):
    numpy_to_tensor(np.zeros((H, W, 3), np.uint8), out=r.wrist_rgb.raw)
    r.wrist_rgb.raw.data = r.wrist_rgb.raw.data[:-5]


def _no_proprio(r):
    r.ClearField("proprio")


def _no_pose(r):
    r.proprio.ClearField("ee_pose")


def _pose_nan(r):
    r.proprio.ee_pose.values[3] = float("nan")


def _pose_inf(r):
    r.proprio.ee_pose.values[7] = float("inf")


def _pose_scaled(r):
    for i in (0, 5, 10):
        r.proprio.ee_pose.values[i] *= 1.2


def _pose_reflection(r):
    v = list(r.proprio.ee_pose.values)
    for i in (0, 1, 2):
        v[i] = -v[i]
    r.proprio.ee_pose.ClearField("values")
    r.proprio.ee_pose.values.extend(v)


def _pose_bad_last_row(r):
    r.proprio.ee_pose.values[12] = 0.5


def _pose_15_values(r):
    del r.proprio.ee_pose.values[-1]


def _gripper_range(r):
    r.proprio.gripper = 1.7


def _gripper_nan(r):
    r.proprio.gripper = float("nan")


def _joints_nan(r):
    r.proprio.joint_positions[2] = float("nan")


def _depth_shape(r):
    numpy_to_tensor(np.ones((H, W + 2), np.float32), out=r.depth)


def _depth_3d(r):
    numpy_to_tensor(np.ones((H, W, 1), np.float32), out=r.depth)


def _depth_dtype(r):
    numpy_to_tensor(np.ones((H, W), np.float64), out=r.depth)


def _depth_nan(r):
    d = np.ones((H, W), np.float32)
    d[3, 4] = np.nan
    numpy_to_tensor(d, out=r.depth)


def _depth_inf(r):
    d = np.ones((H, W), np.float32)
    d[0, 0] = np.inf
    numpy_to_tensor(d, out=r.depth)


def _depth_no_dtype(r):
    r.depth.dtype = pb.DTYPE_UNSPECIFIED


def _no_episode_id(r):
    r.episode_id = ""


STEP_CASES = [
    ("missing_rgb", _no_rgb, "wrist_rgb"),
    ("wrong_size_jpeg", _wrong_size_jpeg, "wrist_rgb.jpeg"),
    ("wrong_size_raw", _wrong_size_raw, "wrist_rgb.raw"),
    ("four_channels_raw", _four_channels_raw, "wrist_rgb.raw"),
    ("raw_float", _raw_float, "wrist_rgb.raw"),
    ("grey_png", _grey_png, "wrist_rgb.png"),
    ("garbage_jpeg", _garbage_jpeg, "wrist_rgb.jpeg"),
    ("truncated_jpeg", _truncated_jpeg, "wrist_rgb.jpeg"),
    ("raw_short_data", _raw_short_data, "wrist_rgb.raw"),
    ("missing_proprio", _no_proprio, "proprio"),
    ("missing_pose", _no_pose, "proprio.ee_pose"),
    ("pose_nan", _pose_nan, "proprio.ee_pose"),
    ("pose_inf", _pose_inf, "proprio.ee_pose"),
    ("pose_scaled", _pose_scaled, "proprio.ee_pose"),
    ("pose_reflection", _pose_reflection, "proprio.ee_pose"),
    ("pose_last_row", _pose_bad_last_row, "proprio.ee_pose"),
    ("pose_15_values", _pose_15_values, "proprio.ee_pose"),
    ("gripper_range", _gripper_range, "proprio.gripper"),
    ("gripper_nan", _gripper_nan, "proprio.gripper"),
    ("joints_nan", _joints_nan, "proprio.joint_positions"),
    ("depth_shape", _depth_shape, "depth"),
    ("depth_3d", _depth_3d, "depth"),
    ("depth_dtype", _depth_dtype, "depth"),
    ("depth_nan", _depth_nan, "depth"),
    ("depth_inf", _depth_inf, "depth"),
    ("depth_no_dtype", _depth_no_dtype, "depth"),
    ("no_episode_id", _no_episode_id, "episode_id"),
]


@pytest.fixture(scope="module")
def episode(server):
    stub, ch = stub_for(server.target)
    eid = stub.StartEpisode(start_request(40)).episode_id
    state = {"next": 0}
    yield stub, eid, state
    ch.close()


@pytest.mark.parametrize("name,mutate,field", STEP_CASES, ids=[c[0] for c in STEP_CASES])
def test_invalid_step_is_rejected_and_episode_keeps_working(episode, name, mutate, field):
    stub, eid, state = episode
    i = state["next"]
    bad = step_request(eid, i, 40)
    mutate(bad)
    err = rpc_error(stub.Step, bad)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, (name, err.code(), err.details())
    assert err.details().startswith(field + ":"), (name, err.details())
    assert "Traceback" not in err.details()
    ok = stub.Step(step_request(eid, i, 40))  # same index: nothing was consumed by the bad request
    assert ok.step_index == i and not ok.replayed
    state["next"] = i + 1


def test_invalid_step_over_the_stream(episode):
    stub, eid, state = episode
    i = state["next"]
    bad = step_request(eid, i + 1, 40)
    _pose_scaled(bad)
    got = []
    with pytest.raises(grpc.RpcError) as ei:
        for r in stub.StreamSteps(iter([step_request(eid, i, 40), bad])):
            got.append(r.step_index)
    assert got == [i]
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert ei.value.details().startswith("proprio.ee_pose:")
    rs = list(stub.StreamSteps(iter([step_request(eid, i + 1, 40)])))
    assert rs[0].step_index == i + 1
    state["next"] = i + 2


def test_other_encodings_and_uint16_depth(episode):
    stub, eid, state = episode
    i = state["next"]
    r = step_request(eid, i, 40, encoding="png")
    numpy_to_tensor((np.full((H, W), 500)).astype(np.uint16), out=r.depth)  # millimetres
    assert stub.Step(r).step_index == i
    r = step_request(eid, i + 1, 40, encoding="raw", depth=False)  # no depth: estimated
    assert stub.Step(r).step_index == i + 1
    state["next"] = i + 2


def test_oversized_message(make_server):
    limit = 64 * 1024
    srv = make_server(max_message_bytes=limit)
    stub, ch = stub_for(srv.target)
    eid = stub.StartEpisode(start_request(41)).episode_id
    # over the configured limit: INVALID_ARGUMENT naming the largest field
    r = step_request(eid, 0, 41)
    r.wrist_rgb.jpeg = r.wrist_rgb.jpeg + b"\x00" * (limit + 100)
    err = rpc_error(stub.Step, r)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details().startswith("wrist_rgb.jpeg:") and str(limit) in err.details()
    r = step_request(eid, 0, 41)
    numpy_to_tensor(np.ones((200, 200), np.float32), out=r.depth)
    err = rpc_error(stub.Step, r)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details().startswith("depth:")
    # far over it: the transport refuses before decoding (RESOURCE_EXHAUSTED from gRPC)
    r = step_request(eid, 0, 41)
    r.wrist_rgb.jpeg = b"\xff" * (4 * 1024 * 1024)
    err = rpc_error(stub.Step, r)
    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert stub.Step(step_request(eid, 0, 41)).step_index == 0
    ch.close()


START_CASES = [
    ("empty_instruction", lambda r: setattr(r, "instruction", "  "), "instruction"),
    ("no_intrinsics", lambda r: r.ClearField("intrinsics"), "intrinsics"),
    ("zero_width", lambda r: setattr(r.intrinsics, "width", 0), "intrinsics.width"),
    ("negative_fx", lambda r: setattr(r.intrinsics, "fx", -1.0), "intrinsics.fx"),
    ("nan_cy", lambda r: setattr(r.intrinsics, "cy", float("nan")), "intrinsics.cy"),
    ("no_hand_to_camera", lambda r: r.ClearField("hand_to_camera"), "hand_to_camera"),
    ("scaled_hand_to_camera", lambda r: r.hand_to_camera.values.__setitem__(0, 3.0), "hand_to_camera"),
    ("nan_hand_to_camera", lambda r: r.hand_to_camera.values.__setitem__(3, float("nan")), "hand_to_camera"),
]


@pytest.mark.parametrize("name,mutate,field", START_CASES, ids=[c[0] for c in START_CASES])
def test_invalid_start(server, name, mutate, field):
    stub, ch = stub_for(server.target)
    req = start_request(42)
    mutate(req)
    err = rpc_error(stub.StartEpisode, req)
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, (name, err.details())
    assert err.details().startswith(field + ":") or err.details().startswith(field + "."), err.details()
    ch.close()


def test_internal_error_is_short_and_episode_survives(make_server, policy, caplog):
    srv = make_server()
    stub, ch = stub_for(srv.target)
    eid = stub.StartEpisode(start_request(43)).episode_id
    stub.Step(step_request(eid, 0, 43))
    real_step = policy.observe
    calls = {"n": 0}

    def exploding(state, obs, sample=True):
        calls["n"] += 1
        raise RuntimeError("simulated model failure (secret detail)")

    policy.observe = exploding
    try:
        err = rpc_error(stub.Step, step_request(eid, 1, 43))
    finally:
        del policy.observe  # restore the bound method
    assert policy.observe == real_step
    assert calls["n"] >= 1
    assert err.code() == grpc.StatusCode.INTERNAL
    assert eid in err.details() and "secret" not in err.details() and "Traceback" not in err.details()
    assert any(eid in rec.getMessage() for rec in caplog.records)
    assert stub.Step(step_request(eid, 1, 43)).step_index == 1  # unchanged, steps again fine
    ch.close()
