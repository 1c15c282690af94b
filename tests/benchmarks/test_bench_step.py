"""The step-efficiency benchmark (benchmarks/bench_step.py) with ONNX Runtime rows: run for real on the bundled
checkpoint (one repeat, so its timings mean nothing here; what is checked is what it counts and reports)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_onnx_rows_count_the_same_work_as_torch_report_both_roofs_and_compare_exports(tmp_path):
    out = tmp_path / "bench_step.json"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_step.py"), "--repeats", "1", "--batch", "1", "2"]
    # the reference export is the same folder: identical graphs must give identical actions
    cmd += ["--warmup-steps", "2", "--onnx", str(tmp_path / "onnx"), "--onnx-reference", str(tmp_path / "onnx")]
    cmd += ["--json", str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "onnx" / "manifest.json").exists()  # exported into the empty folder it was given
    result = json.loads(out.read_text())
    assert set(result["ort_roof_gflops_at_start"]) == {"1"}
    rows = {(r["impl"], r["batch"]): r for r in result["rows"]}
    assert set(rows) == {(impl, b) for impl in ("current", "onnx", "onnx-ref") for b in (1, 2)}
    for batch in (1, 2):
        t, o, ref = rows["current", batch], rows["onnx", batch], rows["onnx-ref", batch]
        assert ref["runtime"] == "onnx" and ref["gflop"] == o["gflop"]
        assert o["max_abs_action_diff_vs_onnx_reference"] == 0.0
        assert o["speedup_vs_onnx_reference"] == ref["step_ms"] / o["step_ms"]
        assert set(o["part_speedup_vs_onnx_reference"]) <= set(o["parts"])
        # the same weights and observations: the same FLOPs, counted on the torch twin (the retrievals' share
        # follows the world memory's token count, which float rounding in the warm-up steps can shift)
        assert abs(o["gflop"] - t["gflop"]) <= 1e-2 * t["gflop"]
        assert set(o["parts"]) == {"preprocess", "perception", "memory", "retrieval", "dit", "other"}
        assert "perception" not in t["parts"] and "vision" in t["parts"]
        torch_perception = sum(t["parts"][p]["gflop"] for p in ("vision", "depth", "keypoints", "backbone"))
        assert o["parts"]["perception"]["gflop"] >= torch_perception  # plus the lifting MLPs the graph holds
        assert abs(sum(v["gflop"] for v in o["parts"].values()) - o["gflop"]) <= 0.02 * o["gflop"]
        assert o["parts"]["dit"]["gflop"] == t["parts"]["dit"]["gflop"]
        assert o["max_abs_action_diff_vs_current"] < 1e-4
        # the time inside the graphs is part of the parts that call them, and the ceiling ratio follows from it
        assert "graphs_cpu_ms" not in t
        inside = sum(o["parts"][p]["cpu_ms"] for p in ("perception", "retrieval", "dit"))
        assert 0 < o["graphs_cpu_ms"] <= inside
        ceiling = o["gflop"] / (o["graphs_cpu_ms"] / 1e3) / o["roof_gflops_cpu"]
        assert abs(o["roof_ratio_graphs_only"] - ceiling) < 1e-9 and o["roof_ratio_graphs_only"] > o["roof_ratio_cpu"]
        for r in (t, o, ref):
            assert r["ort_roof_gflops"] > 0 and r["roof_gflops"] > 0
            best = r["gflops"] / max(r["roof_gflops"], r["ort_roof_gflops"])
            assert abs(r["roof_ratio_best"] - best) < 1e-9
    assert "parts: preprocess" in proc.stdout and "ORT roof" in proc.stdout and "vs the reference export" in proc.stdout
    assert "inside the graphs" in proc.stdout
