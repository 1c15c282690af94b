"""`atlasvla compare`: success rates of `atlasvla eval` JSON files side by side, with exact tests.

The first file is the reference (e.g. the full model); every other file is compared with it:
- unpaired: the difference in success rate and Fisher's exact test, one-sided (H1: the reference
  succeeds more often), from the two (successes, episodes) counts alone;
- paired, when both files ran the same episode seeds (same layouts): how many seeds only the
  reference solved and how many only the other solved, and the exact McNemar test (a one-sided
  binomial test on those discordant seeds), which is the sharper test for the same layouts.

`--metric KEY` adds a per-episode number to the table: a key of the episode records, dotted into
nested ones (`steps`, `task_state.closest_held_m`). Each file gets its median; an episode without
the value (None: e.g. never lifted the cube) counts as the worst possible one. On the same seeds,
the exact sign test (one-sided, H1: the reference is better on more layouts; ties dropped) says
whether the difference is more than layout-to-layout chance; `--better` says which way is better.

Pure Python (no numpy, no torch): it reads the JSON that `atlasvla eval --json` writes.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from math import comb, inf
from pathlib import Path
from statistics import median
from typing import Any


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
    return sum(comb(n, x) for x in range(only_ref, n + 1)) / 2**n


@dataclass(frozen=True)
class EvalRun:
    label: str
    task: str
    successes: int
    episodes: int
    ci95: tuple[float, float]
    outcomes: dict[int, bool]  # episode seed -> success
    records: dict[int, dict] | None = None  # episode seed -> the episode's JSON record

    @classmethod
    def load(cls, path: str | Path) -> "EvalRun":
        try:
            d = json.loads(Path(path).read_text())
            per = d.get("per_episode", [])
            outcomes = {int(e["seed"]): bool(e["success"]) for e in per}
            return cls(
                label=str(d.get("policy") or Path(path).stem),
                task=str(d["task"]),
                successes=int(d["successes"]),
                episodes=int(d["episodes"]),
                ci95=(float(d["ci95"][0]), float(d["ci95"][1])),
                outcomes=outcomes,
                records={int(e["seed"]): e for e in per},
            )
        except (KeyError, TypeError, ValueError, AttributeError) as e:  # JSONDecodeError is a ValueError
            raise ValueError(f"{path}: not an `atlasvla eval --json` file ({e!r})") from e


def compare(ref: EvalRun, other: EvalRun) -> dict[str, Any]:
    """The reference against one other run (see the module docstring)."""
    out: dict[str, Any] = {
        "label": other.label,
        "difference_points": 100.0 * (ref.successes / ref.episodes - other.successes / other.episodes),
        "fisher_p_one_sided": fisher_one_sided(ref.successes, ref.episodes, other.successes, other.episodes),
        "paired": None,
    }
    if ref.outcomes and set(ref.outcomes) == set(other.outcomes):
        only_ref = sum(ref.outcomes[s] and not other.outcomes[s] for s in ref.outcomes)
        only_other = sum(other.outcomes[s] and not ref.outcomes[s] for s in ref.outcomes)
        both = sum(ref.outcomes[s] and other.outcomes[s] for s in ref.outcomes)
        out["paired"] = {
            "both": both,
            "only_reference": only_ref,
            "only_other": only_other,
            "mcnemar_p_one_sided": mcnemar_one_sided(only_ref, only_other),
        }
    return out


def metric_value(record: dict, key: str) -> float | None:
    """The number at dotted `key` in one episode record; None where it is absent or null.
    A value that is present but not a number is an error naming the key."""
    v = record
    for part in key.split("."):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"--metric {key}: {v!r} is not a number")
    return float(v)


def _filled(run: EvalRun, key: str, worst: float) -> tuple[dict[int, float], int]:
    """Seed -> the metric (absent = `worst`), and how many episodes lacked it."""
    vals = {s: metric_value(r, key) for s, r in (run.records or {}).items()}
    return {s: (worst if v is None else v) for s, v in vals.items()}, sum(v is None for v in vals.values())


def compare_metric(ref: EvalRun, other: EvalRun | None, key: str, lower_is_better: bool = True) -> dict[str, Any]:
    """Median of `key` over `other`'s episodes (`ref`'s when None; absent = worst), and, if `ref`
    ran the same seeds, the one-sided exact sign test that `ref` is better on more of them (ties dropped)."""
    worst = inf if lower_is_better else -inf
    vals, missing = _filled(other if other is not None else ref, key, worst)
    med = median(vals.values()) if vals else None
    out: dict[str, Any] = {
        "metric": key,
        "median": None if med in (inf, -inf) else med,  # None: most episodes lack it
        "missing": missing,
        "paired": None,
    }
    if other is not None and ref.records and other.records is not None and set(ref.records) == set(other.records):
        rv, _ = _filled(ref, key, worst)
        sign = 1.0 if lower_is_better else -1.0
        ref_better = sum(sign * (vals[s] - rv[s]) > 0 for s in rv)
        other_better = sum(sign * (rv[s] - vals[s]) > 0 for s in rv)
        out["paired"] = {
            "reference_better": ref_better,
            "other_better": other_better,
            "ties": len(rv) - ref_better - other_better,
            "sign_p_one_sided": mcnemar_one_sided(ref_better, other_better),
        }
    return out


def _p(p: float) -> str:
    return f"{p:.3f}" if p >= 1e-3 else f"{p:.1e}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "files",
        nargs="+",
        metavar="EVAL_JSON",
        help="files written by `atlasvla eval --json`; the first is the reference",
    )
    p.add_argument(
        "--label",
        action="append",
        default=[],
        help="a name per file, in order (default: the policy name the file records)",
    )
    p.add_argument(
        "--metric",
        default=None,
        metavar="KEY",
        help="also compare this per-episode number (dotted key, e.g. task_state.closest_held_m)",
    )
    p.add_argument(
        "--better",
        choices=("lower", "higher"),
        default="lower",
        help="which way --metric is better (default lower); absent values count as the worst",
    )
    p.add_argument("--json", default=None, help="also write the comparison here")


def run(args: argparse.Namespace) -> int:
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
    metrics = None
    if args.metric:
        low = args.better == "lower"
        try:
            metrics = [compare_metric(ref, None, args.metric, low)] + [
                compare_metric(ref, r, args.metric, low) for r in runs[1:]
            ]
        except ValueError as e:
            raise SystemExit(f"atlasvla compare: {e}") from e
        if all(m["missing"] == len(r.records or {}) for m, r in zip(metrics, runs)):
            raise SystemExit(f"atlasvla compare: no episode of any file has --metric {args.metric}")
    w = max(len(r.label) for r in runs)
    print(f"task: {ref.task}   reference: {ref.label}")
    print(
        f"{'policy':<{w}}  {'success':>9}  {'95% CI':>13}  {'ref - it':>8}  {'Fisher p':>8}"
        "  paired (ref only / it only, McNemar p)"
    )
    against: list[dict[str, Any] | None] = [None, *rows]  # the reference has no comparison
    for r, c in zip(runs, against):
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
    if metrics:
        print(f"\n{args.metric} ({args.better} is better; absent = worst)")
        print(f"{'policy':<{w}}  {'median':>9}  {'absent':>6}  paired (ref better / it better / ties, sign test p)")
        for r, m in zip(runs, metrics):
            med = "-" if m["median"] is None else f"{m['median']:.4g}"
            line = f"{r.label:<{w}}  {med:>9}  {m['missing']:>6}"
            if m["paired"]:
                pr = m["paired"]
                counts = f"{pr['reference_better']} / {pr['other_better']} / {pr['ties']}"
                line += f"  {counts}, p = {_p(pr['sign_p_one_sided'])}"
            elif r is not ref:
                line += "  (different seeds: not paired)"
            print(line)
    if args.json:
        doc: dict[str, Any] = {
            "task": ref.task,
            "reference": {"label": ref.label, "successes": ref.successes, "episodes": ref.episodes},
            "others": [dict(c, successes=r.successes, episodes=r.episodes) for r, c in zip(runs[1:], rows)],
        }
        if metrics:
            doc["reference"]["metric"] = metrics[0]
            for o, m in zip(doc["others"], metrics[1:]):
                o["metric"] = m
        Path(args.json).write_text(json.dumps(doc, indent=1))
    return 0
