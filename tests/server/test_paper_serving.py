"""`atlasvla serve --preset paper --openvla-weights DIR --precision bfloat16` end to end on a reduced release (the
published layout with 2 blocks per tower and 1 LLaMA layer, full widths: ~1.2 GB written by
benchmarks/openvla_fixture.py once a run, tests/conftest.py), driven by benchmarks/bench_paper_cpu.py, the script of
the full-size run: a real server process, a real client, /proc memory, a drain with its snapshot, and a second
server resuming the episode."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow(seconds=57)


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_paper_cpu", ROOT / "benchmarks" / "bench_paper_cpu.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_paper_episode_is_served_snapshotted_on_drain_and_resumed_by_the_next_server(
    openvla_release, bench, tmp_path
):
    folder = openvla_release[0]  # the run's reduced release (tests/conftest.py), read only
    out = tmp_path / "result.json"
    args = ["--openvla", str(folder), "--steps", "2", "--resume", "--threads", "1", "--state-dir", str(tmp_path / "s")]
    code = bench.main(args + ["--drain-grace-s", "120", "--json", str(out)])
    r = json.loads(out.read_text())
    assert r["time_to_serving_s"] > r["load_s"] > 0
    steps = r["one_episode"]
    assert len(steps) == 2 and all(s["round_trip_s"] >= s["model_s"] > 0 for s in steps)
    feats = 2048 * 4096 * 4 + 16 * 4 * 4096 * 4  # the world memory's and the ego bank's float32 features
    assert feats < r["bytes"]["episode_state"] < 1.01 * feats
    assert r["peak_rss_bytes"] >= r["peak_rss_serving_bytes"] >= r["bytes"]["weights"]  # the weights were resident
    assert r["peak_rss_loading_bytes"] >= 0.9 * r["bytes"]["weights"]
    assert r["drain_exit"] == 0
    assert r["snapshot"]["files"] >= 1 and r["snapshot"]["bytes"] >= r["bytes"]["episode_state"] // 2
    assert r["snapshot"]["write_s"] is not None
    assert r["resume"]["resumed_step"] == 2 and r["resume"]["world_tokens"] > 0  # the third step, on the next server
    assert code == (0 if r["within_bound"] else 1)
    assert r["within_bound"] == (r["peak_rss_bytes"] <= r["rss_bound_bytes"])
