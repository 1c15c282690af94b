"""`atlasvla compare`: success rates of `atlasvla eval` JSON files side by side, with exact tests.

The first file is the reference (e.g. the full model); every other file is compared with it:
- unpaired: the difference in success rate and Fisher's exact test, one-sided (H1: the reference
  succeeds more often), from the two (successes, episodes) counts alone;
- paired, when both files ran the same episode seeds (same layouts): how many seeds only the
  reference solved and how many only the other solved, and the exact McNemar test (a one-sided
  binomial test on those discordant seeds), which is the sharper test for the same layouts.

Pure Python (no numpy, no torch): it reads the JSON that `atlasvla eval --json` writes.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from math import comb
from pathlib import Path


def fisher_one_sided(k1: int, n1: int, k2: int, n2: int) -> float:
    """P(X >= k1) for X ~ Hypergeometric(N = n1 + n2, K = k1 + k2, draws = n1): the one-sided p-value
    of Fisher's exact test that group 1 (k1 successes of n1) succeeds more often than group 2."""
    if not (0 <= k1 <= n1 and 0 <= k2 <= n2):
        raise ValueError(f"counts out of range: {k1}/{n1}, {k2}/{n2}")
    K, N = k1 + k2, n1 + n2
    total = comb(N, n1)
    return sum(comb(K, x) * comb(N - K, n1 - x) for x in range(k1, min(K, n1) + 1)) / total


def mcnemar_one_sided(only_ref: int, only_other: int) -> float:
    """P(B >= only_ref) for B ~ Binomial(only_ref + only_other, 1/2): the exact one-sided McNemar test
    that the reference wins more of the discordant pairs."""
    n = only_ref + only_other
    if n == 0:
        return 1.0
    return sum(comb(n, x) for x in range(only_ref, n + 1)) / 2 ** n


@dataclass(frozen=True)
class EvalRun:
    label: str
    task: str
    successes: int
    episodes: int
    ci95: tuple[float, float]
    outcomes: dict[int, bool]          # episode seed -> success

    @classmethod
    def load(cls, path: str | Path) -> "EvalRun":
        try:
            d = json.loads(Path(path).read_text())
            outcomes = {int(e["seed"]): bool(e["success"]) for e in d.get("per_episode", [])}
            return cls(label=str(d.get("policy") or Path(path).stem), task=str(d["task"]),
                       successes=int(d["successes"]), episodes=int(d["episodes"]),
                       ci95=(float(d["ci95"][0]), float(d["ci95"][1])), outcomes=outcomes)
        except (KeyError, TypeError, ValueError, AttributeError) as e:   # JSONDecodeError is a ValueError
            raise ValueError(f"{path}: not an `atlasvla eval --json` file ({e!r})") from e


def compare(ref: EvalRun, other: EvalRun) -> dict:
    """The reference against one other run (see the module docstring)."""
    out = {
        "label": other.label,
        "difference_points": 100.0 * (ref.successes / ref.episodes - other.successes / other.episodes),
        "fisher_p_one_sided": fisher_one_sided(ref.successes, ref.episodes, other.successes, other.episodes),
        "paired": None,
    }
    if ref.outcomes and set(ref.outcomes) == set(other.outcomes):
        only_ref = sum(ref.outcomes[s] and not other.outcomes[s] for s in ref.outcomes)
        only_other = sum(other.outcomes[s] and not ref.outcomes[s] for s in ref.outcomes)
        both = sum(ref.outcomes[s] and other.outcomes[s] for s in ref.outcomes)
        out["paired"] = {"both": both, "only_reference": only_ref, "only_other": only_other,
                         "mcnemar_p_one_sided": mcnemar_one_sided(only_ref, only_other)}
    return out


def _p(p: float) -> str:
    return f"{p:.3f}" if p >= 1e-3 else f"{p:.1e}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", metavar="EVAL_JSON",
                   help="files written by `atlasvla eval --json`; the first is the reference")
    p.add_argument("--label", action="append", default=[],
                   help="a name per file, in order (default: the policy name the file records)")
    p.add_argument("--json", default=None, help="also write the comparison here")


def run(args) -> int:
    if len(args.files) < 2:
        raise SystemExit("atlasvla compare: give at least two files (the first is the reference)")
    if args.label and len(args.label) != len(args.files):
        raise SystemExit(f"atlasvla compare: {len(args.label)} --label for {len(args.files)} files")
    try:
        runs = [EvalRun.load(f) for f in args.files]
    except (OSError, ValueError) as e:
        raise SystemExit(f"atlasvla compare: {e}") from e
    if args.label:
        runs = [replace(r, label=lbl) for lbl, r in zip(args.label, runs)]
    tasks = {r.task for r in runs}
    if len(tasks) > 1:
        raise SystemExit(f"atlasvla compare: the files evaluate different tasks {sorted(tasks)}")
    ref, rows = runs[0], [compare(runs[0], r) for r in runs[1:]]
    w = max(len(r.label) for r in runs)
    print(f"task: {ref.task}   reference: {ref.label}")
    print(f"{'policy':<{w}}  {'success':>9}  {'95% CI':>13}  {'ref - it':>8}  {'Fisher p':>8}  paired (ref only / it only, McNemar p)")
    for r, c in zip(runs, [None] + rows):
        lo, hi = r.ci95
        line = f"{r.label:<{w}}  {r.successes:>3}/{r.episodes:<5}  {100 * lo:>5.1f}-{100 * hi:<5.1f}%"
        if c is not None:
            line += f"  {c['difference_points']:>+7.1f}  {_p(c['fisher_p_one_sided']):>8}"
            if c["paired"]:
                pr = c["paired"]
                line += f"  {pr['only_reference']} / {pr['only_other']}, p = {_p(pr['mcnemar_p_one_sided'])}"
            else:
                line += "  (different seeds: not paired)"
        print(line)
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"task": ref.task, "reference": {"label": ref.label, "successes": ref.successes, "episodes": ref.episodes},
             "others": [dict(c, successes=r.successes, episodes=r.episodes) for r, c in zip(runs[1:], rows)]},
            indent=1))
    return 0
