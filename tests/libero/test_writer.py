"""One schema, one writer: the torch-free episode writer (``atlasvla_client.envs.demonstrations``, which the training
package re-exports) writes, also from the LIBERO venv, files that the training reader (``atlasvla.training.dataset``)
reads back exactly, with the same constants and the same ``index.json``."""

from __future__ import annotations

import os
import subprocess

import h5py
import numpy as np
import pytest

from atlasvla.model.normalize import ACTION_NAMES as MODEL_ACTION_NAMES
from atlasvla.training import dataset
from atlasvla_client import contract
from atlasvla_client.envs import demonstrations as writer
from tests.libero.conftest import ROOT, libero_env


def _episode(T: int = 5, H: int = 8, W: int = 10, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    ee = np.tile(np.eye(4), (T, 1, 1))
    ee[:, :3, 3] = rng.uniform(-0.5, 0.5, (T, 3))
    T_h2e = np.eye(4)
    T_h2e[:3, 3] = [0.0, 0.05, -0.1]
    return dict(
        wrist_rgb=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
        depth=rng.uniform(0.05, 2.0, (T, H, W)).astype(np.float32),
        ee_pose=ee,
        gripper=rng.uniform(0, 1, T).astype(np.float32),
        joints=rng.uniform(-2, 2, (T, 7)).astype(np.float32),
        actions=rng.uniform(-0.01, 0.01, (T, 7)).astype(np.float32),
        intrinsics=dict(fx=9.5, fy=9.25, cx=5.0, cy=4.0, width=W, height=H),
        hand_to_camera=T_h2e,
        instruction="pick up the alphabet soup and place it in the basket",
        task="libero_object/pick_up_the_alphabet_soup",
        seed=seed,
        success=True,
        control_dt=0.05,
        source="scripted-expert",
        metadata={"suite": "libero_object", "task_id": 0, "layout_distance_to_official_m": np.float64(0.004)},
    )


def test_schema_constants_are_the_clients_contract():
    assert dataset.FORMAT == contract.EPISODE_FORMAT
    assert dataset.SCHEMA_VERSION == contract.EPISODE_SCHEMA_VERSION
    assert tuple(dataset.ACTION_NAMES) == tuple(contract.ACTION_NAMES) == tuple(MODEL_ACTION_NAMES)


@pytest.mark.parametrize("depth_format", ["uint16", "float32"])
def test_client_writer_file_reads_back_with_the_training_reader(tmp_path, depth_format):
    ep = _episode()
    path = writer.write_episode(str(tmp_path / "episode_000003.h5"), depth_format=depth_format, **ep)
    got = dataset.read_episode(path)
    np.testing.assert_array_equal(got.wrist_rgb, ep["wrist_rgb"])
    tol = 0.0005 if depth_format == "uint16" else 0.0
    np.testing.assert_allclose(got.depth, ep["depth"], atol=tol, rtol=0)
    for name in ("ee_pose", "gripper", "joints", "actions"):
        np.testing.assert_array_equal(getattr(got, name), ep[name])
    np.testing.assert_array_equal(got.hand_to_camera, ep["hand_to_camera"])
    assert got.intrinsics == ep["intrinsics"]
    assert (got.instruction, got.task, got.seed, got.success) == (ep["instruction"], ep["task"], 0, True)
    assert got.control_dt == 0.05 and got.source == "scripted-expert"
    assert got.metadata["layout_distance_to_official_m"] == pytest.approx(0.004)
    assert dataset.read_episode_attrs(path)["action_names"] == list(contract.ACTION_NAMES)


def test_client_writer_rejects_what_the_schema_forbids(tmp_path):
    bad = _episode()
    bad["actions"] = bad["actions"][:, :6]
    with pytest.raises(ValueError, match="actions"):
        writer.write_episode(str(tmp_path / "episode_000000.h5"), **bad)
    bad = _episode()
    bad["intrinsics"] = dict(bad["intrinsics"], width=11)
    with pytest.raises(ValueError, match="intrinsics"):
        writer.write_episode(str(tmp_path / "episode_000000.h5"), **bad)
    assert os.listdir(tmp_path) == []  # nothing half-written left behind


def test_unfinished_file_is_incomplete_for_both_and_swept_on_resume(tmp_path):
    path = writer.write_episode(str(tmp_path / "episode_000000.h5"), **_episode())
    with h5py.File(path, "a") as f:
        del f.attrs["complete"]
    assert not writer.is_complete(path) and not dataset.is_complete(path)
    stale = tmp_path / ".episode_000001.h5.abc123.tmp"
    stale.write_bytes(b"partial")
    assert writer.remove_stale_temporaries(str(tmp_path)) == [stale.name]
    assert not stale.exists()


def test_client_index_equals_the_training_index(tmp_path):
    for i, success in ((0, True), (2, False), (1001, True)):
        ep = _episode(T=3 + i % 5, seed=i)
        ep["success"] = success
        writer.write_episode(writer.episode_path(str(tmp_path), i), **ep)
    (tmp_path / "episode_000005.h5").write_bytes(b"not hdf5")
    mine = writer.write_index(str(tmp_path))
    assert mine == dataset.load_index(str(tmp_path))
    assert mine == dataset.write_index(str(tmp_path))
    assert [e["file"] for e in mine["episodes"]] == ["episode_000000.h5", "episode_000002.h5", "episode_001001.h5"]
    assert mine["num_successful"] == 2


_WRITE_IN_LIBERO_VENV = r"""
import json, sys
import numpy as np
from atlasvla_client.envs.demonstrations import write_episode, write_index
out = sys.argv[1]
rng = np.random.default_rng(7)
T, H, W = 4, 16, 12
ee = np.tile(np.eye(4), (T, 1, 1)); ee[:, :3, 3] = rng.uniform(-0.5, 0.5, (T, 3))
arrays = dict(wrist_rgb=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
              depth=rng.uniform(0.05, 1.5, (T, H, W)).astype(np.float32), ee_pose=ee,
              gripper=np.linspace(0, 1, T, dtype=np.float32), joints=rng.normal(size=(T, 7)).astype(np.float32),
              actions=rng.uniform(-0.01, 0.01, (T, 7)).astype(np.float32))
intr = dict(fx=20.0, fy=20.0, cx=6.0, cy=8.0, width=W, height=H)
write_episode(out + "/episode_000000.h5", **arrays, intrinsics=intr,
              hand_to_camera=np.eye(4), instruction="put it in the basket", task="libero_object/t0", seed=11,
              success=False, control_dt=0.05, source="scripted-expert", metadata={"numpy": np.__version__})
np.savez(out + "/expected.npz", **arrays)
assert "torch" not in sys.modules and "atlasvla" not in sys.modules
"""


def test_file_written_in_the_libero_venv_reads_back_in_the_main_venv(libero_python, tmp_path):
    proc = subprocess.run(
        [libero_python, "-c", _WRITE_IN_LIBERO_VENV, str(tmp_path)],
        capture_output=True,
        text=True,
        env=libero_env(),
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    ep = dataset.read_episode(str(tmp_path / "episode_000000.h5"))
    with np.load(tmp_path / "expected.npz") as z:
        np.testing.assert_array_equal(ep.wrist_rgb, z["wrist_rgb"])
        np.testing.assert_allclose(ep.depth, z["depth"], atol=0.0005, rtol=0)
        np.testing.assert_array_equal(ep.actions, z["actions"])
        np.testing.assert_array_equal(ep.ee_pose, z["ee_pose"])
    assert (ep.instruction, ep.seed, ep.success, ep.image_size) == ("put it in the basket", 11, False, (16, 12))
    assert ep.metadata["numpy"].startswith("1.")  # written by the LIBERO venv's numpy 1.26
