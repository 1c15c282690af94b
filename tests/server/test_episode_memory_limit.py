"""`--max-episodes` is lowered to what fits in memory: one episode's state is measured once the model is loaded,
and StartEpisode beyond what fits is RESOURCE_EXHAUSTED with the figures (real servers on loopback)."""

from __future__ import annotations

import logging
import urllib.request

import grpc
import numpy as np
import pytest
import torch

from atlasvla.server.background import BackgroundServer
from atlasvla.server.capacity import available_memory, episodes_that_fit, state_bytes
from atlasvla.server.snapshots import flatten_tensors
from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import make_settings, metric_samples, rpc_error, start_request, step_request, stub_for


def _state_bytes(state) -> int:
    return sum(int(t.nbytes) for t in flatten_tensors(state).values())


def _scrape(port: int) -> dict:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return metric_samples(r.read().decode())


def _fresh_state(policy):
    from atlasvla.model.policy import EpisodeSpec

    return policy.new_state([EpisodeSpec("x", 60.0, 60.0, 32.0, 24.0, 64, 48, np.eye(4, dtype=np.float32))])


def test_start_episode_beyond_what_fits_in_memory_is_resource_exhausted_naming_the_figures(policy, caplog):
    per_episode = _state_bytes(_fresh_state(policy))
    # with batches of one, n episodes need n + 2 states (a batch's stacked input and new state): 4.5 -> 2 fit
    budget = 4 * per_episode + per_episode // 2
    settings = make_settings(max_batch=1, memory_budget_bytes=budget, metrics_port=0)
    with caplog.at_level(logging.INFO, logger="atlasvla.server"):
        srv = BackgroundServer(settings, policy=policy).start()
    try:
        stub, ch = stub_for(srv.target)
        assert stub.GetServerInfo(pb.GetServerInfoRequest()).max_episodes == 2
        first = stub.StartEpisode(start_request(1)).episode_id
        stub.StartEpisode(start_request(2))
        err = rpc_error(stub.StartEpisode, start_request(3))
        gauges = _scrape(srv.metrics_port)
        stub.EndEpisode(pb.EndEpisodeRequest(episode_id=first))
        third = stub.StartEpisode(start_request(3)).episode_id  # a slot freed is a slot again
        assert stub.Step(step_request(third, 0, 3)).step_index == 0
        ch.close()
    finally:
        srv.stop()
    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    said = err.details()
    assert "maximum of 2 episodes" in said and "all that fit in memory" in said, said
    assert f"{per_episode / 1e6:.1f} MB per episode state" in said and "--memory-budget-bytes" in said, said
    assert "--max-episodes 64" in said, said
    assert gauges[("atlasvla_episode_limit", frozenset())] == 2
    assert gauges[("atlasvla_episode_state_bytes", frozenset())] == per_episode
    assert gauges[("atlasvla_memory_budget_bytes", frozenset())] == budget
    assert gauges[("atlasvla_max_episodes", frozenset())] == 64  # as configured
    logged = [r.getMessage() for r in caplog.records if "episode limit" in r.getMessage()]
    assert len(logged) == 1 and "episode limit 2 (memory: 2 fit)" in logged[0], logged


def test_with_memory_to_spare_the_limit_is_max_episodes_and_the_budget_is_measured(make_server, policy):
    srv = make_server(metrics_port=0, max_episodes=5)
    stub, ch = stub_for(srv.target)
    with ch:
        assert stub.GetServerInfo(pb.GetServerInfoRequest()).max_episodes == 5
        ids = [stub.StartEpisode(start_request(s)).episode_id for s in range(5)]
        err = rpc_error(stub.StartEpisode, start_request(9))
        gauges = _scrape(srv.metrics_port)
        for eid in ids:
            stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert err.details() == "server holds its maximum of 5 episodes; end one or retry later"
    available, _ = available_memory(torch.device("cpu"))
    budget = gauges[("atlasvla_memory_budget_bytes", frozenset())]
    assert 0 < budget < available + (1 << 30)  # MemAvailable (or a cgroup's headroom) at start, less the reserve
    assert gauges[("atlasvla_episode_limit", frozenset())] == 5


def test_a_server_where_not_one_episode_fits_does_not_start(policy):
    srv = BackgroundServer(make_settings(memory_budget_bytes=1024), policy=policy)
    with pytest.raises(RuntimeError, match="not one episode fits in memory") as ei:
        srv.start()
    srv.stop()
    assert "per episode state" in str(ei.value) and "--memory-budget-bytes" in str(ei.value)


def test_a_stepped_episode_holds_as_many_bytes_as_a_fresh_one(policy):
    """The limit is measured on a fresh state: the memories are allocated at full capacity and never grow."""
    from atlasvla.model.policy import Observation

    from .server_helpers import depth_map, ee_pose, frame

    state = _fresh_state(policy)
    fresh = state_bytes(state)
    for t in range(3):
        obs = Observation(rgb=frame(1, t), ee_pose=ee_pose(t), gripper=0.0, step=t, depth=depth_map(1, t))
        state = policy.step(state, [obs]).state
    assert state_bytes(state) == fresh
    total, world, ego = fresh
    assert world + ego < total and world > 0.9 * total  # the world memory is most of it


def test_episodes_that_fit_leave_room_for_a_batchs_two_working_copies():
    mb = 10**6
    assert episodes_that_fit(100 * mb, mb, max_batch=8) == 84  # 84 + 2 x 8 = 100
    assert episodes_that_fit(9 * mb, mb, max_batch=8) == 3  # 3 + 2 x 3 = 9
    assert episodes_that_fit(2 * mb, mb, max_batch=1) == 0


def test_a_cgroup_memory_limit_below_mem_available_sets_the_budget(monkeypatch, tmp_path):
    """In a container /proc/meminfo shows the host's memory; the cgroup's limit less its working set (usage
    without the inactive page cache) is what the episodes may take."""
    from atlasvla.server import capacity

    gib = 1 << 30
    (tmp_path / "memory.max").write_text(f"{2 * gib}\n")
    (tmp_path / "memory.current").write_text(f"{gib + gib // 2}\n")
    (tmp_path / "memory.stat").write_text(f"anon 100\ninactive_file {gib // 2}\nactive_file 7\n")
    monkeypatch.setattr(capacity, "_CGROUP_V2", tmp_path)
    monkeypatch.setattr(capacity, "_mem_available", lambda: 64 * gib)
    assert available_memory(torch.device("cpu")) == (gib, "headroom of the cgroup memory limit 1.1 GB")
    (tmp_path / "memory.max").write_text("max\n")  # no limit: MemAvailable
    monkeypatch.setattr(capacity, "_CGROUP_V1", tmp_path / "absent")
    assert available_memory(torch.device("cpu"))[0] == 64 * gib


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_cuda_the_budget_is_the_devices_free_memory():  # pragma: no cover - no GPU on CI
    free, _total = torch.cuda.mem_get_info()
    available, where = available_memory(torch.device("cuda"))
    assert available >= free and "free memory" in where
