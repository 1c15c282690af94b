"""The LIBERO-Object experiment in stages that each end in files to commit (issue 36).

The whole run is ~9 h on this project's 2-core machines; a session lasts 3 h and keeps nothing outside the
repository. So it runs as stages, each resumable, each bounded by `--minutes`, each leaving what the next needs
in the repository (OUTPUTS, default the checkout) and a line in the record (`stages.json`):

    collect          10 tasks x 50 scripted demonstrations into WORK/data (not committed: a training stage
                     re-collects them, seeded, where WORK lacks them; the actions' sha256 is recorded the first
                     time and checked against every later collection before training on it)
    train-V          `atlasvla train` from scratch, SCRATCH_STEPS steps; at its last save point the weights go to
                     training/recipes/libero-object-stages/V-scratch (float16). It resumes from WORK's train state
                     when that is still there, else from the committed weights with a new warmup (--start-step;
                     the optimizer's moments are lost, and the record says so)
    expert-V         `atlasvla train-expert` on the committed V-scratch weights, shipped (float16, SAMPLING) to
                     model/checkpoints/libero-object (V = full) or training/recipes/libero-object-stages/noworld
    eval-V           the shipped checkpoint served (ONNX Runtime) and evaluated by the official protocol into
                     benchmarks/results/libero_object_V.json, a task at a time (the runner resumes from the JSON)

V is `full` or `noworld` (`--ablate world`, the same budget). `status` prints what is done and what comes next;
`all` runs every stage not done, in order. The knobs are training/recipes/libero-object.sh's environment
variables (SCRATCH_STEPS, EXPERT_STEPS, WORKERS, NPROC, THREADS, SAMPLING, TASKS, PER_TASK, INIT_STATES, VARIANTS,
SMOKE, VENV, LIBERO_PYTHON) plus OUTPUTS and RECORD.

    python -m atlasvla.training.stages STAGE [--work DIR] [--minutes M]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from atlasvla_client.envs.libero.run import parse_range

ROOT = Path(__file__).resolve().parents[1]
STAGE_DIR = Path("training/recipes/libero-object-stages")  # under OUTPUTS
VARIANT_NAMES = ("full", "noworld")


@dataclass(frozen=True)
class Plan:
    """What the run does, from the recipe's environment variables (the defaults are the issue's experiment)."""

    work: Path
    outputs: Path  # where committed outputs go (the repository)
    record: Path  # stages.json
    scratch_steps: int
    expert_steps: int
    workers: int
    nproc: int
    threads: int
    sampling: tuple[str, ...]
    tasks: list[int]
    per_task: int
    init_states: str
    variants: tuple[str, ...]
    smoke: bool
    venv: Path
    libero_python: str

    @classmethod
    def from_env(cls, work: Path, env: dict[str, str] | None = None) -> "Plan":
        e = dict(os.environ if env is None else env)
        smoke = e.get("SMOKE", "0") == "1"
        outputs = Path(e.get("OUTPUTS", str(ROOT))).resolve()
        plan = cls(
            work=work.resolve(),
            outputs=outputs,
            record=Path(e.get("RECORD", str(outputs / STAGE_DIR / "stages.json"))),
            scratch_steps=2 if smoke else int(e.get("SCRATCH_STEPS", 600)),
            expert_steps=2 if smoke else int(e.get("EXPERT_STEPS", 4000)),
            workers=int(e.get("WORKERS", 1)),
            nproc=int(e.get("NPROC", 2)),
            threads=int(e.get("THREADS", 1)),
            sampling=tuple(shlex.split(e.get("SAMPLING", "--cfg-scale 1 --noise-scale 0.5"))),
            tasks=[0] if smoke else parse_range(e.get("TASKS", "0-9")),
            per_task=1 if smoke else int(e.get("PER_TASK", 50)),
            init_states="0" if smoke else e.get("INIT_STATES", "0-49"),
            variants=tuple(e.get("VARIANTS", "full noworld").split()),
            smoke=smoke,
            venv=Path(e.get("VENV", str(ROOT / ".venv"))),
            libero_python=e.get("LIBERO_PYTHON", str(ROOT / ".venv-libero/bin/python")),
        )
        bad = [v for v in plan.variants if v not in VARIANT_NAMES]
        if bad:
            raise SystemExit(f"VARIANTS: full and/or noworld, got {' '.join(bad)}")
        if 8 % plan.nproc:
            raise SystemExit(f"NPROC={plan.nproc} must divide the 8 episodes of a training step")
        return plan

    @property
    def data(self) -> Path:
        return self.work / "data"

    def scratch_commit(self, variant: str) -> Path:
        return self.outputs / STAGE_DIR / f"{variant}-scratch"

    def shipped(self, variant: str) -> Path:
        return self.outputs / ("model/checkpoints/libero-object" if variant == "full" else STAGE_DIR / variant)

    def results(self, variant: str) -> Path:
        return self.outputs / "benchmarks/results" / f"libero_object_{variant}.json"

    def stage_names(self) -> list[str]:
        return ["collect"] + [f"{s}-{v}" for v in self.variants for s in ("train", "expert", "eval")]


# ---- the record -----------------------------------------------------------------------------------------------
def load_record(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {"experiment": "LIBERO-Object (issue 36)"}


def save_record(path: Path, rec: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(rec, indent=2) + "\n")
    tmp.replace(path)


def update_stage(plan: Plan, name: str, session: dict[str, Any], **fields: Any) -> dict[str, Any]:
    """Set `fields` of the run's stage `name` in the record and append this session's line to its `sessions`."""
    rec = load_record(plan.record)
    run = rec.setdefault("run", {"stages": {}})
    st = run["stages"].setdefault(name, {"command": f"training/recipes/libero-object.sh WORK_DIR {name}"})
    st.update(fields)
    st.setdefault("sessions", []).append({"date": datetime.date.today().isoformat(), **session})
    save_record(plan.record, rec)
    return st


def stage_state(plan: Plan, name: str) -> dict[str, Any]:
    return load_record(plan.record).get("run", {}).get("stages", {}).get(name, {})


# ---- running commands --------------------------------------------------------------------------------------------
def _run(cmd: list[str], env: dict[str, str] | None = None) -> None:
    print("$ " + shlex.join(cmd), flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, **(env or {})}, stdin=subprocess.DEVNULL)


def _meta(folder: Path) -> dict[str, Any]:
    path = folder / "meta.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _minutes(t0: float) -> float:
    return round((time.time() - t0) / 60, 1)


def check_data(plan: Plan) -> str:
    """The demonstrations' actions hash, checked against the record's (recorded there the first time)."""
    from atlasvla_client.envs.demonstrations import actions_sha256, list_episodes

    n = len(list_episodes(str(plan.data)))
    want = len(plan.tasks) * plan.per_task
    if n < want:
        raise SystemExit(f"{plan.data} holds {n} of {want} demonstrations: the collection did not finish")
    digest = actions_sha256(str(plan.data))
    rec = load_record(plan.record)
    known = rec.get("run", {}).get("data", {}).get("actions_sha256")
    if known is None:
        rec.setdefault("run", {"stages": {}})["data"] = {
            "suite": "libero_object",
            "tasks": ",".join(map(str, plan.tasks)),
            "per_task": plan.per_task,
            "episodes": n,
            "actions_sha256": digest,
        }
        save_record(plan.record, rec)
    elif known != digest:
        raise SystemExit(
            f"{plan.data}: actions sha256 {digest} is not the recorded {known}: these are not the demonstrations "
            "the committed stages trained on (re-collect into an empty WORK_DIR)"
        )
    return digest


def ensure_data(plan: Plan) -> str:
    """Collect what WORK_DIR lacks (seeded, so a fresh machine gets the same episodes), then `check_data`."""
    from atlasvla_client.envs.demonstrations import list_episodes

    if len(list_episodes(str(plan.data))) < len(plan.tasks) * plan.per_task:
        t0 = time.time()
        _run(
            [plan.libero_python, "-m", "atlasvla_client.envs.libero", "collect", "--suite", "libero_object"]
            + ["--tasks", ",".join(map(str, plan.tasks)), "--per-task", str(plan.per_task)]
            + ["--out", str(plan.data), "--workers", str(plan.workers), "--resume"]
        )
        digest = check_data(plan)
        update_stage(plan, "collect", {"wall_minutes": _minutes(t0), "work": str(plan.work)}, done=True)
        return digest
    return check_data(plan)


# ---- stages --------------------------------------------------------------------------------------------------------
def collect(plan: Plan, minutes: float | None) -> bool:
    if not stage_state(plan, "collect").get("done"):
        from atlasvla_client.envs.demonstrations import list_episodes

        before = len(list_episodes(str(plan.data)))
        ensure_data(plan)
        if before >= len(plan.tasks) * plan.per_task:  # collected earlier by the same command: say so
            update_stage(plan, "collect", {"work": str(plan.work), "found_complete": before}, done=True)
    else:
        ensure_data(plan)
    return True


def train(plan: Plan, variant: str, minutes: float | None) -> bool:
    """From scratch, to SCRATCH_STEPS, ending at a save point within `minutes`; the weights then committed."""
    commit, run = plan.scratch_commit(variant), plan.work / "runs" / f"{variant}-scratch"
    committed = int(_meta(commit).get("step", 0))
    if committed >= plan.scratch_steps:
        return True
    ensure_data(plan)
    t0 = time.time()
    how: list[str] = ["--resume"]
    resumed = "fresh"
    if (run / "train_state.pt").is_file():
        resumed = f"its train state in WORK_DIR at step {int(_meta(run).get('step', 0))}"
    elif committed > 0:
        how = ["--init-from", str(commit), "--start-step", str(committed)]
        resumed = f"the committed weights at step {committed}, with a new warmup (the optimizer state was lost)"
    ablate = ["--ablate", "world"] if variant == "noworld" else []
    smoke = ["--max-clip", "8"] if plan.smoke else []
    bound = ["--stop-after-minutes", str(minutes)] if minutes else []
    _run(
        [str(plan.venv / "bin/torchrun"), "--standalone", "--nproc-per-node", str(plan.nproc)]
        + ["-m", "atlasvla.training.train", "--data", str(plan.data), "--preset", "tiny", "--out", str(run)]
        + ["--steps", str(plan.scratch_steps), "--batch", str(8 // plan.nproc), "--threads", str(plan.threads)]
        + ["--save-every", "25", "--seed", "0", "--no-progress"]
        + how
        + ablate
        + smoke
        + bound,
        env={"OMP_NUM_THREADS": str(plan.threads)},
    )
    meta = _meta(run)
    _run([str(plan.venv / "bin/atlasvla"), "export", str(run), str(commit)])  # float16, sampling as trained
    step = int(meta["step"])
    update_stage(
        plan,
        f"train-{variant}",
        {"from_step": committed, "to_step": step, "wall_minutes": _minutes(t0), "resumed_from": resumed},
        done=step >= plan.scratch_steps,
        step=step,
        steps=plan.scratch_steps,
        final_loss=round(float(meta["final_loss"]), 4),
        weights=str(commit.relative_to(plan.outputs)),
    )
    return step >= plan.scratch_steps


def expert(plan: Plan, variant: str, minutes: float | None) -> bool:
    """The action expert on the committed from-scratch weights (so any session gives the same encoder), shipped."""
    ship, parent = plan.shipped(variant), plan.scratch_commit(variant)
    if int(_meta(ship).get("step", 0)) >= plan.expert_steps:
        return True
    if int(_meta(parent).get("step", 0)) < plan.scratch_steps:
        raise SystemExit(f"train-{variant} is not done: {parent} is not at step {plan.scratch_steps}")
    ensure_data(plan)
    t0 = time.time()
    run = plan.work / "runs" / variant
    _run(
        [str(plan.venv / "bin/atlasvla"), "train-expert", "--init-from", str(parent), "--data", str(plan.data)]
        + ["--out", str(run), "--steps", str(plan.expert_steps), "--threads", str(plan.nproc * plan.threads)]
        + ["--save-every", "250", "--seed", "1", "--resume", "--no-progress"]
    )
    _run([str(plan.venv / "bin/atlasvla"), "export", str(run), str(ship), *plan.sampling])
    meta = _meta(run)
    update_stage(
        plan,
        f"expert-{variant}",
        {"wall_minutes": _minutes(t0)},
        done=True,
        steps=plan.expert_steps,
        final_loss=round(float(meta["final_loss"]), 4),
        sampling=" ".join(plan.sampling),
        weights=str(ship.relative_to(plan.outputs)),
    )
    write_readme(plan, variant)
    return True


def _serve(plan: Plan, variant: str) -> tuple[subprocess.Popen[bytes], str]:
    """`atlasvla serve` of the shipped checkpoint as the service ships (ONNX Runtime, one thread per worker)."""
    log = plan.work / f"serve-{variant}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    cmd = [str(plan.venv / "bin/atlasvla"), "serve", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "-1"]
    cmd += ["--runtime", "onnx", "--onnx-dir", str(plan.work / "onnx" / variant)]
    cmd += ["--checkpoint", str(plan.shipped(variant)), "--threads", "1"]
    with open(log, "wb") as out:
        server = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    deadline = time.time() + 600  # the first start exports the ONNX graphs
    while time.time() < deadline:
        text = log.read_text(errors="replace")
        target = text.split("listening on ", 1)[1].split()[0] if "listening on " in text else ""
        if target and "ready" in text:
            return server, target
        if server.poll() is not None:
            raise SystemExit(f"the server exited:\n{text[-2000:]}")
        time.sleep(0.5)
    server.terminate()
    raise SystemExit(f"the server was not ready in 10 min: {log}")


def _done_episodes(path: Path) -> set[tuple[int, int]]:
    if not path.is_file():
        return set()
    return {(int(e["task_id"]), int(e["init_state"])) for e in json.loads(path.read_text()).get("episodes", [])}


def evaluate(plan: Plan, variant: str, minutes: float | None) -> bool:
    """A task at a time, into the committed results JSON, while the next task fits in `minutes`."""
    states = parse_range(plan.init_states)
    out = plan.results(variant)
    todo = [t for t in plan.tasks if any((t, i) not in _done_episodes(out) for i in states)]
    if not todo:
        return True
    if int(_meta(plan.shipped(variant)).get("step", 0)) < plan.expert_steps:
        raise SystemExit(f"expert-{variant} is not done: nothing shipped in {plan.shipped(variant)}")
    t0 = time.time()
    out.parent.mkdir(parents=True, exist_ok=True)
    server, target = _serve(plan, variant)
    ran: list[int] = []
    try:
        for task in todo:
            spent = time.time() - t0
            if minutes and ran and spent + spent / len(ran) > minutes * 60:
                break
            _run(
                [plan.libero_python, "-m", "atlasvla_client.envs.libero", "eval", "--target", target]
                + ["--suite", "libero_object", "--tasks", str(task), "--init-states", plan.init_states]
                + ["--workers", str(plan.workers), "--json", str(out)]
                + (["--max-steps", "5"] if plan.smoke else [])
            )
            ran.append(task)
    finally:
        server.terminate()
        server.wait(timeout=60)
    doc = json.loads(out.read_text())
    left = [t for t in plan.tasks if any((t, i) not in _done_episodes(out) for i in states)]
    update_stage(
        plan,
        f"eval-{variant}",
        {"tasks": ran, "wall_minutes": _minutes(t0)},
        done=not left,
        results=str(out.relative_to(plan.outputs)),
        successes=int(sum(bool(e["success"]) for e in doc["episodes"])),
        episodes=len(doc["episodes"]),
        tasks_left=left,
    )
    write_readme(plan, variant)
    return not left


def write_readme(plan: Plan, variant: str) -> Path:
    """The shipped checkpoint's README.md from the record: its data, stages, commands and figures so far."""
    from atlasvla.training.evaluate import wilson_interval

    run = load_record(plan.record).get("run", {})
    stages, data = run.get("stages", {}), run.get("data", {})
    train, exp, ev = (stages.get(f"{k}-{variant}", {}) for k in ("train", "expert", "eval"))
    ship = plan.shipped(variant)
    what = "with the world memory" if variant == "full" else "without the world memory (`--ablate world`)"
    here = ship.relative_to(plan.outputs)
    lines = [
        f"# `tiny` on LIBERO-Object, {what}",
        "",
        "Wrist camera only (128 x 128 RGB-D), trained from scratch on scripted demonstrations and evaluated through",
        f"the service by LIBERO's protocol. Serve it with `atlasvla serve --checkpoint {here}`;",
        "evaluate it with `python -m atlasvla_client.envs.libero eval --target HOST:PORT` (docs/libero.md). Written by",
        f"`training/stages.py` from `{plan.record.relative_to(plan.outputs)}`, which has every session's line.",
        "",
        "## Data",
        "",
        f"- {data.get('episodes', '?')} scripted demonstrations of suite `{data.get('suite', 'libero_object')}`, tasks "
        f"{data.get('tasks', '?')}, {data.get('per_task', '?')} a task, on layouts other than the official initial "
        "states (seeded: `training/recipes/libero-object.sh WORK_DIR collect` gives them again)",
        f"- actions sha256 `{data.get('actions_sha256', '?')}`",
        "",
        "## Training",
        "",
        f"- `atlasvla train` from scratch: {train.get('step', '?')} of {train.get('steps', '?')} steps of 8 whole "
        f"episodes, final loss {train.get('final_loss', '?')}, in {len(train.get('sessions', []))} session(s) "
        f"(`{train.get('command', '')}`)",
        f"- `atlasvla train-expert` on that frozen encoder: {exp.get('steps', '?')} steps, final loss "
        f"{exp.get('final_loss', '?')} (`{exp.get('command', '')}`)",
        f"- shipped in float16, sampled with `{exp.get('sampling', ' '.join(plan.sampling))}`",
        "",
        "## Result",
        "",
    ]
    results = plan.results(variant)
    if results.is_file():
        doc = json.loads(results.read_text())
        k, n = int(doc["successes"]), int(doc["num_episodes"])
        lo, hi = wilson_interval(k, n)
        done = "" if ev.get("done") else f" (tasks left: {ev.get('tasks_left')}; not yet the official protocol)"
        lines += [
            f"**{k} / {n}** ({100 * k / n:.1f} %, Wilson 95 % {100 * lo:.1f}-{100 * hi:.1f} %){done}, "
            f"`{results.relative_to(plan.outputs)}` (`{ev.get('command', '')}`)",
            "",
            "| task | success | instruction |",
            "| --- | --- | --- |",
        ]
        lines += [f"| {t['task_id']} | {t['successes']}/{t['episodes']} | {t['instruction']} |" for t in doc["tasks"]]
    else:
        lines.append(f"Not evaluated yet (`training/recipes/libero-object.sh WORK_DIR eval-{variant}`).")
    lines += [
        "",
        "The paper reports 99.8 % on LIBERO-Object for AtlasVLA at its full size (OpenVLA-7B backbone, its own",
        "training data and compute); this is the 4.7 M-parameter `tiny` preset trained on 2 CPU cores.",
        "",
    ]
    path = ship / "README.md"
    path.write_text("\n".join(lines))
    return path


STAGES = {"collect": collect, "train": train, "expert": expert, "eval": evaluate}


def run_stage(plan: Plan, name: str, minutes: float | None) -> bool:
    """Run stage `name` (e.g. "train-full"); whether it is done now."""
    kind, _, variant = name.partition("-")
    if kind not in STAGES or (kind != "collect" and variant not in plan.variants) or (kind == "collect" and variant):
        raise SystemExit(f"no stage {name!r}: one of {', '.join(plan.stage_names())}, status or all")
    if kind == "collect":
        return collect(plan, minutes)
    return STAGES[kind](plan, variant, minutes)  # type: ignore[operator]


def status(plan: Plan) -> str:
    rec = load_record(plan.record).get("run", {})
    lines = [f"record: {plan.record}", f"data: {rec.get('data', 'not collected yet')}"]
    nxt = None
    for name in plan.stage_names():
        st = rec.get("stages", {}).get(name, {})
        done = bool(st.get("done"))
        extra = {k: st[k] for k in ("step", "steps", "successes", "episodes", "tasks_left") if k in st}
        lines.append(f"{'done' if done else 'todo'}  {name}  {json.dumps(extra) if extra else ''}".rstrip())
        if not done and nxt is None and name != "collect":
            nxt = name
    if nxt is not None:
        lines.append(f"next: training/recipes/libero-object.sh WORK_DIR {nxt}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m atlasvla.training.stages", description=__doc__.split("\n\n")[0])
    p.add_argument("stage", help="status, all, collect, train-V, expert-V or eval-V (V: full or noworld)")
    p.add_argument("--work", default="libero-object-run", help="working folder (data, runs, logs; not committed)")
    p.add_argument("--minutes", type=float, default=None, help="end train and eval stages at a boundary in M min")
    args = p.parse_args(argv)
    plan = Plan.from_env(Path(args.work))
    if args.stage == "status":
        print(status(plan))
        return 0
    t0 = time.time()
    names = plan.stage_names() if args.stage == "all" else [args.stage]
    for name in names:
        left = None if args.minutes is None else args.minutes - (time.time() - t0) / 60
        print(f"== [{time.strftime('%H:%M:%S', time.gmtime())}] {name}", flush=True)
        if not run_stage(plan, name, left):
            print(f"{name}: not done yet (out of time); rerun to go on", flush=True)
            return 3
    print(status(plan))
    return 0


if __name__ == "__main__":
    sys.exit(main())
