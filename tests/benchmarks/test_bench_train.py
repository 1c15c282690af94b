"""The training-layout benchmark (benchmarks/bench_train.py), run for real: `atlasvla train` under torchrun with one
and with two processes on a small on-disk dataset (one step each, so its timings mean nothing here; what is checked
is that every layout trained and how the table is derived from the trainer's own timings)."""

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from tests.training.test_training import write_synthetic_dataset

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks" / "bench_train.py"


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    return env


@pytest.mark.slow(seconds=52)
def test_every_layout_trains_and_is_timed_against_the_first(tmp_path):
    data = tmp_path / "data"
    write_synthetic_dataset(data, 4, T=6)
    out = tmp_path / "bench_train.json"
    cmd = [sys.executable, str(BENCH), "--data", str(data), "--layouts", "1x1", "2x1", "--steps", "1", "--rounds", "2"]
    cmd += ["--max-clip", "3", "--json", str(out)]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    rows = {r["layout"]: r for r in result["rows"]}
    assert list(rows) == ["1x1", "2x1"]
    assert rows["1x1"]["episodes_per_process"] == 8 and rows["2x1"]["episodes_per_process"] == 4
    for r in rows.values():
        assert len(r["s_per_step"]) == 2 and all(s > 0 for s in r["s_per_step"])
        assert r["median_s_per_step"] == statistics.median(r["s_per_step"])
    assert rows["1x1"]["speed_vs_first"] == 1.0
    ratio = rows["1x1"]["median_s_per_step"] / rows["2x1"]["median_s_per_step"]
    assert abs(rows["2x1"]["speed_vs_first"] - ratio) < 1e-12
    assert "| 2x1 |" in proc.stdout


def test_a_layout_that_does_not_divide_the_step_is_refused(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(BENCH), "--data", str(tmp_path), "--layouts", "3x1"],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "3x1" in proc.stderr
