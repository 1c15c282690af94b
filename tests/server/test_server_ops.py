"""Operations: /metrics, health while loading and draining, reflection, SIGTERM drain, settings."""

from __future__ import annotations

import logging
import signal
import subprocess
import threading
import time
import urllib.request

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import (
    actions_of,
    families,
    gated_policy_step,
    make_settings,
    metric_samples,
    rpc_error,
    run_stream,
    serve_command,
    serve_subprocess,
    start_request,
    step_request,
    stub_for,
)

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


def health_status(channel, service: str = "") -> int:
    return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status


def scrape(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def test_metrics_and_server_info_name_the_served_runtime_and_precision(server):
    stub, ch = stub_for(server.target)
    with ch:
        info = stub.GetServerInfo(pb.GetServerInfoRequest())
    assert (info.runtime, info.precision) == ("torch", "float32")
    labels = dict(checkpoint_id=info.checkpoint_id, preset="tiny", runtime="torch", precision="float32")
    samples = metric_samples(scrape(server.metrics_port))
    assert samples[("atlasvla_model_info", frozenset(labels.items()))] == 1.0
    assert [k for k in samples if k[0] == "atlasvla_model_info"] == [("atlasvla_model_info", frozenset(labels.items()))]


def test_metrics_histograms_move(server):
    assert server.metrics_port
    before = metric_samples(scrape(server.metrics_port))
    stub, ch = stub_for(server.target)
    eid = stub.StartEpisode(start_request(70)).episode_id
    for i in range(3):
        stub.Step(step_request(eid, i, 70))
    stub.Step(step_request(eid, 2, 70))  # a replay: not a new latency sample
    rpc_error(stub.Step, step_request(eid, 9, 70))
    rpc_error(stub.Step, step_request("ep_missing", 0, 70))
    text = scrape(server.metrics_port)
    after = metric_samples(text)
    fams = families(text)
    for name in (
        "atlasvla_step_latency_seconds",
        "atlasvla_step_queue_seconds",
        "atlasvla_step_model_seconds",
        "atlasvla_batch_size",
    ):
        assert fams[name].type == "histogram", name
    for name in (
        "atlasvla_episodes_started",
        "atlasvla_episodes_ended",
        "atlasvla_episodes_expired",
        "atlasvla_errors",
    ):
        assert fams[name].type == "counter", name
    for name in ("atlasvla_active_episodes", "atlasvla_world_memory_occupancy"):
        assert fams[name].type == "gauge", name

    def delta(sample, labels=()):
        key = (sample, frozenset(labels))
        return after.get(key, 0.0) - before.get(key, 0.0)

    for h in ("atlasvla_step_latency_seconds", "atlasvla_step_queue_seconds", "atlasvla_step_model_seconds"):
        assert delta(h + "_count") == 3, h
        assert delta(h + "_sum") > 0 or h == "atlasvla_step_queue_seconds"
        assert delta(h + "_bucket", {("le", "+Inf")}) == 3
    assert delta("atlasvla_batch_size_count") >= 3
    assert delta("atlasvla_step_replays_total") == 1
    assert delta("atlasvla_episodes_started_total") == 1
    assert delta("atlasvla_errors_total", {("code", "FAILED_PRECONDITION")}) == 1
    assert delta("atlasvla_errors_total", {("code", "NOT_FOUND")}) == 1
    assert after[("atlasvla_active_episodes", frozenset())] >= 1
    assert 0 < after[("atlasvla_world_memory_occupancy", frozenset())] <= 1
    stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
    after2 = metric_samples(scrape(server.metrics_port))
    assert (
        after2[("atlasvla_episodes_ended_total", frozenset())]
        - before.get(("atlasvla_episodes_ended_total", frozenset()), 0.0)
        == 1
    )
    assert after2[("atlasvla_active_episodes", frozenset())] == after[("atlasvla_active_episodes", frozenset())] - 1
    ch.close()


def test_health_and_reflection(server):
    stub, ch = stub_for(server.target)
    assert health_status(ch) == SERVING
    assert health_status(ch, "atlasvla.v1.PolicyService") == SERVING
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    rstub = reflection_pb2_grpc.ServerReflectionStub(ch)
    resp = next(rstub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
    names = {s.name for s in resp.list_services_response.service}
    assert {"atlasvla.v1.PolicyService", "grpc.health.v1.Health"} <= names
    ch.close()


def test_not_serving_while_loading(policy):
    from atlasvla.server.background import BackgroundServer

    gate = threading.Event()

    def slow_loader():
        gate.wait(30)
        return policy

    srv = BackgroundServer(make_settings(), loader=slow_loader).start(wait_ready=False)
    try:
        stub, ch = stub_for(srv.target)
        assert health_status(ch) == NOT_SERVING
        err = rpc_error(stub.StartEpisode, start_request(71))
        assert err.code() == grpc.StatusCode.UNAVAILABLE and "loading" in err.details()
        gate.set()
        srv.run_coro(srv.server.wait_ready(), 30)
        assert health_status(ch) == SERVING
        eid = stub.StartEpisode(start_request(71)).episode_id
        assert stub.Step(step_request(eid, 0, 71)).step_index == 0
        ch.close()
    finally:
        gate.set()
        srv.stop()


def test_drain_in_process(make_server, policy):
    import asyncio
    import queue

    srv = make_server(drain_delay_s=60.0)  # ended below with skip_drain_delay (timing-independent)
    stub, ch = stub_for(srv.target)
    eid = stub.StartEpisode(start_request(72)).episode_id
    stub.Step(step_request(eid, 0, 72))
    sid = stub.StartEpisode(start_request(74)).episode_id
    q: "queue.Queue" = queue.Queue()
    stream = stub.StreamSteps(iter(q.get, None))
    q.put(step_request(sid, 0, 74))
    assert next(stream).step_index == 0
    fut = asyncio.run_coroutine_threadsafe(srv.server.drain(grace=30.0), srv.loop)
    time.sleep(0.2)
    assert health_status(ch) == NOT_SERVING
    err = rpc_error(stub.StartEpisode, start_request(73))
    assert err.code() == grpc.StatusCode.UNAVAILABLE and "draining" in err.details()
    assert stub.Step(step_request(eid, 1, 72)).step_index == 1  # live episodes finish their work
    q.put(step_request(sid, 1, 74))
    assert next(stream).step_index == 1  # open streams too, until the drain delay is over

    # hold the (real) model inside a step, then end the delay: the drain must wait for that step
    result: dict[str, pb.StepResponse] = {}
    with gated_policy_step(policy) as entered:
        t = threading.Thread(target=lambda: result.setdefault("r", stub.Step(step_request(eid, 2, 72), timeout=60)))
        t.start()
        assert entered.wait(30)
        srv.loop.call_soon_threadsafe(srv.server.skip_drain_delay)
        with pytest.raises(grpc.RpcError) as ei:
            next(stream)  # idle streams are closed
        assert ei.value.code() == grpc.StatusCode.UNAVAILABLE and "draining" in ei.value.details()
        time.sleep(0.3)
        assert not fut.done()  # still waiting for the in-flight step
    t.join(60)
    assert result["r"].step_index == 2  # the in-flight step completed
    fut.result(30)
    q.put(None)
    err = rpc_error(stub.Step, step_request(eid, 3, 72), timeout=5)
    assert err.code() == grpc.StatusCode.UNAVAILABLE
    ch.close()


def test_sigterm_drains_and_exits(tmp_path):
    stderr_path = tmp_path / "stderr.log"
    args = ("--drain-delay-s", "30", "--drain-grace-s", "30")
    with serve_subprocess(*args, stderr_path=stderr_path, env={"ATLASVLA_MAX_EPISODES": "4"}) as (proc, target):
        stub, ch = stub_for(target)
        info = stub.GetServerInfo(pb.GetServerInfoRequest())
        assert info.max_episodes == 4  # from the environment
        eid = stub.StartEpisode(start_request(80)).episode_id
        stub.Step(step_request(eid, 0, 80))
        result = {}

        def in_flight():
            try:
                result["resp"] = stub.Step(step_request(eid, 1, 80), timeout=30)
            except grpc.RpcError as exc:
                result["err"] = exc

        t = threading.Thread(target=in_flight)
        t.start()
        time.sleep(0.005)
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.2)
        assert health_status(ch) == NOT_SERVING  # at once, while live episodes still finish
        err = rpc_error(stub.StartEpisode, start_request(81))
        assert err.code() == grpc.StatusCode.UNAVAILABLE
        t.join(60)
        assert "resp" in result, result.get("err")
        assert result["resp"].step_index == 1  # the in-flight step finished
        proc.send_signal(signal.SIGTERM)  # a second SIGTERM ends the drain delay early
        assert proc.wait(30) == 0
        assert proc.stdout is not None
        rest = proc.stdout.read()
        assert "stopped" in rest
        ch.close()
    log = stderr_path.read_text()
    assert "draining" in log and "Traceback" not in log


def test_a_served_process_freezes_its_startup_objects_and_keeps_serving(tmp_path):
    """Once ready, `atlasvla serve` moves the objects of startup (model, libraries) out of the garbage
    collector's full passes, which would otherwise scan them all while every step in flight waits."""
    import re

    stderr_path = tmp_path / "stderr.log"
    with serve_subprocess(stderr_path=stderr_path) as (proc, target):
        stub, ch = stub_for(target)
        eid = stub.StartEpisode(start_request(90)).episode_id
        for t in range(3):
            assert stub.Step(step_request(eid, t, 90)).step_index == t
        ch.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    found = re.search(r"moved (\d+) startup objects out of the garbage collector", stderr_path.read_text())
    assert found, stderr_path.read_text()[-2000:]
    assert int(found.group(1)) > 10_000  # the model's modules and tensors, torch, grpc


def test_settings_flags_over_env(monkeypatch):
    import argparse

    from atlasvla.server.serve import add_arguments
    from atlasvla.server.settings import settings_from_args

    monkeypatch.setenv("ATLASVLA_PORT", "6000")
    monkeypatch.setenv("ATLASVLA_MAX_BATCH", "4")
    monkeypatch.setenv("ATLASVLA_HOST", "0.0.0.0")
    p = argparse.ArgumentParser()
    add_arguments(p)
    s = settings_from_args(p.parse_args(["--port", "7000", "--preset", "tiny", "--max-batch-wait-ms", "2.5"]))
    assert s.port == 7000 and s.max_batch == 4 and s.host == "0.0.0.0"
    assert s.preset == "tiny" and s.max_batch_wait_ms == 2.5 and s.threads == 1
    with pytest.raises(ValueError):  # pydantic's ValidationError
        settings_from_args(p.parse_args(["--preset", "tiny", "--checkpoint", "/x"]))
    with pytest.raises(ValueError):
        settings_from_args(p.parse_args(["--tls-cert", "a.pem"]))


def test_deploy_files_match_the_metrics():
    """The Grafana dashboard and the scrape config refer only to metrics and ports the server has."""
    import json
    import re
    from pathlib import Path

    from atlasvla.server.metrics import ServiceMetrics
    from atlasvla.server.settings import ServerSettings

    root = Path(__file__).resolve().parents[2]
    dash = json.loads((root / "deploy/grafana/dashboards/atlasvla.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]
    used = {re.sub(r"_(bucket|sum|count)$", "", m) for e in exprs for m in re.findall(r"atlasvla_[a-z_]+", e)}
    m = ServiceMetrics()
    known = set()
    for fam in m.registry.collect():
        known.add(fam.name)
        if fam.type == "counter":
            known.add(fam.name + "_total")  # labelled counters have no samples before first use
        known.update(s.name for s in fam.samples)
    assert used and used <= known, used - known
    port = ServerSettings.model_fields["metrics_port"].default
    assert f":{port}" in (root / "deploy/prometheus/prometheus.yml").read_text()
    assert f'ATLASVLA_METRICS_PORT: "{port}"' in (root / "deploy/k8s/atlasvla.yaml").read_text()
    assert f"EXPOSE 50051 {port}" in (root / "Dockerfile").read_text()


def test_bad_checkpoint_exits_with_a_clear_error(tmp_path):
    cmd = serve_command("--checkpoint", str(tmp_path / "missing"), "--port", "0", "--metrics-port", "-1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "could not load the policy" in proc.stderr
    assert "listening on" in proc.stdout  # ports were bound; health said NOT_SERVING meanwhile


def test_a_server_warms_up_before_serving_and_the_warm_up_changes_no_actions(policy, caplog):
    from atlasvla.server.background import BackgroundServer

    got = {}
    for warm in (True, False):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="atlasvla.server.warmup"):
            with BackgroundServer(make_settings(warm_up=warm), policy=policy) as srv:
                stub, ch = stub_for(srv.target)
                with ch:
                    _, responses = run_stream(stub, seed=3, steps=3)
        got[warm] = np.stack([actions_of(r) for r in responses])
        said = [r.getMessage() for r in caplog.records if r.name == "atlasvla.server.warmup"]
        assert len(said) == (1 if warm else 0) and (not warm or "3 throwaway steps" in said[0]), said
    np.testing.assert_array_equal(got[True], got[False])
