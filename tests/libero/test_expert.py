"""The scripted LIBERO expert's ``collect``: one episode of LIBERO-Object task 0 on a new layout (not one of the
official initial states) solves the task and writes a file the training reader accepts; a second run resumes."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from atlasvla.training import dataset
from tests.libero.conftest import ROOT, libero_env

pytestmark = pytest.mark.slow

INSTRUCTION = "pick up the alphabet soup and place it in the basket"


@pytest.fixture(scope="module")
def collected(run_libero, tmp_path_factory):
    out = tmp_path_factory.mktemp("libero-collect")
    proc = run_libero(
        "collect", "--suite", "libero_object", "--tasks", "0", "--per-task", "1", "--out", str(out), "--seed", "7"
    )
    lines = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    return out, lines


def test_one_expert_episode_solves_task_0_and_reads_back(collected):
    out, lines = collected
    assert lines[-1]["event"] == "done" and lines[-1]["written"] == 1
    ep = dataset.read_episode(str(out / "episode_000000.h5"))
    T = ep.num_steps
    assert 40 < T < 280  # solved before the step limit, after a real pick and place
    assert ep.wrist_rgb.shape == (T, 128, 128, 3) and ep.depth.shape == (T, 128, 128)
    assert ep.ee_pose.shape == (T, 4, 4) and ep.actions.shape == (T, 7) and ep.joints.shape == (T, 7)
    assert ep.instruction == INSTRUCTION
    assert ep.success is True and ep.source == "scripted-expert"
    assert ep.control_dt == pytest.approx(0.05)
    assert ep.intrinsics["width"] == ep.intrinsics["height"] == 128
    assert ep.seed == 7 and ep.metadata["layout_seed"] == 7
    # a new layout: apart from every official initial state
    assert ep.metadata["layout_distance_to_official_m"] >= 0.001
    # depth is metric: the wrist camera sees the table tens of centimetres away
    assert 0.02 < float(np.median(ep.depth[0])) < 1.0 and (ep.depth > 0).all()
    # the gripper opened for the approach and closed on the object
    assert ep.actions[0, 6] == 0.0 and ep.actions[-1, 6] == 1.0
    assert ep.gripper[-1] > ep.gripper[0] + 0.1
    # the hand lifted the object: its highest point after the grasp is above the grasp height
    z = ep.ee_pose[:, 2, 3]
    grasp = int(np.argmax(ep.actions[:, 6] > 0.5))
    assert z[grasp:].max() > z[grasp] + 0.05
    index = dataset.load_index(str(out))
    assert index["num_episodes"] == 1 and index["num_successful"] == 1


def test_collect_resumes_and_refuses_to_overwrite(collected, run_libero, libero_python):
    out, _ = collected
    path = out / "episode_000000.h5"
    before = os.stat(path).st_mtime_ns
    proc = run_libero("collect", "--tasks", "0", "--per-task", "1", "--out", str(out), "--seed", "7", "--resume")
    start = json.loads(proc.stdout.splitlines()[0])
    assert start["already_complete"] == 1
    assert os.stat(path).st_mtime_ns == before
    again = subprocess.run(
        [
            libero_python,
            "-m",
            "atlasvla_client.envs.libero",
            "collect",
            "--tasks",
            "0",
            "--per-task",
            "1",
            "--out",
            out,
        ],
        capture_output=True,
        text=True,
        env=libero_env(),
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        timeout=300,
    )
    assert again.returncode == 2 and "--resume" in again.stderr
