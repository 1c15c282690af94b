"""LeRobotDataset v3.0 in and out, in the LeRobot venv (subprocesses; see conftest.py): demonstrations exported and
imported back (exactly through PNG frames, within the codecs' error through video) train exactly as the originals;
an import without depth trains through the depth head; a served episode on the simulated Panda is recorded as it runs
and comes back as training data; and a plain joint-space recording (no AtlasVLA columns) imports with the arm's URDF
and the camera's calibration to the same poses and actions."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
import pytest

from atlasvla.training.dataset import list_episodes, read_episode, read_episode_attrs
from tests.lerobot.conftest import ROOT, lerobot_env
from tests.tooling import ServeProcess

Run = Callable[..., subprocess.CompletedProcess]
SIM = ["--robot.type=atlasvla_panda", "--robot.image_size=64"]
SIM_WORKSPACE = ["--workspace", "0.2", "-0.5", "0.012", "0.8", "0.5", "0.65"]
FIELDS = ("ee_pose", "gripper", "joints", "actions")
ATLASVLA = str(Path(sys.executable).parent / "atlasvla")


def _last_json(proc: subprocess.CompletedProcess) -> Dict:
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two scripted pick-place demonstrations at 128 x 128, uint16 depth (as `atlasvla collect` writes them)."""
    out = tmp_path_factory.mktemp("demos") / "data"
    subprocess.run(
        [ATLASVLA, "collect", "--task", "pick-place", "--episodes", "2", "--out", str(out),
         "--seed", "7", "--image-size", "128", "--no-progress"],
        check=True, cwd=ROOT, capture_output=True, timeout=600,
    )  # fmt: skip
    assert len(list_episodes(str(out))) == 2
    return out


def _train(data: Path, out: Path) -> List[float]:
    """`atlasvla train` for 2 steps from scratch (seeded), the losses it logged."""
    subprocess.run(
        [ATLASVLA, "train", "--data", str(data), "--preset", "tiny", "--out", str(out),
         "--steps", "2", "--batch", "2", "--seed", "0", "--threads", "1", "--no-progress"],
        check=True, cwd=ROOT, capture_output=True, timeout=900,
    )  # fmt: skip
    doc = json.loads((out / "losses.json").read_text())
    return [float(x) for x in doc]


def test_demonstrations_exported_as_png_frames_import_back_exactly_and_train_the_same(
    run_lerobot: Run, demos: Path, tmp_path: Path
):
    root, back = tmp_path / "lerobot", tmp_path / "back"
    exp = _last_json(run_lerobot("export-dataset", str(demos), str(root), "--images", "--repo-id", "local/t"))
    assert exp["episodes"] == 2 and exp["depth"] and not exp["videos"]
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["fps"] == 10
    assert info["features"]["observation.images.wrist_depth"]["info"]["is_depth_map"] is True
    imp = _last_json(run_lerobot("import-dataset", str(root), str(back), "--repo-id", "local/t"))
    assert imp["written"] == [0, 1] and imp["layout"] == "atlasvla" and imp["frames"] == exp["frames"]
    for a_path, b_path in zip(list_episodes(str(demos)), list_episodes(str(back))):
        a, b = read_episode(a_path), read_episode(b_path)
        np.testing.assert_array_equal(a.wrist_rgb, b.wrist_rgb)
        np.testing.assert_array_equal(a.depth, b.depth)  # millimetres, lossless through 16-bit PNG
        for name in FIELDS:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        np.testing.assert_array_equal(a.hand_to_camera, b.hand_to_camera)
        assert a.intrinsics == b.intrinsics and a.instruction == b.instruction
        assert (a.seed, a.success, a.control_dt) == (b.seed, b.success, b.control_dt)
    # the same data: training from either folder, seeded alike, takes the same steps to the same losses
    assert _train(demos, tmp_path / "run-a") == _train(back, tmp_path / "run-b")


def test_video_export_round_trips_within_the_codecs_error(run_lerobot: Run, demos: Path, tmp_path: Path):
    root, back = tmp_path / "lerobot", tmp_path / "back"
    run_lerobot("export-dataset", str(demos), str(root))
    run_lerobot("import-dataset", str(root), str(back))
    rgb_err, depth_err = [], []
    for a_path, b_path in zip(list_episodes(str(demos)), list_episodes(str(back))):
        a, b = read_episode(a_path), read_episode(b_path)
        for name in FIELDS:  # the parquet columns: exact
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        rgb_err.append(np.abs(a.wrist_rgb.astype(np.int16) - b.wrist_rgb.astype(np.int16)))
        depth_err.append(np.abs(a.depth - b.depth)[a.depth > 0])
    rgb = np.concatenate([e.ravel() for e in rgb_err])
    mm = np.concatenate(depth_err) * 1000.0
    print(f"video round trip: RGB mean |err| {rgb.mean():.2f}/255, p99 {np.percentile(rgb, 99):.0f}; "
          f"depth |err| mean {mm.mean():.3f} mm, max {mm.max():.3f} mm")  # fmt: skip
    assert 0 < rgb.mean() < 4.0 and np.percentile(rgb, 99) < 24  # AV1 at LeRobot's default quality: lossy
    # 12-bit log-quantised HEVC (lossless after quantisation: a code is 0.17 % of the depth, 0.8 mm at 0.5 m), back
    # to the files' whole millimetres: within one
    assert mm.max() <= 1.0 + 1e-3


def test_an_import_without_depth_trains_through_the_depth_head(run_lerobot: Run, demos: Path, tmp_path: Path):
    root, back = tmp_path / "lerobot", tmp_path / "back"
    run_lerobot("export-dataset", str(demos), str(root), "--no-depth", "--images")
    info = json.loads((root / "meta" / "info.json").read_text())
    assert "observation.images.wrist_depth" not in info["features"]
    imp = _last_json(run_lerobot("import-dataset", str(root), str(back)))
    assert imp["depth"] is False
    path = list_episodes(str(back))[0]
    assert read_episode_attrs(path)["has_depth"] is False and read_episode(path).depth is None
    from atlasvla.training.loop import load_dataset

    assert all(e.depth is None for e in load_dataset([str(back)]))  # -> has_depth False: the learned depth head
    losses = _train(back, tmp_path / "run")
    assert len(losses) == 2 and all(np.isfinite(losses))


@pytest.fixture(scope="module")
def recording(run_lerobot: Run, server: ServeProcess, tmp_path_factory: pytest.TempPathFactory) -> Dict:
    """Two served episodes of the simulated Panda (64 x 64), recorded into one LeRobotDataset, then imported."""
    tmp = tmp_path_factory.mktemp("recording")
    cal = tmp / "cal.json"
    run_lerobot("sim-calibration", "--out", str(cal), "--image-size", "64")
    root, results = tmp / "rollouts", []
    for seed in (100000, 100001):
        proc = run_lerobot(
            "run", *SIM, f"--robot.seed={seed}", "--calibration", str(cal), *SIM_WORKSPACE, "--target",
            server.target, "--fps", "0", "--max-steps", "40", "--record", str(root),
            "--json", str(tmp / f"{seed}.json"),
        )  # fmt: skip
        results.append(_last_json(proc))
    back = tmp / "back"
    imp = _last_json(run_lerobot("import-dataset", str(root), str(back), "--repo-id", "local/atlasvla-rollouts"))
    return {"root": root, "back": back, "cal": cal, "results": results, "import": imp, "tmp": tmp}


def test_served_episodes_are_recorded_as_they_run_and_come_back_as_training_data(recording: Dict):
    results, back = recording["results"], recording["back"]
    assert [r["recorded_episode"] for r in results] == [0, 1]  # the second run appended to the same dataset
    info = json.loads((recording["root"] / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 2 and info["total_frames"] == sum(r["steps"] for r in results)
    joints = {*(f"panda_joint{i}.pos" for i in range(1, 8)), "gripper.pos"}
    assert set(info["features"]["action.joints"]["names"]) == joints
    for r, path in zip(results, list_episodes(str(back))):
        ep = read_episode(path)
        assert ep.num_steps == r["steps"] and ep.success == r["success"] and ep.seed in (100000, 100001)
        assert ep.instruction == r["instruction"] and ep.depth is not None and ep.depth.max() > 0
        # `action` is the motion the arm executed: the next measured pose follows it within the tracking error
        pos, act = ep.ee_pose[:, :3, 3], ep.actions
        step = np.linalg.norm(pos[1:] - pos[:-1], axis=1)
        miss = np.linalg.norm(pos[:-1] + act[:-1, :3] - pos[1:], axis=1)
        assert step.max() > 0.005 and np.median(miss) < 0.25 * np.median(step) + 1e-3
        assert set(np.unique(act[:, 6])) <= {0.0, 1.0}


def test_a_joint_space_recording_imports_with_the_urdf_and_calibration_to_the_same_poses(
    lerobot_python: str, run_lerobot: Run, recording: Dict
):
    tmp = recording["tmp"]
    plain = tmp / "plain"
    # a plain LeRobot recording of the same episodes: joint positions as state and action, the camera, no AtlasVLA
    # columns (as `lerobot-record` writes for an arm with a wrist camera)
    code = f"""
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
src = LeRobotDataset("local/atlasvla-rollouts", root={str(recording["root"])!r}, return_uint8=True)
names = src.meta.features["action.joints"]["names"]
feats = {{"observation.images.wrist": src.meta.features["observation.images.wrist"] | {{"dtype": "image"}},
         "observation.state": {{"dtype": "float32", "shape": (len(names),), "names": names}},
         "action": {{"dtype": "float32", "shape": (len(names),), "names": names}}}}
feats["observation.images.wrist"].pop("info", None)
dst = LeRobotDataset.create("local/plain", fps=src.meta.fps, features=feats, root={str(plain)!r}, use_videos=False)
table = src.hf_dataset.with_format("numpy")
for e in range(src.meta.total_episodes):
    m = src.meta.episodes[e]
    for i in range(m["dataset_from_index"], m["dataset_to_index"]):
        item, row = src[i], table[i]
        joints = row["observation.state"][:-1]
        grip = 100.0 * (1.0 - row["observation.state"][-1])  # the sim's gripper: 100 open, 0 closed
        state = dict(zip([n for n in names if n != "gripper.pos"], np.rad2deg(joints)))
        state["gripper.pos"] = grip
        dst.add_frame({{"observation.images.wrist": item["observation.images.wrist"].numpy().transpose(1, 2, 0),
                       "observation.state": np.array([state[n] for n in names], np.float32),
                       "action": row["action.joints"].astype(np.float32), "task": item["task"]}})
    dst.save_episode()
dst.finalize()
print("ok")
"""
    subprocess.run([lerobot_python, "-c", code], check=True, env=lerobot_env(), capture_output=True, timeout=600)
    from atlasvla_client.envs.lerobot.sim import panda_urdf_path

    out = tmp / "plain-back"
    imp = _last_json(
        run_lerobot(
            "import-dataset",
            str(plain),
            str(out),
            "--repo-id",
            "local/plain",
            "--calibration",
            str(recording["cal"]),
            "--urdf",
            panda_urdf_path(),
            "--depth",
            "none",
        )  # fmt: skip
    )
    assert imp["layout"] == "joint-space" and imp["written"] == [0, 1]
    for a_path, b_path in zip(list_episodes(str(recording["back"])), list_episodes(str(out))):
        a, b = read_episode(a_path), read_episode(b_path)
        assert a.num_steps == b.num_steps and b.depth is None
        np.testing.assert_allclose(b.ee_pose, a.ee_pose, atol=1e-5)  # FK of float32 degrees
        np.testing.assert_allclose(b.gripper, a.gripper, atol=1e-6)
        np.testing.assert_allclose(b.actions, a.actions, atol=1e-4)
        np.testing.assert_array_equal(b.wrist_rgb, a.wrist_rgb)
        assert b.intrinsics == a.intrinsics
        np.testing.assert_allclose(b.hand_to_camera, a.hand_to_camera, atol=1e-12)
