"""HDF5 episode dataset: exact round trip, validation errors, listing and index."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest

from atlasvla.training.dataset import (
    SCHEMA_VERSION,
    DatasetError,
    episode_path,
    is_complete,
    list_episodes,
    load_index,
    read_episode,
    read_episode_attrs,
    write_episode,
    write_index,
)


def _episode(T=5, H=24, W=32, seed=0):
    rng = np.random.default_rng(seed)
    ee = np.tile(np.eye(4), (T, 1, 1))
    ee[:, :3, 3] = rng.normal(size=(T, 3))
    return dict(
        wrist_rgb=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        depth=rng.uniform(0.05, 2.0, (T, H, W)).astype(np.float32),
        ee_pose=ee,
        gripper=rng.uniform(0, 1, T).astype(np.float32),
        joints=rng.normal(size=(T, 7)).astype(np.float32),
        actions=np.concatenate([rng.normal(0, 0.02, (T, 6)), rng.integers(0, 2, (T, 1))], 1).astype(np.float32),
        intrinsics=dict(fx=30.0, fy=30.0, cx=W / 2, cy=H / 2, width=W, height=H),
        hand_to_camera=np.array([[0, 1, 0, 0.06], [-1, 0, 0, 0], [0, 0, 1, -0.08], [0, 0, 0, 1.0]]),
        instruction="put the red cube in the tray",
        task="pick-place",
        seed=seed + 100,
        success=True,
    )


def test_round_trip_exact(tmp_path):
    ep = _episode()
    path = write_episode(
        str(tmp_path / "episode_000000.h5"), **ep, depth_format="float32", metadata={"note": "x", "arr": np.arange(3)}
    )
    got = read_episode(path)
    for k in ("wrist_rgb", "depth", "ee_pose", "gripper", "joints", "actions", "hand_to_camera"):
        np.testing.assert_array_equal(getattr(got, k), ep[k], err_msg=k)
        assert getattr(got, k).dtype == np.asarray(ep[k]).dtype, k
    assert got.intrinsics == ep["intrinsics"]
    assert (got.instruction, got.task, got.seed, got.success, got.num_steps) == (
        ep["instruction"],
        "pick-place",
        100,
        True,
        5,
    )
    assert got.metadata == {"note": "x", "arr": [0, 1, 2]}
    assert got.image_size == (24, 32) and len(got) == 5
    attrs = read_episode_attrs(path)
    assert attrs["schema_version"] == SCHEMA_VERSION and attrs["action_names"][-1] == "gripper"
    part = read_episode(path, fields=["actions"])
    assert part.wrist_rgb is None and part.actions is not None and part.actions.shape == (5, 7)


def test_uint16_depth_is_millimetres(tmp_path):
    ep = _episode()
    ep["depth"][0, 0, 0] = 0.0  # missing stays missing
    ep["depth"][0, 0, 1] = np.nan
    path = write_episode(str(tmp_path / "episode_000001.h5"), **ep)  # default: uint16 mm
    with h5py.File(path) as f:
        assert f["depth"].dtype == np.uint16 and f["depth"].attrs["units"] == "mm"
        assert f["wrist_rgb"].chunks == (1, 24, 32, 3) and f["wrist_rgb"].compression == "gzip"
    got = read_episode(path)
    assert got.depth is not None and got.depth.dtype == np.float32
    assert got.depth[0, 0, 0] == 0 and got.depth[0, 0, 1] == 0
    ok = np.isfinite(ep["depth"]) & (ep["depth"] > 0)
    assert np.abs(got.depth[ok] - ep["depth"][ok]).max() <= 0.0005 + 1e-6


def test_write_validates_shapes(tmp_path):
    ep = _episode()
    bad = dict(ep, actions=ep["actions"][:, :6])
    with pytest.raises(DatasetError, match="actions"):
        write_episode(str(tmp_path / "episode_000000.h5"), **bad)
    bad = dict(ep, intrinsics=dict(ep["intrinsics"], width=64))
    with pytest.raises(DatasetError, match="intrinsics"):
        write_episode(str(tmp_path / "episode_000000.h5"), **bad)
    assert os.listdir(tmp_path) == []  # nothing half-written left behind


def test_read_validates(tmp_path):
    path = write_episode(str(tmp_path / "episode_000000.h5"), **_episode())
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(DatasetError, match="schema version 99"):
        read_episode(path)
    assert not is_complete(path)
    path = write_episode(str(tmp_path / "episode_000001.h5"), **_episode())
    with h5py.File(path, "a") as f:
        del f.attrs["complete"]
    with pytest.raises(DatasetError, match="incomplete"):
        read_episode(path)
    path = write_episode(str(tmp_path / "episode_000002.h5"), **_episode())
    with h5py.File(path, "a") as f:
        del f["joints"]
        f.create_dataset("joints", data=np.zeros((5, 6), np.float32))
    with pytest.raises(DatasetError, match="joints has shape"):
        read_episode(path)
    (tmp_path / "episode_000003.h5").write_bytes(b"not hdf5")
    with pytest.raises(DatasetError, match="cannot open"):
        read_episode(str(tmp_path / "episode_000003.h5"))
    with pytest.raises(DatasetError, match="no such"):
        read_episode(str(tmp_path / "episode_000009.h5"))


def test_list_and_index(tmp_path):
    d = str(tmp_path)
    for i in (2, 0, 1):
        ep = _episode(seed=i)
        ep["success"] = i != 1
        write_episode(episode_path(d, i), **ep)
    (tmp_path / ".episode_000003.h5.abc.tmp").write_bytes(b"partial")
    (tmp_path / "notes.txt").write_text("x")
    assert [os.path.basename(p) for p in list_episodes(d)] == [
        "episode_000000.h5",
        "episode_000001.h5",
        "episode_000002.h5",
    ]
    assert len(list_episodes(d, success_only=True)) == 2
    assert list_episodes(d, task="other") == []
    index = write_index(d)
    assert index["num_episodes"] == 3 and index["num_successful"] == 2 and index["num_steps"] == 15
    assert load_index(d) == json.loads((tmp_path / "index.json").read_text())
    assert index["episodes"][0]["image_size"] == [24, 32]


def test_recorded_action_chunks_round_trip_and_are_validated(tmp_path):
    ep = _episode()
    chunks = np.random.default_rng(3).normal(0, 0.01, (5, 4, 7)).astype(np.float32)
    path = write_episode(str(tmp_path / "episode_000000.h5"), **ep, action_chunks=chunks)
    got = read_episode(path)
    np.testing.assert_array_equal(got.action_chunks, chunks)
    assert read_episode(path, fields=["wrist_rgb"]).action_chunks is None  # read with the actions only
    assert read_episode(write_episode(str(tmp_path / "episode_000001.h5"), **ep)).action_chunks is None
    with pytest.raises(DatasetError, match="action_chunks"):
        write_episode(str(tmp_path / "episode_000002.h5"), **ep, action_chunks=chunks[:4])
    with pytest.raises(DatasetError, match="action_chunks"):
        write_episode(str(tmp_path / "episode_000002.h5"), **ep, action_chunks=np.full((5, 4, 7), np.nan))
    assert not (tmp_path / "episode_000002.h5").exists()
