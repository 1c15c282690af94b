"""The torch-against-ONNX-Runtime benchmark (benchmarks/bench_onnx.py), run for real on the bundled checkpoint: it is
the measurement behind the default runtime. Two repeats, so its timings mean nothing here; what is checked is that
every part was timed on both runtimes and that the verdict follows from those medians."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PARTS = {"vision", "backbone", "ego_retrieval", "world_retrieval", "denoiser", "perception", "observe", "dit_loop"}


@pytest.mark.slow
def test_every_part_is_timed_on_both_runtimes_and_the_faster_step_follows_from_the_medians(tmp_path):
    out = tmp_path / "bench_onnx.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_onnx.py"), "--repeats", "2", "--episodes", "1", "2"]
    cmd += ["--warmup-steps", "2", "--json", str(out)]
    proc = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert [r["episodes"] for r in result["runs"]] == [1, 2]
    for r in result["runs"]:
        assert set(r["parts"]) == PARTS | {"step"}
        for name, part in r["parts"].items():
            for runtime in ("torch", "onnx"):
                assert part[runtime]["p50_ms"] > 0, (name, runtime)
        step = r["parts"]["step"]
        faster = "onnx" if step["onnx"]["p50_ms"] < step["torch"]["p50_ms"] else "torch"
        assert result["faster_step"][str(r["episodes"])] == faster
        assert r["world_tokens"] > 0  # the warm-up steps filled the world memory the retrievals read
    assert "faster per step:" in proc.stdout
