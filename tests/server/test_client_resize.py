"""`resize_to_model`: a client that brings its frames to the model's input size itself (the service's own filters,
atlasvla_client.frames) sends smaller frames and gets the actions the server's own resize gives, against the real
server on loopback."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from atlasvla_client.aio import AsyncPolicyClient
from atlasvla_client.client import PolicyClient
from atlasvla_client.errors import ContractError
from atlasvla_client.images import decode_image
from atlasvla_client.requests import StepInput
from atlasvla_client.tensors import tensor_to_numpy

from .server_helpers import ee_pose

pytest.importorskip("cv2")

H2C = np.eye(4)
H2C[:3, 3] = [0.0, 0.05, 0.04]


def _camera(h: int, w: int) -> dict:
    return dict(fx=0.9 * w, fy=0.85 * h, cx=w / 2 - 1.5, cy=h / 2 + 2.0, width=w, height=h)


def _inputs(h: int, w: int, steps: int, depth: str) -> list[StepInput]:
    rng = np.random.default_rng(h * 1000 + w)
    out = []
    for t in range(steps):
        rgb = rng.integers(0, 256, (h // 4, w // 4, 3), dtype=np.uint8).repeat(4, 0).repeat(4, 1)  # shrinks unevenly
        d = (0.3 + 0.4 * rng.random((h, w))).astype(np.float32)
        d[:3] = 0.0  # missing readings
        if depth == "uint16":
            d = (d * 1000).astype(np.uint16)
        out.append(StepInput(t, rgb, ee_pose(t), 0.1 * t, depth=None if depth == "none" else d))
    return out


def _run(
    target: str, inputs: list[StepInput], camera: dict, stream: bool = False, **options
) -> tuple[np.ndarray, PolicyClient, str]:
    with PolicyClient(target, **options) as client:
        ep = client.start_episode("put the red cube in the bowl", camera, H2C, seed=7)
        if stream:
            with client.stream(ep.episode_id) as s:
                actions = np.stack([s.step(inp).actions for inp in inputs])
        else:
            actions = np.stack([client.step(ep.episode_id, inp).actions for inp in inputs])
        if options.get("resize_to_model"):  # the episode's frames were resized from its camera's size
            assert client.requests._resized[ep.episode_id] == (camera["height"], camera["width"], 128)
        client.end_episode(ep.episode_id)
    return actions, client, ep.episode_id


@pytest.mark.parametrize(
    "encoding,depth,hw", [("raw", "float", (224, 224)), ("png", "uint16", (240, 320)), ("raw", "none", (96, 80))]
)
def test_frames_resized_by_the_client_get_the_actions_of_frames_resized_by_the_server(server, encoding, depth, hw):
    inputs = _inputs(*hw, steps=3, depth=depth)
    camera = _camera(*hw)
    by_server, _, _ = _run(server.target, inputs, camera, image_encoding=encoding)
    by_client, client, _ = _run(
        server.target, inputs, camera, stream=encoding == "png", image_encoding=encoding, resize_to_model=True
    )
    assert client._model_size == 128  # from GetServerInfo: the tiny model's input
    np.testing.assert_array_equal(by_client, by_server)


def test_a_resizing_client_sends_model_size_frames_and_intrinsics(server):
    camera = _camera(240, 320)
    (inp,) = _inputs(240, 320, steps=1, depth="uint16")
    with PolicyClient(server.target, resize_to_model=True) as client:
        ep = client.start_episode("put the red cube in the bowl", camera, H2C)
        req = client.requests.step(ep.episode_id, inp)
        rgb = decode_image(req.wrist_rgb, expected_hw=(128, 128))  # JPEG of the small frame
        d = tensor_to_numpy(req.depth, field="depth")
        assert rgb.shape == (128, 128, 3) and d.shape == (128, 128) and d.dtype == np.uint16
        assert set(np.unique(d)) <= set(np.unique(inp.depth))  # nearest neighbour: only values the camera gave
        plain = PolicyClient(server.target).requests.step(ep.episode_id, inp)
        assert req.ByteSize() < plain.ByteSize() / 3
        assert client.step(ep.episode_id, inp).actions.shape == (16, 7)
        start = client.requests.start_episode("x", camera, H2C)
        assert client.requests.resize_start(start, 128) == (240, 320)
        start = start.intrinsics
        assert (start.width, start.height) == (128, 128)
        assert start.fx == pytest.approx(camera["fx"] * 128 / 320) and start.cy == pytest.approx(
            camera["cy"] * 128 / 240
        )
        client.end_episode(ep.episode_id)
        assert ep.episode_id not in client.requests._resized  # forgotten with the episode


def test_a_frame_of_another_size_than_the_episodes_camera_is_refused_before_sending_and_loses_nothing(server):
    camera = _camera(224, 224)
    good = _inputs(224, 224, steps=2, depth="float")
    with PolicyClient(server.target, resize_to_model=True) as client:
        ep = client.start_episode("put the red cube in the bowl", camera, H2C)
        client.step(ep.episode_id, good[0])
        wrong = StepInput(1, good[1].rgb[:200], good[1].ee_pose, good[1].gripper, depth=good[1].depth)
        with pytest.raises(ContractError, match="wrist_rgb") as err:
            client.step(ep.episode_id, wrong)
        assert "200x224" in str(err.value) and "224x224" in str(err.value)
        wrong_depth = StepInput(1, good[1].rgb, good[1].ee_pose, good[1].gripper, depth=good[1].depth[:, :100])
        with pytest.raises(ContractError, match="depth"):
            client.step(ep.episode_id, wrong_depth)
        assert client.step(ep.episode_id, good[1]).actions.shape == (16, 7)  # step 1 was never sent
        client.end_episode(ep.episode_id)


def test_the_async_client_resizes_as_the_sync_one(server):
    camera = _camera(224, 224)
    inputs = _inputs(224, 224, steps=2, depth="float")
    sync, _, _ = _run(server.target, inputs, camera, image_encoding="raw", resize_to_model=True)

    async def run() -> np.ndarray:
        async with AsyncPolicyClient(server.target, image_encoding="raw", resize_to_model=True) as client:
            ep = await client.start_episode("put the red cube in the bowl", camera, H2C, seed=7)
            out = [(await client.step(ep.episode_id, inp)).actions for inp in inputs]
            await client.end_episode(ep.episode_id)
            return np.stack(out)

    np.testing.assert_array_equal(asyncio.run(run()), sync)


def test_the_smoke_command_resizes_when_asked(server, capsys):
    from atlasvla_client.cli import main

    assert main(["smoke", "--target", server.target, "--steps", "2", "--depth", "--resize-to-model"]) == 0
    assert "error" not in capsys.readouterr().err
