"""The frames benchmark (benchmarks/bench_frames.py), run for real with a few repetitions (so its timings mean
nothing here; what is checked is what each way sends and that every figure comes from its own timings)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks" / "bench_frames.py"


def test_each_camera_is_sent_as_it_is_and_resized_on_the_client_to_the_models_size(tmp_path):
    out = tmp_path / "bench_frames.json"
    cmd = [
        sys.executable,
        str(BENCH),
        "--cameras",
        "224x224,96x160",
        "--reps",
        "5",
        "--rounds",
        "2",
        "--json",
        str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["model_size"] == 128  # the bundled checkpoint's input
    assert sorted(result["results"]) == ["224x224", "96x160"]
    for cam, row in result["results"].items():
        h, w = (int(v) for v in cam.split("x"))
        assert row["as_is"]["sent_hw"] == [h, w] and row["client_resized"]["sent_hw"] == [128, 128]
        for way in ("as_is", "client_resized"):
            assert row[way]["client_ms"] > 0 and row[way]["server_ms"] > 0 and row[way]["bytes"] > 0
        assert row["server_saving_ms"] == pytest.approx(row["as_is"]["server_ms"] - row["client_resized"]["server_ms"])
        assert row["bytes_ratio"] == pytest.approx(row["client_resized"]["bytes"] / row["as_is"]["bytes"])
    assert result["results"]["224x224"]["bytes_ratio"] < 1  # a smaller frame
    assert "client_resized" in proc.stdout


def test_a_camera_size_that_is_not_hxw_is_refused():
    proc = subprocess.run([sys.executable, str(BENCH), "--cameras", "224"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "224" in proc.stderr
