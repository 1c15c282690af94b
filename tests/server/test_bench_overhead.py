"""The serving-overhead benchmark (benchmarks/bench_overhead.py), run for real: the bundled checkpoint served on
loopback and the bare grpc.aio echo floors, a few steps each (so its timings mean nothing here; what is checked is
that every figure is derived from the round trips it measured). openpi's floors need their own interpreter
(`--openpi-python`): without one the benchmark leaves them out, as here."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_overhead_is_the_round_trip_less_the_model_and_the_grpc_floors_are_measured_beside_it(tmp_path):
    out = tmp_path / "bench_overhead.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_overhead.py"), "--steps", "8", "--rounds", "2"]
    cmd += ["--warmup", "2", "--work-ms", "5", "--json", str(out)]
    env = {k: v for k, v in os.environ.items() if k != "OPENPI_PYTHON"}
    proc = subprocess.run(cmd, env=dict(env, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["steps"] == 8 and result["work_ms"] == 5.0
    assert result["payload_bytes"]["raw"] == 224 * 224 * 3 > result["payload_bytes"]["jpeg"] > 0
    for kind in ("raw", "jpeg"):
        row = result["results"][kind]
        assert "openpi_no_work_round_trip" not in row and "target_overhead_le_openpi" not in row
        # the service answered every step with a chunk after the model ran, and the server's split adds up
        assert row["model"]["p50_ms"] > 0 and row["round_trip"]["p50_ms"] > row["model"]["p50_ms"]
        assert row["server_total"]["p50_ms"] >= row["model"]["p50_ms"]
        assert row["overhead"]["max_ms"] > 0 and row["server_preprocess"]["p50_ms"] > 0
        # the floors: the bare echo does no work, the "same work" echoes report theirs and are timed without it
        assert 0 < row["grpc_echo_round_trip"]["p50_ms"] < row["round_trip"]["p50_ms"]
        assert row["grpc_echo_same_work_overhead"]["p50_ms"] > 0
        assert row["grpc_echo_same_work_inline_overhead"]["p50_ms"] > 0
    split = result["in_process_split_p50_ms"]
    assert split["raw"]["validate_decode_ms"] > 0 and split["jpeg"]["validate_decode_ms"] > 0
    assert split["common"]["thread_hop_round_trip_ms"] > 0
    assert "service overhead (rtt - model)" in proc.stdout and "bare grpc.aio bidi echo" in proc.stdout
    assert "openpi websocket" not in proc.stdout
