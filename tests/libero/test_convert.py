"""``convert``: a demonstration file in LIBERO's official layout (written here with LIBERO's own API, as its
``create_dataset.py`` does: flat MuJoCo states before each OSC_POSE action, ``obs/ee_pos`` = ``robot0_eef_pos``,
``problem_info`` / ``env_args`` / ``bddl_file_name`` attributes) becomes episodes of the project's schema whose
replayed frames match the recording: same frame count, ee position within 1 mm, metric depth, the simulator's
intrinsics, and actions that map back onto the recorded OSC_POSE inputs."""

from __future__ import annotations

import json
import subprocess

import h5py
import numpy as np
import pytest

from atlasvla.training import dataset
from tests.libero.conftest import ROOT, libero_env

pytestmark = pytest.mark.slow(seconds=31)

#: Writes OUT/official.hdf5 (two demos of LIBERO-Object task 0) and OUT/truth.json with the raw simulator's
#: intrinsics (robosuite's camera_utils) and robot base pose. Runs in the LIBERO venv. Like LIBERO's
#: create_dataset.py, the observations stored with a state are read from that state (robosuite's step returns
#: observables one physics substep older than the state it ends in).
_MAKE_OFFICIAL_FILE = r"""
import json, os, sys
os.environ.setdefault("MUJOCO_GL", "egl")
import h5py
import numpy as np
import robosuite.utils.transform_utils as T
from libero.libero import benchmark
from libero.libero.envs import OffScreenRenderEnv
from libero.libero.envs.bddl_utils import get_problem_info
from robosuite.utils import camera_utils

out = sys.argv[1]
suite = benchmark.get_benchmark_dict()["libero_object"]()
bddl = suite.get_task_bddl_file_path(0)
kwargs = dict(bddl_file_name=bddl, camera_names=["agentview", "robot0_eye_in_hand"], camera_heights=128,
              camera_widths=128)
env = OffScreenRenderEnv(**kwargs)
env.seed(0)
init = suite.get_task_init_states(0)
sim_info = {}
with h5py.File(os.path.join(out, "official.hdf5"), "w") as f:
    grp = f.create_group("data")
    info = get_problem_info(bddl)
    grp.attrs["env_name"] = info["problem_name"]
    grp.attrs["problem_info"] = json.dumps(info)
    grp.attrs["macros_image_convention"] = "opengl"
    grp.attrs["bddl_file_name"] = bddl
    grp.attrs["bddl_file_content"] = open(bddl).read()
    grp.attrs["env_args"] = json.dumps(dict(type=1, env_name=info["problem_name"], problem_name=info["problem_name"],
                                            bddl_file=bddl, env_kwargs=dict(kwargs, control_freq=20)))
    total = 0
    for n, (init_index, steps) in enumerate(((1, 24), (2, 9))):
        env.reset()
        obs = env.set_init_state(init[init_index])
        rec = {k: [] for k in ("states", "actions", "ee_pos", "ee_ori", "gripper_states", "joint_states",
                               "agentview_rgb", "eye_in_hand_rgb")}
        for j in range(steps):
            # down and sideways, a little yaw, the gripper closing in the second half
            a = np.array([0.3, -0.2, -0.5, 0.0, 0.0, 0.2 if j < 8 else 0.0, 1.0 if j > steps // 2 else -1.0])
            state = env.get_sim_state()
            obs = env.regenerate_obs_from_state(state)  # as create_dataset.py: observations of the state itself
            rec["states"].append(state)
            rec["actions"].append(a)
            rec["ee_pos"].append(obs["robot0_eef_pos"])
            rec["ee_ori"].append(T.quat2axisangle(obs["robot0_eef_quat"]))
            rec["gripper_states"].append(obs["robot0_gripper_qpos"])
            rec["joint_states"].append(obs["robot0_joint_pos"])
            rec["agentview_rgb"].append(obs["agentview_image"])
            rec["eye_in_hand_rgb"].append(obs["robot0_eye_in_hand_image"])
            obs, reward, done, _ = env.step(a)
        demo = grp.create_group(f"demo_{n}")
        og = demo.create_group("obs")
        for k in ("ee_pos", "ee_ori", "gripper_states", "joint_states", "agentview_rgb", "eye_in_hand_rgb"):
            og.create_dataset(k, data=np.stack(rec[k]))
        og.create_dataset("ee_states", data=np.concatenate([og["ee_pos"][()], og["ee_ori"][()]], 1))
        demo.create_dataset("actions", data=np.stack(rec["actions"]))
        demo.create_dataset("states", data=np.stack(rec["states"]))
        demo.create_dataset("robot_states", data=np.concatenate([og["gripper_states"][()], og["ee_pos"][()]], 1))
        dones = np.zeros(steps, np.uint8); dones[-1] = 1
        demo.create_dataset("rewards", data=dones.copy())
        demo.create_dataset("dones", data=dones)
        demo.attrs["num_samples"] = steps
        demo.attrs["model_file"] = env.env.sim.model.get_xml()
        demo.attrs["init_state"] = rec["states"][0]
        total += steps
    grp.attrs["num_demos"] = 2
    grp.attrs["total"] = total
    sim = env.env.sim
    K = camera_utils.get_camera_intrinsic_matrix(sim, "robot0_eye_in_hand", 128, 128)
    root = sim.model.body_name2id(env.env.robots[0].robot_model.root_body)
    base = np.eye(4); base[:3, :3] = sim.data.body_xmat[root].reshape(3, 3); base[:3, 3] = sim.data.body_xpos[root]
    json.dump(dict(K=K.tolist(), base_pose=base.tolist(), instruction=info["language_instruction"]),
              open(os.path.join(out, "truth.json"), "w"))
env.close()
"""


@pytest.fixture(scope="module")
def converted(libero_python, run_libero, tmp_path_factory):
    src = tmp_path_factory.mktemp("libero-official")
    proc = subprocess.run(
        [libero_python, "-c", _MAKE_OFFICIAL_FILE, str(src)],
        capture_output=True,
        text=True,
        env=libero_env(),
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path_factory.mktemp("libero-converted")
    run = run_libero("convert", str(src / "official.hdf5"), "--out", str(out), "--first-index", "10")
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    truth = json.loads((src / "truth.json").read_text())
    return src, out, summary, truth


def test_every_demo_becomes_an_episode_with_its_frame_count(converted):
    src, out, summary, truth = converted
    assert summary["converted"] == 2 and (summary["suite"], summary["task_id"]) == ("libero_object", 0)
    paths = dataset.list_episodes(str(out))
    assert [p.rsplit("/", 1)[1] for p in paths] == ["episode_000010.h5", "episode_000011.h5"]
    with h5py.File(src / "official.hdf5", "r") as f:
        lengths = [f[f"data/demo_{n}/actions"].shape[0] for n in (0, 1)]
    for path, T in zip(paths, lengths):
        ep = dataset.read_episode(path)
        assert ep.num_steps == T and ep.wrist_rgb.shape == (T, 128, 128, 3) and ep.depth.shape == (T, 128, 128)
        assert ep.instruction == truth["instruction"]
        assert isinstance(ep.success, bool) and ep.source == "libero-demonstration"
        assert ep.metadata["demo"] == f"demo_{ep.seed}"


def test_replayed_ee_pose_matches_the_recorded_eef_pos(converted):
    src, out, _, truth = converted
    base = np.asarray(truth["base_pose"])
    with h5py.File(src / "official.hdf5", "r") as f:
        for n in (0, 1):
            recorded = f[f"data/demo_{n}/obs/ee_pos"][()]
            ep = dataset.read_episode(str(out / f"episode_{10 + n:06d}.h5"))
            world = np.einsum("ij,tjk->tik", base, ep.ee_pose)[:, :3, 3]
            err = np.linalg.norm(world - recorded, axis=1)
            assert err.max() < 0.001, f"demo_{n}: replayed ee position off by up to {err.max() * 1000:.2f} mm"
            # the hand did move over the demonstration, so matching is not trivial
            assert np.linalg.norm(recorded[-1] - recorded[0]) > 0.01


def test_depth_is_metric_and_intrinsics_are_the_simulators(converted):
    _, out, _, truth = converted
    ep = dataset.read_episode(str(out / "episode_000010.h5"))
    K = np.asarray(truth["K"])
    assert ep.intrinsics == pytest.approx(dict(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=128, height=128))
    # the wrist camera looks down at the table from tens of centimetres: no normalised [0, 1] depth, no far plane
    med = np.median(ep.depth, axis=(1, 2))
    assert (ep.depth > 0.01).all() and (ep.depth < 2.0).all()
    assert 0.05 < med.min() and med.max() < 1.0
    # the hand moves down during the demonstration: the view gets closer
    assert med[-1] < med[0] - 0.02
    # T_h2e is a rigid camera mount a few centimetres from the grip site
    R = ep.hand_to_camera[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert 0.02 < np.linalg.norm(ep.hand_to_camera[:3, 3]) < 0.2


def test_actions_map_back_onto_the_recorded_osc_inputs(converted):
    src, out, _, _ = converted
    with h5py.File(src / "official.hdf5", "r") as f:
        osc = f["data/demo_0/actions"][()]
    ep = dataset.read_episode(str(out / "episode_000010.h5"))
    np.testing.assert_array_equal(ep.actions[:, 6], (osc[:, 6] > 0).astype(np.float32))
    # translation: one scale per axis, the sign of the input, metres of the order of a centimetre per step
    scale = ep.actions[:, :3] / osc[:, :3]
    assert np.allclose(scale, scale[0], rtol=1e-5) and 0.005 < scale[0, 0] < 0.03
    assert np.allclose(ep.actions[:, 3:5], 0.0) and (np.sign(ep.actions[:8, 5]) == 1).all()
    # the measured motion follows the converted commands: lag of a step or two, of the same size
    check = ep.metadata["action_check"]
    assert min(check["rms_diff_by_lag_m"]) < 0.5 * check["converted_rms_m"]


def test_convert_refuses_to_overwrite_and_resumes(converted, run_libero, libero_python):
    src, out, _, _ = converted
    cmd = [libero_python, "-m", "atlasvla_client.envs.libero", "convert", src / "official.hdf5", "--out", out]
    proc = subprocess.run(
        [*cmd, "--first-index", "10"],
        capture_output=True,
        text=True,
        env=libero_env(),
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        timeout=300,
    )
    assert proc.returncode == 2 and "--resume" in proc.stderr
    again = run_libero("convert", str(src / "official.hdf5"), "--out", str(out), "--first-index", "10", "--resume")
    summary = json.loads(again.stdout.strip().splitlines()[-1])
    assert (summary["converted"], summary["skipped"]) == (0, 2)
