"""The model benchmark (benchmarks/bench_model.py), run for real on the `tiny` preset: two repeats, so its timings
mean nothing here; what is checked is what it derives from them and the parameter count it reports."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_world_update_share_is_its_time_over_the_step_and_the_parameters_add_up(tmp_path):
    out = tmp_path / "bench_model.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_model.py"), "--threads", "1", "--repeats", "2"]
    cmd += ["--json", str(out)]
    proc = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["preset"] == "tiny" and result["world_capacity"] == 2048
    (row,) = result["rows"]
    assert row["threads"] == 1
    for b in ("1ep", "8ep"):
        share = row[f"world_update_full_ms_{b}"] / row[f"step_ms_{b}"]
        assert abs(row[f"world_update_share_{b}"] - share) < 1e-12 and 0 < share < 1
    assert abs(row["step_ms_per_ep_at_8"] - row["step_ms_8ep"] / 8) < 1e-9
    params = result["parameters"]
    assert params["total"] == sum(v for k, v in params.items() if k != "total") > 1_000_000
    assert "parameters:" in proc.stdout
