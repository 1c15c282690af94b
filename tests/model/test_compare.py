"""`atlasvla compare`: exact tests on eval JSON files (the numbers quoted in the ablation notes)."""
import json
import subprocess
import sys

import pytest

from atlasvla.model.compare import EvalRun, compare, fisher_one_sided, mcnemar_one_sided


def _write_eval(path, task, outcomes, policy):
    """A file in the format `atlasvla eval --json` writes (only the fields compare reads)."""
    k, n = sum(outcomes), len(outcomes)
    path.write_text(json.dumps({
        "task": task, "episodes": n, "successes": k, "success_rate": k / n, "ci95": [0.1, 0.9], "policy": policy,
        "per_episode": [{"seed": 100000 + i, "success": s, "steps": 10} for i, s in enumerate(outcomes)]}))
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
    assert c["paired"] == {"both": 1, "only_reference": 3, "only_other": 1,
                           "mcnemar_p_one_sided": pytest.approx(5 / 16)}
    shifted = json.loads((tmp_path / "b.json").read_text())
    for e in shifted["per_episode"]:
        e["seed"] += 1000
    (tmp_path / "c.json").write_text(json.dumps(shifted))
    assert compare(ref, EvalRun.load(tmp_path / "c.json"))["paired"] is None      # other layouts: unpaired only


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "atlasvla.server.cli", "compare", *map(str, args)],
                          capture_output=True, text=True, timeout=60)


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
    (tmp_path / "trunc.json").write_text('{"task": "pick-')          # not JSON at all
    r = _cli(a, tmp_path / "trunc.json")
    assert r.returncode != 0 and "trunc.json" in r.stderr and "Traceback" not in r.stderr
