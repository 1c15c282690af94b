"""The compute-bound benchmark (benchmarks/bench_capacity.py), run for real on the bundled checkpoint with torch
(one repeat, so its timings mean nothing here; what is checked is the bound it derives from them)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_robot_bound_follows_from_the_measured_step_costs(tmp_path):
    out = tmp_path / "bench_capacity.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_capacity.py"), "--runtime", "torch", "--batch", "1", "2"]
    cmd += ["--repeats", "1", "--warmup-steps", "2", "--execute-steps", "4", "--cores", "3", "--json", str(out)]
    proc = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert [r["batch"] for r in result["rows"]] == [1, 2]
    for r in result["rows"]:
        assert 0 < r["memory_only_ms"] and 0 < r["full_ms"]
        assert abs(r["memory_only_ms_per_episode"] * r["batch"] - r["memory_only_ms"]) < 1e-6
        # 10 Hz, a chunk every 4 steps: one full and three memory-only steps per 0.4 s of a robot
        core_s = 10 * (r["full_ms_per_episode"] + 3 * r["memory_only_ms_per_episode"]) / 4 / 1e3
        assert abs(r["core_seconds_per_robot_second"] - core_s) < 1e-9
        assert abs(r["robots_at_full_load"] - 3 / core_s) < 1e-9
    assert result["precision"] == "float32"
    assert result["robots_at_full_load_best"] == max(r["robots_at_full_load"] for r in result["rows"])
    assert result["gemm_roof_gflops_start"] > 0 and "| batch |" in proc.stdout
