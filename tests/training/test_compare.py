"""`atlasvla compare`: exact tests on eval JSON files (the numbers quoted in the ablation notes)."""

import json
import subprocess
import sys

import pytest

from atlasvla.training.compare import EvalRun, compare, fisher_one_sided, mcnemar_one_sided


def _write_eval(path, task, outcomes, policy):
    """A file in the format `atlasvla eval --json` writes (only the fields compare reads)."""
    k, n = sum(outcomes), len(outcomes)
    path.write_text(
        json.dumps(
            {
                "task": task,
                "episodes": n,
                "successes": k,
                "success_rate": k / n,
                "ci95": [0.1, 0.9],
                "policy": policy,
                "per_episode": [{"seed": 100000 + i, "success": s, "steps": 10} for i, s in enumerate(outcomes)],
            }
        )
    )
    return path


def test_fisher_matches_the_tea_tasting_table():
    # 3 of 4 vs 1 of 4: P(X >= 3) = (C(4,3) C(4,1) + C(4,4) C(4,0)) / C(8,4) = 17/70
    assert fisher_one_sided(3, 4, 1, 4) == pytest.approx(17 / 70)
    assert fisher_one_sided(0, 5, 5, 5) == 1.0 and fisher_one_sided(5, 5, 0, 5) == pytest.approx(1 / 252)
    # one-sided in the reference's favour: a better reference gives a smaller p than a worse one
    assert fisher_one_sided(32, 50, 12, 50) < 1e-4 < 0.5 < fisher_one_sided(12, 50, 32, 50)
    with pytest.raises(ValueError):
        fisher_one_sided(6, 5, 0, 5)


def test_mcnemar_uses_only_the_seeds_where_the_runs_disagree():
    assert mcnemar_one_sided(5, 0) == pytest.approx(1 / 32)
    assert mcnemar_one_sided(0, 0) == 1.0 and mcnemar_one_sided(2, 2) == pytest.approx(11 / 16)


def test_compare_pairs_runs_on_the_same_seeds(tmp_path):
    ref = EvalRun.load(_write_eval(tmp_path / "a.json", "pick-place", [1, 1, 1, 1, 0, 0], "full"))
    other = EvalRun.load(_write_eval(tmp_path / "b.json", "pick-place", [1, 0, 0, 0, 0, 1], "ablated"))
    c = compare(ref, other)
    assert c["difference_points"] == pytest.approx(100 * (4 / 6 - 2 / 6))
    assert c["paired"] == {
        "both": 1,
        "only_reference": 3,
        "only_other": 1,
        "mcnemar_p_one_sided": pytest.approx(5 / 16),
    }
    shifted = json.loads((tmp_path / "b.json").read_text())
    for e in shifted["per_episode"]:
        e["seed"] += 1000
    (tmp_path / "c.json").write_text(json.dumps(shifted))
    assert compare(ref, EvalRun.load(tmp_path / "c.json"))["paired"] is None  # other layouts: unpaired only


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "atlasvla.cli", "compare", *map(str, args)], capture_output=True, text=True, timeout=60
    )


def test_compare_cli_prints_a_row_per_file_and_writes_json(tmp_path):
    a = _write_eval(tmp_path / "a.json", "pick-place", [1] * 8 + [0] * 2, "full")
    b = _write_eval(tmp_path / "b.json", "pick-place", [0] * 8 + [1] * 2, "noworld")
    r = _cli(a, b, "--label", "full", "--label", "w/o world", "--json", tmp_path / "cmp.json")
    assert r.returncode == 0, r.stderr
    assert "w/o world" in r.stdout and " 8/10" in r.stdout and "+60.0" in r.stdout
    out = json.loads((tmp_path / "cmp.json").read_text())
    assert out["others"][0]["paired"]["only_reference"] == 8 and out["others"][0]["paired"]["only_other"] == 2


def test_compare_refuses_files_of_different_tasks_or_formats(tmp_path):
    a = _write_eval(tmp_path / "a.json", "pick-place", [1, 0], "full")
    b = _write_eval(tmp_path / "b.json", "pick-place-order", [1, 0], "full")
    r = _cli(a, b)
    assert r.returncode != 0 and "different tasks" in r.stderr
    (tmp_path / "bad.json").write_text(json.dumps({"task": "pick-place"}))
    r = _cli(a, tmp_path / "bad.json")
    assert r.returncode != 0 and "bad.json" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "trunc.json").write_text('{"task": "pick-')  # not JSON at all
    r = _cli(a, tmp_path / "trunc.json")
    assert r.returncode != 0 and "trunc.json" in r.stderr and "Traceback" not in r.stderr


def _with_metric(path, values):
    """Give each episode of an eval file a task_state.closest_held_m (None = never lifted)."""
    d = json.loads(path.read_text())
    for e, v in zip(d["per_episode"], values):
        e["task_state"] = {"name": d["task"], "closest_held_m": v}
    path.write_text(json.dumps(d))
    return path


def test_metric_sign_test_counts_layouts_where_the_reference_is_better(tmp_path):
    from atlasvla.training.compare import compare_metric, metric_value

    a = _with_metric(
        _write_eval(tmp_path / "a.json", "return-to-start", [1, 0, 0, 0, 0], "full"), [0.01, 0.04, 0.05, 0.20, None]
    )
    b = _with_metric(
        _write_eval(tmp_path / "b.json", "return-to-start", [0, 0, 0, 0, 0], "noego"), [0.06, 0.09, 0.05, 0.10, None]
    )
    ref, other = EvalRun.load(a), EvalRun.load(b)
    assert ref.records is not None
    assert metric_value(ref.records[100000], "task_state.closest_held_m") == 0.01
    assert metric_value(ref.records[100004], "task_state.closest_held_m") is None
    assert metric_value(ref.records[100000], "task_state.nope") is None
    assert metric_value(ref.records[100000], "steps") == 10.0
    m = compare_metric(ref, other, "task_state.closest_held_m")
    # ref better on seeds 0 and 1, other better on seed 3, ties on seed 2 and on the two absent (worst) values
    assert m["paired"] == {
        "reference_better": 2,
        "other_better": 1,
        "ties": 2,
        "sign_p_one_sided": pytest.approx(mcnemar_one_sided(2, 1)),
    }
    assert m["median"] == pytest.approx(0.09) and m["missing"] == 1
    flipped = compare_metric(ref, other, "task_state.closest_held_m", lower_is_better=False)
    assert flipped["paired"]["reference_better"] == 1 and flipped["paired"]["other_better"] == 2
    with pytest.raises(ValueError, match="task_state.name"):
        compare_metric(ref, other, "task_state.name")  # a string is not a number


def test_compare_cli_metric_table_and_json(tmp_path):
    a = _with_metric(
        _write_eval(tmp_path / "a.json", "return-to-start", [1, 1, 0, 0], "full"), [0.01, 0.02, 0.05, 0.06]
    )
    b = _with_metric(_write_eval(tmp_path / "b.json", "return-to-start", [0, 1, 0, 0], "noego"), [0.2, 0.01, 0.3, 0.4])
    r = _cli(a, b, "--metric", "task_state.closest_held_m", "--json", tmp_path / "cmp.json")
    assert r.returncode == 0, r.stderr
    assert "task_state.closest_held_m (lower is better" in r.stdout and "3 / 1 / 0" in r.stdout
    out = json.loads((tmp_path / "cmp.json").read_text())
    assert out["reference"]["metric"]["median"] == pytest.approx(0.035)
    assert out["others"][0]["metric"]["paired"]["reference_better"] == 3
    bad = _cli(a, b, "--metric", "task_state.nothing_here")
    assert bad.returncode != 0 and "task_state.nothing_here" in bad.stderr and "Traceback" not in bad.stderr
