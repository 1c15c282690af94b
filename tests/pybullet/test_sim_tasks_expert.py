"""Tasks and scripted experts: success rates, success judged from simulator state, memory demands."""

from __future__ import annotations

import numpy as np
import pytest

from atlasvla_client.envs.pybullet.env import TABLE_Z
from atlasvla_client.envs.pybullet.expert import ScriptedExpert, run_expert_episode
from atlasvla_client.envs.pybullet.tasks import TASKS, make_task, task_names

TASK_NAMES = ["pick-place", "pick-place-order", "return-to-start"]


def test_registry():
    assert task_names() == sorted(TASK_NAMES)
    for name in TASK_NAMES:
        t = make_task(name)
        assert t.name == name and t.max_steps > 0
    with pytest.raises(ValueError):
        make_task("nope")


@pytest.mark.slow
@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_success_rate_20_seeds(make_env, task):
    env = make_env(task, image_size=64, render_wrist=False)  # success needs no rendering
    results = [run_expert_episode(env, task, seed)[:2] for seed in range(20)]
    rate = np.mean([ok for ok, _ in results])
    steps = [n for _, n in results]
    assert rate >= 0.9, f"{task}: expert success {rate:.2f}"
    assert max(steps) <= TASKS[task].max_steps
    print(f"{task}: success {rate:.2f}, steps mean {np.mean(steps):.1f} max {max(steps)}")


def test_expert_rendered_episode_and_demos_differ(make_env):
    env = make_env("pick-place", image_size=128)
    frames = []
    ok, steps, obs = run_expert_episode(env, "pick-place", 11, on_step=lambda o, a: frames.append((o, a)))
    assert ok and steps == len(frames)
    assert frames[0][0]["rgb"].shape == (128, 128, 3) and obs["rgb"].shape == (128, 128, 3)
    acts = np.stack([a for _, a in frames])
    assert acts.dtype == np.float32 and acts.shape == (steps, 7)
    assert set(np.unique(acts[:, 6])) <= {0.0, 1.0}
    assert np.all(np.abs(acts[:, :3]) <= env.max_translation_step + 1e-6)
    assert np.all(np.linalg.norm(acts[:, 3:6], axis=1) <= env.max_rotation_step + 1e-6)
    # same seed -> same demo; the seed's noise makes another seed's demo differ
    env2 = make_env("pick-place", image_size=128, render_wrist=False)
    acts2 = []
    run_expert_episode(env2, "pick-place", 11, on_step=lambda o, a: acts2.append(a))
    np.testing.assert_allclose(np.stack(acts2), acts, atol=1e-6)
    # the same layout with another expert seed: a different demonstration that still succeeds
    obs = env2.reset(11)
    other = ScriptedExpert(12)
    other.reset(obs)
    acts3 = []
    while not obs["success"] and len(acts3) < env2.task.max_steps:
        acts3.append(other.act(obs))
        obs = env2.step(acts3[-1])
    assert obs["success"]
    n = min(len(acts3), steps)
    assert np.abs(np.stack(acts3[:n]) - acts[:n]).max() > 0.005


def test_pick_place_success_only_from_state(make_env):
    env = make_env("pick-place", image_size=64, render_wrist=False)
    obs = env.reset(2)
    assert not obs["success"]
    tray = env.object_position("tray")
    P = env.bullet
    P.resetBasePositionAndOrientation(env.objects["cube"], [tray[0], tray[1], TABLE_Z + 0.06], [0, 0, 0, 1])
    for _ in range(3):
        obs = env.step([0, 0, 0.0, 0, 0, 0, 0])
    assert obs["success"], "a cube resting in the tray is a success"
    # on the table beside the tray: no success
    P.resetBasePositionAndOrientation(env.objects["cube"], [tray[0] + 0.2, tray[1], TABLE_Z + 0.03], [0, 0, 0, 1])
    obs = env.step([0, 0, 0, 0, 0, 0, 0])
    assert not obs["success"]


def test_order_task_instruction_and_wrong_order_fails(make_env):
    env = make_env("pick-place-order", image_size=64, render_wrist=False)
    firsts = set()
    for seed in range(8):
        obs = env.reset(seed)
        order = obs["state"]["task"]["order"]
        c0, c1 = (n.replace("_cube", "") for n in order)
        assert obs["instruction"] == f"put the {c0} cube in the tray, then the {c1} cube"
        firsts.add(c0)
    assert len(firsts) > 1, "order and colours are randomised"
    # the expert doing it in the wrong order: both cubes end in the tray, but no success
    obs = env.reset(3)
    expert = ScriptedExpert(3)
    expert.reset(obs)
    expert.plan = expert.plan[2:] + expert.plan[:2]
    steps = 0
    while not env.task.failed(env) and steps < env.task.max_steps:
        obs = env.step(expert.act(obs))
        steps += 1
    assert env.task.failed(env) and not obs["success"]
    assert obs["state"]["task"]["entered"][0] == env.task.info["order"][1]


def test_return_to_start_needs_the_start_pose(make_env):
    env = make_env("return-to-start", image_size=64, render_wrist=False)
    starts = []
    for seed in range(4):
        obs = env.reset(seed)
        start = obs["state"]["task"]["start_position"]
        np.testing.assert_allclose(obs["ee_pose"][:3, 3], start, atol=2e-3)
        starts.append(start)
        assert not obs["success"], "not holding the cube at the start"
        assert env.visible_pixels("cube") > 10, "the cube is in the first wrist frame (64 px)"
        cube = obs["state"]["objects"]["cube"]["position"]
        assert np.linalg.norm(cube[:2] - start[:2]) > 0.1, "the start is not simply above the cube"
    assert np.ptp(np.stack(starts), axis=0).max() > 0.03, "start poses are randomised"


def test_return_to_start_records_whether_the_cube_was_lifted_and_how_close_it_came(make_env):
    env = make_env("return-to-start", image_size=64, render_wrist=False)
    obs = env.reset(3)
    assert obs["state"]["task"]["lifted"] is False and obs["state"]["task"]["closest_held_m"] is None
    for _ in range(5):  # holding still: nothing lifted
        obs = env.step(np.zeros(7, np.float32))
    assert obs["state"]["task"]["lifted"] is False and obs["state"]["task"]["closest_held_m"] is None
    ok, _, obs = run_expert_episode(env, "return-to-start", 3)
    st = obs["state"]["task"]
    assert ok and st["lifted"] is True
    assert st["closest_held_m"] < make_task("return-to-start").tolerance
    d_now = np.linalg.norm(obs["ee_pose"][:3, 3] - st["start_position"])
    assert st["closest_held_m"] <= d_now + 1e-9


@pytest.mark.parametrize("task", ["pick-place", "pick-place-order"])
def test_container_leaves_the_wrist_view(make_env, task):
    """The tray is in the first wrist frame and out of view once the arm is over the (first) cube."""
    env = make_env(task, image_size=64, render_wrist=False)
    for seed in range(4):
        obs = env.reset(seed)
        first = obs["state"]["task"]["targets"][0]
        assert env.visible_pixels("tray") > 50
        assert env.visible_pixels(first) > 0
        expert = ScriptedExpert(seed)
        expert.reset(obs)
        while not (expert.sub == 0 and expert.phase == 1):
            obs = env.step(expert.act(obs))
        assert env.visible_pixels("tray") == 0, f"seed {seed}: tray still visible over the cube"
        assert env.visible_pixels(first) > 50


def test_dart_perturbation_drifts_only_the_open_gripper_window_and_is_seeded():
    from atlasvla_client.envs.pybullet.expert import ApproachPerturbation

    p, q = ApproachPerturbation(5, sigma_m=0.02), ApproachPerturbation(5, sigma_m=0.02)
    assert p.active and 0 <= p.start < 15 and 3 <= p.stop - p.start <= 10
    open_a = np.array([0.01, -0.01, -0.02, 0, 0, 0, 0.0], np.float32)
    closed_a = open_a.copy()
    closed_a[6] = 1.0
    for t in range(p.stop + 3):
        a = open_a.copy()
        out = p.apply(t, a)
        np.testing.assert_array_equal(a, open_a)  # the recorded action is untouched
        np.testing.assert_array_equal(out, q.apply(t, open_a))  # same seed, same drift
        if p.start <= t < p.stop:
            assert np.abs(out[:2] - a[:2]).max() > 0 and np.array_equal(out[2:], a[2:])
        else:
            np.testing.assert_array_equal(out, a)
    assert np.array_equal(ApproachPerturbation(5, 0.02).apply(p.start, closed_a), closed_a)  # never while grasping
    assert not ApproachPerturbation(5, 0.02, prob=0.0).active


@pytest.mark.slow
def test_the_expert_recovers_from_dart_drift_and_records_its_clean_actions(make_env):
    from atlasvla_client.envs.pybullet.expert import ApproachPerturbation

    env = make_env("pick-place", image_size=64, render_wrist=False)

    def rollout(seed, perturb):
        rec = []
        success, _, _ = run_expert_episode(
            env, "pick-place", seed, on_step=lambda o, a: rec.append((o["ee_pose"][:3, 3].copy(), a)), perturb=perturb
        )
        moved = np.array([rec[t + 1][0] - rec[t][0] for t in range(len(rec) - 1)])[:, :2]
        cmd = np.array([a[:2] for _, a in rec[:-1]])
        return success, np.abs(np.cumsum(moved - cmd, 0)).max()  # executed vs recorded, accumulated (m)

    pushed = [rollout(seed, ApproachPerturbation(seed, sigma_m=0.012)) for seed in range(10)]
    plain = [rollout(seed, None)[1] for seed in range(6)]
    assert np.mean([ok for ok, _ in pushed]) >= 0.9
    # the arm really was pushed off the path its recorded actions describe (IK lag alone: ~1.4 cm)
    assert np.median([g for _, g in pushed]) > np.median(plain) + 0.01
