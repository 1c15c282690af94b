"""Oracle-subgoal diagnostic: is a checkpoint's closed-loop failure in its subgoal read-out or in its DiT?

For each checkpoint, runs the same layouts of a task (`--task`, default pick-place; pick-place-order
works too) twice in the simulator, in-process:
  learned  the policy as served (its subgoal head feeds the denoiser, config `subgoal_cond`)
  oracle   the subgoal head's output replaced, at every query, by the TRUE next subgoal from the
           simulator's privileged state (the current target cube's grasp point until it is held,
           then the release point over the tray, as offsets from the hand in units of
           subgoal_scale_m, the same quantity `training.subgoal_targets` regresses; the current
           target is the first cube of the task's order that has not entered the tray yet)
If oracle >> learned, the read-out is what fails; if oracle ~ learned, the DiT does not act on its goal.
A diagnostic only (it uses privileged state): never a way to run a policy.

Also records, per episode, where the hand was when the gripper first closed, relative to the first target
cube (cm), and which cubes entered the tray in which order.

    python benchmarks/bench_oracle_subgoal.py --checkpoint runs/a --checkpoint runs/b --episodes 20 --seed 100000
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

RELEASE_HEIGHT_M = 0.10  # the nominal expert's release height above the table (sim.expert: release_h)
GRASP_DZ_M = -0.004  # the nominal expert's grasp height relative to the cube centre (sim.expert: grasp_dz)


def _current_target(task) -> str:
    """The first cube of the task's order that has not entered the tray (pick-place: "cube")."""
    done = task.info.get("entered", [])
    todo = [c for c in task.info["targets"] if c not in done]
    return todo[0] if todo else task.info["targets"][-1]


def _run(checkpoint: str, mode: str, seeds: list[int], image_size: int, task: str = "pick-place") -> list[dict]:
    from atlasvla.model.policy import AtlasPolicy
    from atlasvla.training.local_client import LocalPolicyClient
    from atlasvla_client.envs.pybullet.bridge import run_episode
    from atlasvla_client.envs.pybullet.env import PandaTabletopEnv
    from atlasvla_client.envs.pybullet.tasks import TABLE_Z
    from atlasvla_client.executor import ActionChunkExecutor

    pol = AtlasPolicy.from_checkpoint(checkpoint)
    m = pol.model
    if not m.cfg.subgoal_cond:
        raise SystemExit(f"{checkpoint}: config subgoal_cond is off, there is no subgoal to replace")
    out = []
    with PandaTabletopEnv(image_size=image_size, on_slow_render="warn") as env:
        if mode == "oracle":

            def oracle(cond):
                p = env.ee_pose()[:3, 3]
                cube = _current_target(env.task)
                if env.privileged_state()["held"][cube]:
                    t = env.object_position("tray")
                    g = np.array([t[0], t[1], TABLE_Z + RELEASE_HEIGHT_M])
                else:
                    g = env.object_position(cube) + np.array([0.0, 0.0, GRASP_DZ_M])
                o = torch.tensor((g - p) / m.cfg.subgoal_scale_m, dtype=torch.float32)[None]
                return o.expand(cond.ego.shape[0], 3)

            m.goal_condition = oracle  # this process's own policy object only
        client = LocalPolicyClient(pol)
        for s in seeds:
            log = []
            first: list[str] = []

            def on_step(t, obs, a, first=first, log=log):
                if not first:
                    first.append(env.task.info["targets"][0])
                log.append((obs["ee_pose"][:3, 3].copy(), float(a[6]), env.object_position(first[0]).copy()))

            r = run_episode(
                client, env, task, s, ActionChunkExecutor(mode="open_loop", open_loop_steps=8), on_step=on_step
            )
            grip = np.array([g for _, g, _ in log])
            closes = np.nonzero((grip[1:] > 0.5) & (grip[:-1] < 0.5))[0] + 1
            off = None
            if len(closes):
                p, _, c = log[closes[0]]
                off = [round(float(v) * 100, 2) for v in (p[:2] - c[:2])]
            out.append(
                {
                    "seed": s,
                    "success": bool(r.success),
                    "steps": int(r.steps),
                    "first_close_offset_cm": off,
                    "entered": list(r.task_state.get("entered", [])),
                }
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", action="append", required=True)
    ap.add_argument("--task", default="pick-place")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=100000)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    seeds = list(range(args.seed, args.seed + args.episodes))
    res = {"task": args.task, "seeds": [seeds[0], seeds[-1]], "runs": []}
    for ck in args.checkpoint:
        for mode in ("learned", "oracle"):
            eps = _run(ck, mode, seeds, args.image_size, args.task)
            offs = [np.hypot(*e["first_close_offset_cm"]) for e in eps if e["first_close_offset_cm"] is not None]
            res["runs"].append(
                {
                    "checkpoint": ck,
                    "mode": mode,
                    "successes": sum(e["success"] for e in eps),
                    "episodes": len(eps),
                    # the order task lists the cubes that entered; pick-place's one cube is in the tray on success
                    "episodes_with_a_cube_in_the_tray": sum(bool(e["entered"]) or e["success"] for e in eps),
                    "median_first_close_offset_cm": round(float(np.median(offs)), 2) if offs else None,
                    "per_episode": eps,
                }
            )
    print(json.dumps(res))
    print(
        f"\n{'checkpoint':40s} {'subgoal':8s} {'success':>9s} {'median |first close - cube| cm':>32s} {'a cube in':>9s}"
    )
    for r in res["runs"]:
        print(
            f"{r['checkpoint']:40s} {r['mode']:8s} {r['successes']:>4d}/{r['episodes']:<4d} "
            f"{r['median_first_close_offset_cm']!s:>32s} {r['episodes_with_a_cube_in_the_tray']:>9d}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
