"""The robots-per-server benchmark (benchmarks/bench_robots.py), run for real: a torch server on loopback, one and
two paced robots for a second each (so its latencies mean nothing here; what is checked is what it derives from
them and that each cell accounts for the steps, kinds of step and CPU it measured)."""

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def load_bench():
    if str(ROOT / "benchmarks") not in sys.path:  # its sibling module _common
        sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("bench_robots", ROOT / "benchmarks" / "bench_robots.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_robots"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_a_process_cpu_reading_counts_another_process_busy_time():
    bench = load_bench()
    busy = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.6: pass\ntime.sleep(30)"
    child = subprocess.Popen([sys.executable, "-c", busy])
    try:
        deadline = time.time() + 20
        used = 0.0
        while time.time() < deadline and used < 0.55:  # it has burnt its 0.6 s and sleeps
            time.sleep(0.2)
            used = bench.process_cpu_s(child.pid)
        assert 0.55 <= used < 2.0
        mine = bench.process_cpu_s(os.getpid())
        assert mine is not None and mine > 0
    finally:
        child.kill()
        child.wait()
    assert bench.process_cpu_s(child.pid) is None  # gone: no reading, not a made-up one


@pytest.mark.slow
def test_each_cell_reports_its_steps_kinds_and_cpu_and_the_bar_follows_from_them(tmp_path):
    out = tmp_path / "bench_robots.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_robots.py"), "--counts", "1,2", "--seconds", "1.2"]
    cmd += ["--warmup-s", "0.3", "--json", str(out)]
    proc = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["served"]["runtime"] == "torch" and result["precision"] == "float32"
    for key, memory_only in (("memory_only", True), ("every_step_full", False)):
        cells = result[key]
        assert [c["robots"] for c in cells] == [1, 2]
        for c in cells:
            assert c["memory_only"] is memory_only
            assert c["steps"] == c["full_steps"] + c["memory_only_steps"] > 0
            assert c["full_steps"] > 0
            if memory_only:  # 8 of every 16 actions executed: a full step, then memory-only steps until the next
                assert c["memory_only_steps"] > c["full_steps"]
            else:
                assert c["memory_only_steps"] == 0
            assert abs(c["rate_per_robot_hz"] - c["steps"] / 1.2 / c["robots"]) < 1e-9
            bar = c["all"]["p99_ms"] <= result["p99_bar_ms"] and c["rate_per_robot_hz"] >= 0.95 * result["hz"]
            assert c["meets"] is bar
            # the server computed for these robots; the load generator is a small share of the machine
            assert 0 < c["cpu"]["server_cores"] <= os.cpu_count() + 0.5
            assert 0 < c["cpu"]["client_cores"] <= os.cpu_count() + 0.5
        met = [c["robots"] for c in cells if c["meets"]]
        assert result[f"robots_per_server_{key}"] == (max(met) if met else 0)
    assert "server cores" in proc.stdout and result["gemm_roof_gflops_start"] > 0
