"""The service benchmark (benchmarks/bench_service.py), run for real: the `tiny` preset served on loopback, a few
streamed steps and closed-loop throughput runs (so its timings mean nothing here; what is checked is that every
figure it reports follows from what it measured, and that batching off means batches of one)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_throughput_speedup_and_overhead_follow_from_the_measured_runs(tmp_path):
    out = tmp_path / "bench_service.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_service.py"), "--steps", "5", "--warmup", "2"]
    cmd += ["--throughput-steps", "4", "--episodes", "1,2", "--repeats", "1", "--json", str(out)]
    proc = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["stream"]["n"] == result["in_process"]["n"] == 5
    assert result["overhead_p50_ms"] == result["stream"]["p50_ms"] - result["in_process"]["p50_ms"]
    assert result["stream"]["server_model_p50_ms"] > 0 and result["stream"]["server_total_p50_ms"] > 0
    on, off = result["throughput"]["batching_on"], result["throughput"]["batching_off"]
    for n in ("1", "2"):
        assert on[n]["steps"] == off[n]["steps"] == 4 * int(n)
        assert off[n]["max_batch"] == 1 and 1 <= on[n]["max_batch"] <= int(n)
        for cell in (on[n], off[n]):
            assert abs(cell["steps_per_s"] - cell["steps"] / cell["wall_s"]) < 1e-9
        assert result["speedup"][n] == on[n]["steps_per_s"] / off[n]["steps_per_s"]
    assert result["targets"]["overhead_p50_le_3ms"] is (result["overhead_p50_ms"] <= 3.0)
    assert result["targets"]["speedup_at_8_ge_2_5x"] is None  # 8 episodes were not measured
    assert "throughput (steps/s)" in proc.stdout
