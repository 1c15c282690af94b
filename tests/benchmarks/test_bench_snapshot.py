"""The episode-snapshot benchmark (benchmarks/bench_snapshot.py), run for real with the server's snapshot code: it
fails unless every restored state equals the written one; what is checked here is what it reports of the files."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_a_snapshot_holds_the_whole_world_memory_and_its_size_is_what_was_written(tmp_path):
    out = tmp_path / "bench_snapshot.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_snapshot.py"), "--steps", "3", "--repeats", "2"]
    cmd += ["--dir", str(tmp_path / "state"), "--json", str(out)]
    proc = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    empty, stepped = result["results"]["empty memory"], result["results"]["after 3 steps"]
    assert (empty["steps"], stepped["steps"]) == (0, 3)
    assert empty["world_tokens"] == 0 < stepped["world_tokens"]
    for r in (empty, stepped):
        assert r["snapshot_bytes"] == r["tensors_bytes"] + r["manifest_bytes"]
        assert r["tensors_bytes"] >= 2048 * 128 * 4  # the world memory's feature table alone, float32
        assert r["write_ms"]["p50_ms"] > 0 and r["restore_ms"]["p50_ms"] > 0
    assert "restore p50 ms" in proc.stdout
