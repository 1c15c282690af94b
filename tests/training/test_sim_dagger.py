"""On-policy (DAgger) data: the follow-mode expert labels states a policy visits without undoing the
policy's progress, and `atlasvla collect --policy` writes those episodes (real simulator, a real
checkpoint the test saves, the real CLI)."""

from __future__ import annotations

import numpy as np
import pytest

from atlasvla_client.envs.pybullet.expert import ScriptedExpert, run_expert_episode

TASK_NAMES = ["pick-place", "pick-place-order", "return-to-start"]


def _expert(env, seed, follow):
    return ScriptedExpert(
        seed=seed, max_translation=env.max_translation_step, max_rotation=env.max_rotation_step, follow=follow
    )


def _drive_until(env, task, seed, stop):
    """The plain expert drives from the reset until ``stop(obs)``; returns that observation."""
    obs = env.reset(seed, task=task)
    ex = _expert(env, seed, follow=False)
    ex.reset(obs)
    for _ in range(env.task.max_steps):
        if stop(obs):
            return obs
        obs = env.step(ex.act(obs))
    raise AssertionError("the expert never reached the state")


def test_follow_expert_lifts_a_cube_it_did_not_grasp(make_env):
    env = make_env("pick-place", image_size=64, render_wrist=False)
    obs = _drive_until(env, "pick-place", 3, lambda o: o["state"]["held"].get("cube", False))
    z = obs["ee_pose"][2, 3]
    follow, plain = _expert(env, 3, True), _expert(env, 3, False)
    for ex in (follow, plain):
        ex.reset(obs)
    a_follow, a_plain = follow.act(obs), plain.act(obs)
    # a fresh follow-mode expert sees the held cube and keeps it (close, lift) ...
    assert a_follow[6] == 1.0 and a_follow[2] >= 0.0 and follow.phase == 3
    # ... where the plain expert, whose plan starts at the approach, would open the gripper
    assert a_plain[6] == 0.0
    obs = env.step(a_follow)
    assert obs["state"]["held"]["cube"] and obs["ee_pose"][2, 3] >= z - 1e-3


def test_follow_expert_does_not_repick_a_delivered_cube(make_env):
    env = make_env("pick-place", image_size=64, render_wrist=False)
    ok, _, obs = run_expert_episode(env, "pick-place", 5)
    assert ok
    follow, plain = _expert(env, 5, True), _expert(env, 5, False)
    for ex in (follow, plain):
        ex.reset(obs)
    a_follow, a_plain = follow.act(obs), plain.act(obs)
    assert follow.done and np.linalg.norm(a_follow[:3]) < 0.005  # the task is done: hold still
    assert not plain.done and np.linalg.norm(a_plain[:3]) > 0.01  # the plain plan goes for the cube again


@pytest.mark.slow
@pytest.mark.parametrize("task", TASK_NAMES)
def test_follow_expert_still_solves_each_task_when_it_drives(make_env, task):
    env = make_env(task, image_size=64, render_wrist=False)
    wins = 0
    for seed in range(3):
        obs = env.reset(seed, task=task)
        ex = _expert(env, seed, follow=True)
        ex.reset(obs)
        for _ in range(env.task.max_steps):
            obs = env.step(ex.act(obs))
            if obs["success"] or env.task.failed(env):
                break
        wins += bool(obs["success"])
    assert wins == 3, f"{task}: follow-mode expert solved {wins}/3"


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch = pytest.importorskip("torch")
    from atlasvla.model.policy import AtlasPolicy

    torch.manual_seed(0)
    return str(AtlasPolicy.from_preset("tiny", seed=0).save(tmp_path_factory.mktemp("ck") / "tiny"))


@pytest.mark.slow
def test_on_policy_collect_records_the_experts_labels_of_the_policys_states(
    tiny_checkpoint, tmp_path, make_env, capsys
):
    from atlasvla.cli import main
    from atlasvla.training.dataset import SOURCE_DAGGER, list_episodes, read_episode
    from atlasvla.training.loop import load_dataset

    out = str(tmp_path / "dagger")
    argv = [
        "collect",
        "--task",
        "return-to-start",
        "--episodes",
        "2",
        "--out",
        out,
        "--seed",
        "40",
        "--image-size",
        "128",
        "--max-steps",
        "12",
        "--policy",
        tiny_checkpoint,
        "--no-progress",
    ]
    assert main(argv) == 0
    capsys.readouterr()
    paths = list_episodes(out)
    assert len(paths) == 2
    env = make_env("return-to-start", image_size=128, render_wrist=False)
    for i, p in enumerate(paths):
        ep = read_episode(p)
        assert ep.actions is not None and ep.ee_pose is not None
        # an untrained policy fails, and the episode is written anyway, as on-policy data
        assert ep.source == SOURCE_DAGGER and not ep.success and ep.num_steps == 12 and ep.seed == 40 + i
        assert ep.metadata["policy"] == tiny_checkpoint and ep.metadata["open_loop_steps"] == 8
        # the first label is the expert's own first action (same reset, same seed) ...
        demo: list[np.ndarray] = []
        run_expert_episode(env, "return-to-start", 40 + i, max_steps=1, on_step=lambda o, a, sink=demo: sink.append(a))
        np.testing.assert_allclose(ep.actions[0], demo[0], atol=1e-6)
        # ... but the policy drove: the recorded motion is not what the labels say
        dp = np.diff(ep.ee_pose[:, :3, 3], axis=0)
        assert np.median(np.linalg.norm(dp - ep.actions[:-1, :3], axis=1)) > 0.003
        assert ep.metadata["label_gap_translation_m"] > 0.003
    # training keeps failed on-policy episodes (their actions are labels), not failed demonstrations
    assert list_episodes(out, success_only=True) == []
    assert len(load_dataset([out])) == 2


def test_collect_refuses_a_policy_that_is_not_a_checkpoint(tmp_path, capsys):
    from atlasvla.cli import main

    rc = main(
        [
            "collect",
            "--task",
            "pick-place",
            "--episodes",
            "1",
            "--out",
            str(tmp_path / "d"),
            "--policy",
            str(tmp_path / "nothing-here"),
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "nothing-here" in err and "is not a checkpoint" in err and "Traceback" not in err
    assert not list((tmp_path / "d").glob("episode_*.h5"))


def test_follow_expert_realigns_a_low_hand_beside_the_cube_without_backing_up(make_env):
    from atlasvla_client.envs.pybullet.env import DOWN

    env = make_env("pick-place", image_size=64, render_wrist=False)
    obs = env.reset(8, task="pick-place")
    c = obs["state"]["objects"]["cube"]["position"]
    env.teleport_ee(np.array([c[0] + 0.03, c[1], c[2] + 0.05]), DOWN)  # 3 cm beside it, just over its top
    obs = env.observe()
    follow, plain = _expert(env, 8, True), _expert(env, 8, False)
    for ex in (follow, plain):
        ex.reset(obs)
    a_follow, a_plain = follow.act(obs), plain.act(obs)
    assert a_plain[2] > 0.01  # the plain expert backs up to its approach height ...
    assert abs(a_follow[2]) < 0.006  # ... the follow-mode label stays low
    assert a_follow[0] < -0.01 and a_follow[6] == 0.0  # and moves over the cube, gripper open


def _snapshot(env, obs):
    return np.concatenate([obs["ee_pose"][:3].ravel(), obs["joints"], obs["state"]["objects"]["cube"]["position"]])


def test_a_lookahead_leaves_the_episode_as_it_was(make_env):
    from atlasvla_client.envs.pybullet.expert import expert_plan

    env, twin = make_env("pick-place", image_size=64), make_env("pick-place", image_size=64)
    obs, obs_twin = env.reset(11, task="pick-place"), twin.reset(11, task="pick-place")
    ex, ex_twin = _expert(env, 11, True), _expert(twin, 11, True)
    ex.reset(obs)
    ex_twin.reset(obs_twin)
    for _ in range(6):  # the approach: only the cube's rest on the table differs (solver warm start), by microns
        before = (env.step_count, len(env.render_times), env.task.state())
        plan = expert_plan(env, ex, obs, 16)
        assert (env.step_count, len(env.render_times), env.task.state()) == before
        a = ex.act(obs)
        np.testing.assert_array_equal(plan[0], a)  # the plan starts with what the expert then does
        obs, obs_twin = env.step(a), twin.step(ex_twin.act(obs_twin))
        np.testing.assert_allclose(_snapshot(env, obs), _snapshot(twin, obs_twin), atol=1e-4)
    assert obs["rgb"] is not None  # rendering is back on after the lookahead


def test_the_experts_plan_is_the_chunk_its_own_rollout_records(make_env):
    from atlasvla_client.envs.pybullet.expert import expert_plan

    env = make_env("pick-place", image_size=64, render_wrist=False)
    rec: list[np.ndarray] = []
    run_expert_episode(env, "pick-place", 12, max_steps=16, on_step=lambda o, a: rec.append(a))
    obs = env.reset(12, task="pick-place")
    ex = _expert(env, 12, False)
    ex.reset(obs)
    np.testing.assert_allclose(expert_plan(env, ex, obs, 16), np.stack(rec), atol=1e-7)
    # a plan that reaches the end of the task holds still with the last gripper command
    ok, _, done = run_expert_episode(env, "pick-place", 12)
    assert ok
    fin = _expert(env, 12, True)
    fin.reset(done)
    tail = expert_plan(env, fin, done, 4)
    assert np.abs(tail[:, :3]).max() < 0.005 and np.all(tail[:, 6] == tail[0, 6])


@pytest.mark.slow
def test_chunk_labels_record_the_experts_own_plan_from_every_visited_state(tiny_checkpoint, tmp_path, capsys):
    from atlasvla.cli import main
    from atlasvla.model.checkpoint import read_config
    from atlasvla.training.dataset import read_episode

    out = str(tmp_path / "dagger")
    argv = ["collect", "--task", "pick-place", "--episodes", "1", "--out", out, "--seed", "50", "--image-size", "128"]
    argv += ["--max-steps", "10", "--policy", tiny_checkpoint, "--chunk-labels", "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()
    ep = read_episode(out + "/episode_000000.h5")
    K = read_config(tiny_checkpoint)[0].chunk_len
    assert ep.action_chunks is not None and ep.action_chunks.shape == (10, K, 7)
    assert ep.metadata["chunk_labels"] == K
    np.testing.assert_array_equal(ep.action_chunks[:, 0], ep.actions)  # each plan starts with the state's label
    # the plan from step t is the expert's own path, not the labels of the states the policy went on to visit
    assert np.abs(ep.action_chunks[0, 1:4] - ep.actions[1:4]).max() > 1e-3


def test_chunk_labels_without_a_policy_are_refused(tmp_path, capsys):
    from atlasvla.cli import main

    argv = ["collect", "--task", "pick-place", "--episodes", "1", "--out", str(tmp_path / "d"), "--chunk-labels"]
    rc = main(argv + ["--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--chunk-labels" in err and "--policy" in err
