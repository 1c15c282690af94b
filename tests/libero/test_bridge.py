"""LIBERO episodes through a real ``atlasvla serve`` (bundled tiny checkpoint): ``python -m atlasvla_client.envs.libero
eval`` in the libero venv against the server on a loopback port, checked through its results JSON; and the
results bookkeeping (ranges, summaries, resuming) in this environment."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from atlasvla_client.envs.libero.run import EvalSettings, evaluate, format_table, parse_range, summarise
from tests.tooling import ServeProcess


@pytest.fixture(scope="module")
def server():
    srv = ServeProcess("--metrics-port", "-1", name="libero-serve")
    srv.wait_ready()
    yield srv
    srv.stop()


@pytest.mark.slow(seconds=29)
def test_a_short_libero_object_episode_runs_through_the_service_and_resumes(run_libero, server, tmp_path: Path):
    out = tmp_path / "results.json"
    videos = tmp_path / "videos"
    args = ["eval", "--target", server.target, "--suite", "libero_object", "--tasks", "0", "--max-steps", "12"]
    proc = run_libero(*args, "--init-states", "0", "--json", str(out), "--video", str(videos))
    assert "pick up the alphabet soup" in proc.stdout  # the per-task table

    doc = json.loads(out.read_text())
    assert doc["format"] == "atlasvla-libero-eval" and doc["suite"] == "libero_object"
    assert doc["protocol"]["max_steps"] == 12 and doc["protocol"]["num_steps_wait"] == 10
    assert doc["num_episodes"] == 1
    (ep,) = doc["episodes"]
    assert (ep["task_id"], ep["init_state"]) == (0, 0)
    assert isinstance(ep["success"], bool)
    assert ep["steps"] == 12 or (ep["success"] and 0 <= ep["steps"] < 12)
    # open loop over the served checkpoint's ServerInfo.execute_steps (the bundled one: the whole chunk of 16)
    assert doc["protocol"]["executor"] == {"mode": "open_loop", "open_loop_steps": 16}
    assert ep["inferences"] == math.ceil(ep["steps"] / 16)
    assert len(ep["latencies_ms"]) == ep["steps"]  # every step went to the service (step or observe)
    assert ep["latency_ms"]["p50_ms"] > 0 and ep["server_latency_ms"]["p50_ms"] > 0
    assert ep["episode_id"]
    assert Path(ep["video"]).is_file() and Path(ep["video"]).stat().st_size > 0
    assert doc["tasks"][0]["episodes"] == 1 and doc["latency_ms"]["max_ms"] >= doc["latency_ms"]["p50_ms"]

    # a second run with one more initial state keeps the first episode and runs only the new one
    run_libero(*args, "--init-states", "0-1", "--json", str(out))
    doc2 = json.loads(out.read_text())
    assert [(e["task_id"], e["init_state"]) for e in doc2["episodes"]] == [(0, 0), (0, 1)]
    assert doc2["episodes"][0]["episode_id"] == ep["episode_id"]
    assert doc2["episodes"][1]["episode_id"] != ep["episode_id"]


def test_ranges_parse_like_the_cli_documents():
    assert parse_range("0-9") == list(range(10))
    assert parse_range("3") == [3]
    assert parse_range("0,2,5-7,2") == [0, 2, 5, 6, 7]
    for bad in ("", "5-3", "-1", "a"):
        with pytest.raises(ValueError):
            parse_range(bad)


def _record(task: int, state: int, success: bool, steps: int, latencies: list) -> dict:
    return {
        "task_id": task,
        "init_state": state,
        "instruction": f"task {task}",
        "success": success,
        "steps": steps,
        "latencies_ms": latencies,
    }


def test_summary_counts_successes_per_task_and_pools_every_call_latency():
    doc = summarise(
        [_record(1, 0, True, 10, [1.0, 2.0]), _record(0, 1, False, 20, [3.0]), _record(0, 0, True, 30, [4.0])]
    )
    assert [(e["task_id"], e["init_state"]) for e in doc["episodes"]] == [(0, 0), (0, 1), (1, 0)]
    assert [(t["task_id"], t["successes"], t["episodes"]) for t in doc["tasks"]] == [(0, 1, 2), (1, 1, 1)]
    assert doc["tasks"][0]["mean_steps"] == 25 and doc["success_rate"] == pytest.approx(2 / 3)
    assert doc["latency_ms"]["max_ms"] == 4.0 and doc["latency_ms"]["p50_ms"] == 2.5
    table = format_table(dict(doc, suite="libero_object"))
    assert "1/2" in table and "task 1" in table


def test_a_results_file_of_another_protocol_is_not_resumed(tmp_path: Path):
    path = tmp_path / "r.json"
    old = EvalSettings("127.0.0.1:1", "libero_object", [0], [0], max_steps=50)
    path.write_text(
        json.dumps({"format": "atlasvla-libero-eval", "suite": "libero_object", "protocol": old.protocol()})
    )
    new = EvalSettings("127.0.0.1:1", "libero_object", [0], [0])  # the official 280 steps
    with pytest.raises(ValueError, match="protocol"):
        evaluate(new, str(path))
    # nothing pending: the document is rewritten from what the file holds, no episode runs
    done = json.loads(path.read_text())
    done["episodes"] = [_record(0, 0, False, 50, [1.0])]
    path.write_text(json.dumps(done))
    doc = evaluate(old, str(path))
    assert doc["num_episodes"] == 1 and doc["protocol"]["max_steps"] == 50
