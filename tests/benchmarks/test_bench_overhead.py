"""The serving-overhead benchmark (benchmarks/bench_overhead.py), run for real: the bundled checkpoint served on
loopback over StreamSteps and unary Step, and the bare grpc.aio floors, a few steps each (so its timings mean nothing
here; what is checked is that every figure is derived from the round trips it measured, and that the floors answer
as much as the service does). openpi's floors need their own interpreter (`--openpi-python`): without one the
benchmark leaves them out, as here."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_overhead_is_the_round_trip_less_the_model_and_grpcs_floor_is_measured_beside_it(tmp_path):
    out = tmp_path / "bench_overhead.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_overhead.py"), "--steps", "8", "--rounds", "2"]
    cmd += ["--warmup", "2", "--work-ms", "5", "--factors", "--client-resize", "--json", str(out)]
    env = {k: v for k, v in os.environ.items() if k != "OPENPI_PYTHON"}
    proc = subprocess.run(cmd, env=dict(env, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["steps"] == 8 and result["work_ms"] == 5.0 and result["loop"] == "uvloop"
    assert result["payload_bytes"]["raw"] == 224 * 224 * 3 > result["payload_bytes"]["jpeg"] > 0
    assert 100 < result["reply_bytes"] < 4096  # the service's StepResponse: a 16 x 7 chunk and its metadata
    # --client-resize: the JPEG of the frame at the bundled model's 128 x 128, as a resize_to_model client sends it
    assert 0 < result["payload_bytes"]["jpeg_model"] < result["payload_bytes"]["jpeg"]
    assert "jpeg_model 128x128" in proc.stdout
    cells = ["jpeg/stream", "jpeg/unary", "jpeg_model/stream", "jpeg_model/unary", "raw/stream", "raw/unary"]
    assert sorted(result["results"]) == cells
    for cell, row in result["results"].items():
        assert "openpi_no_work_round_trip" not in row
        # the service answered every step with a chunk after the model ran, and the server's split adds up
        assert row["model"]["p50_ms"] > 0 and row["round_trip"]["p50_ms"] > row["model"]["p50_ms"]
        assert row["server_total"]["p50_ms"] >= row["model"]["p50_ms"]
        assert row["overhead"]["max_ms"] > 0 and row["server_preprocess"]["p50_ms"] > 0
        # the floors: no work, then the same work on a worker thread, timed without it
        assert 0 < row["grpc_no_work_round_trip"]["p50_ms"] < row["round_trip"]["p50_ms"]
        assert row["grpc_floor"]["p50_ms"] > 0
        ratio = row["overhead"]["p50_ms"] / row["grpc_floor"]["p50_ms"]
        assert row["overhead_over_grpc_floor_p50"] == pytest.approx(ratio)
        factors = [k for k in row if k.startswith("floor_factor_")]
        assert len(factors) == (6 if cell.endswith("stream") else 0)  # the factor study runs on the stream
        if cell.endswith("stream"):  # the service's own hand-off and the synchronous server answered, work timed
            for name in ("small_uvloop_queue", "small_sync"):
                assert 0 < row[f"floor_factor_{name}"]["p50_ms"] < row["round_trip"]["p50_ms"]
    split = result["in_process_split_p50_ms"]
    assert split["raw"]["validate_decode_ms"] > 0 and split["jpeg"]["validate_decode_ms"] > 0
    assert split["jpeg_model"]["resize_ms"] < split["jpeg"]["resize_ms"]  # a frame at the model's size: no resize
    assert split["common"]["thread_hop_round_trip_ms"] > 0
    assert "service overhead (rtt - model)" in proc.stdout and "gRPC floor: same work on a thread" in proc.stdout
    assert "overhead / gRPC floor (p50)" in proc.stdout and "openpi websocket" not in proc.stdout
    assert "uvloop, sync" in proc.stdout and "uvloop, aio-queue" in proc.stdout
