"""Episodes survive a restart: ``--state-dir`` snapshots written on drain and every N steps, resumed at start.

Real loopback servers on port 0 with ``tmp_path`` state directories; the crash test kills an ``atlasvla serve``
subprocess with SIGKILL. Resumed episodes are compared with a control episode fed the same frames (same seed,
so the same DDIM noise) on a server that never restarted: the actions must be equal bit for bit.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import subprocess
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from atlasvla_client._proto import policy_pb2 as pb

from .server_helpers import (
    TINY_SERVE_ARGS,
    actions_of,
    make_settings,
    rpc_error,
    serve_command,
    serve_subprocess,
    start_request,
    step_request,
    stub_for,
)

A = [("authorization", "Bearer token-alpha")]
B = [("authorization", "Bearer token-bravo")]


def control_actions(make_server, seed: int, steps: int) -> list[np.ndarray]:
    """Actions of an episode that no restart interrupts, on a server without a state directory."""
    srv = make_server()
    stub, ch = stub_for(srv.target)
    eid = stub.StartEpisode(start_request(seed)).episode_id
    out = [actions_of(stub.Step(step_request(eid, i, seed))) for i in range(steps)]
    ch.close()
    srv.stop()
    return out


def manifest(state_dir: Path, episode_id: str) -> dict:
    return json.loads((state_dir / f"{episode_id}.json").read_text())


def refusals(caplog) -> list[str]:
    return [
        r.getMessage()
        for r in caplog.records
        if r.name == "atlasvla.server.snapshots" and " refused: " in r.getMessage()
    ]


def health(channel) -> int:
    return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10).status


def test_drain_then_restart_resumes_with_exact_actions(make_server, tmp_path):
    state_dir = tmp_path / "state"
    control = control_actions(make_server, seed=11, steps=8)

    srv = make_server(state_dir=str(state_dir), snapshot_every_steps=2)
    stub, ch = stub_for(srv.target)
    eid = stub.StartEpisode(start_request(11)).episode_id
    first = [actions_of(stub.Step(step_request(eid, i, 11))) for i in range(5)]
    fresh = stub.StartEpisode(start_request(12)).episode_id  # no step yet: empty memory
    ended = stub.StartEpisode(start_request(13)).episode_id
    for i in range(2):
        stub.Step(step_request(ended, i, 13))
    stub.EndEpisode(pb.EndEpisodeRequest(episode_id=ended))
    ch.close()
    srv.stop()  # drain: every live episode is written
    assert manifest(state_dir, eid)["next_step"] == 5
    assert manifest(state_dir, fresh)["next_step"] == 0
    assert not list(state_dir.glob(f"{ended}*")), "an ended episode's snapshot is deleted"
    assert not list(state_dir.glob("*.tmp"))

    t_restart = time.monotonic()
    srv2 = make_server(state_dir=str(state_dir), max_episodes=2)
    stub, ch = stub_for(srv2.target)
    resumed = {ep.episode_id: ep for ep in srv2.server.store.episodes()}
    assert set(resumed) == {eid, fresh}
    assert all(ep.last_seen >= t_restart for ep in resumed.values())  # the idle clock restarts at resume
    # --max-episodes counts the resumed episodes
    err = rpc_error(stub.StartEpisode, start_request(14))
    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    # the last response is still answered as a replay, then the episode goes on exactly as the control did
    replay = stub.Step(step_request(eid, 4, 11))
    assert replay.replayed and np.array_equal(actions_of(replay), control[4])
    rest = [actions_of(stub.Step(step_request(eid, i, 11))) for i in range(5, 8)]
    for i, (got, want) in enumerate(zip(first + rest, control)):
        assert got.dtype == want.dtype and np.array_equal(got, want), f"step {i} differs"
    assert stub.Step(step_request(fresh, 0, 12)).step_index == 0
    err = rpc_error(stub.Step, step_request(ended, 2, 13))
    assert err.code() == grpc.StatusCode.NOT_FOUND
    summary = stub.EndEpisode(pb.EndEpisodeRequest(episode_id=eid))
    assert summary.steps == 8 and summary.latency.max_ms > 0  # latencies from before the restart kept
    assert srv2.server.metrics.episodes_resumed._value.get() == 2
    ch.close()
    srv2.stop()
    assert not (state_dir / f"{eid}.json").exists()
    assert (state_dir / f"{fresh}.json").exists()


def test_a_resumed_episode_keeps_its_owner(make_server, tmp_path):
    tokens = tmp_path / "tokens.json"
    tokens.write_text(json.dumps({"token-alpha": "robot-a", "token-bravo": "robot-b"}))
    state_dir = str(tmp_path / "state")
    srv = make_server(auth_tokens_file=str(tokens), state_dir=state_dir)
    stub, ch = stub_for(srv.target)
    ea = stub.StartEpisode(start_request(20), metadata=A).episode_id
    stub.Step(step_request(ea, 0, 20), metadata=A)
    ch.close()
    srv.stop()

    srv2 = make_server(auth_tokens_file=str(tokens), state_dir=state_dir)
    stub, ch = stub_for(srv2.target)
    for call in (
        lambda: stub.Step(step_request(ea, 1, 20), metadata=B),
        lambda: stub.EndEpisode(pb.EndEpisodeRequest(episode_id=ea), metadata=B),
    ):
        err = rpc_error(call)
        assert err.code() == grpc.StatusCode.PERMISSION_DENIED and "another robot" in err.details()
    assert stub.Step(step_request(ea, 1, 20), metadata=A).step_index == 1
    assert srv2.server.store.episodes()[0].robot_id == "robot-a"
    ch.close()


def _rewrite_manifest(path: Path, **changes) -> None:
    from atlasvla.server.snapshots import manifest_checksum

    m = json.loads(path.read_text())
    m.update(changes)
    m["manifest_sha256"] = manifest_checksum(m)
    path.write_text(json.dumps(m))


def _drop_a_state_tensor(state_dir: Path, episode_id: str) -> None:
    """A snapshot that is intact on disk but holds a state of another model (one tensor fewer)."""
    import hashlib

    from safetensors.torch import load, save

    mpath = state_dir / f"{episode_id}.json"
    m = json.loads(mpath.read_text())
    tpath = state_dir / m["tensors"]["file"]
    tensors = load(tpath.read_bytes())
    del tensors["state.memory.ego.count"]
    data = save(tensors)
    tpath.write_bytes(data)
    _rewrite_manifest(
        mpath, tensors={"file": tpath.name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    )


def test_bad_snapshots_are_refused_one_line_each_and_the_rest_resume(make_server, tmp_path, caplog):
    state_dir = tmp_path / "state"
    srv = make_server(state_dir=str(state_dir))
    stub, ch = stub_for(srv.target)
    ids = []
    for seed in range(30, 38):
        eid = stub.StartEpisode(start_request(seed)).episode_id
        for i in range(2):
            stub.Step(step_request(eid, i, seed))
        ids.append(eid)
    ch.close()
    srv.stop()

    def tensors_file(eid: str) -> Path:
        return state_dir / manifest(state_dir, eid)["tensors"]["file"]

    damage = {
        "manifest is not valid JSON": lambda e: (state_dir / f"{e}.json").write_text(
            (state_dir / f"{e}.json").read_text()[:200]
        ),
        "truncated": lambda e: tensors_file(e).write_bytes(tensors_file(e).read_bytes()[:5000]),
        "tensors file .* checksum mismatch": lambda e: _flip_byte(tensors_file(e)),
        "format version 2": lambda e: _rewrite_manifest(state_dir / f"{e}.json", format_version=2),
        "written by checkpoint 'other:ckpt'": lambda e: _rewrite_manifest(
            state_dir / f"{e}.json", checkpoint_id="other:ckpt"
        ),
        "manifest checksum mismatch": lambda e: _edit_without_checksum(state_dir / f"{e}.json"),
        "state tensors do not match this model": lambda e: _drop_a_state_tensor(state_dir, e),
    }
    bad = dict(zip(ids, damage))
    for eid, kind in bad.items():
        damage[kind](eid)
    good = ids[len(damage) :]
    assert len(good) == 1

    caplog.set_level(logging.INFO, logger="atlasvla")
    srv2 = make_server(state_dir=str(state_dir))
    stub, ch = stub_for(srv2.target)
    assert health(ch) == health_pb2.HealthCheckResponse.SERVING
    refused = refusals(caplog)
    assert len(refused) == len(bad), "\n".join(refused)
    import re

    for eid, kind in bad.items():
        lines = [m for m in refused if eid in m]
        assert len(lines) == 1 and re.search(kind, lines[0]), (kind, lines)
        err = rpc_error(stub.Step, step_request(eid, 2, 30))
        assert err.code() == grpc.StatusCode.NOT_FOUND  # never half-loaded
        assert (state_dir / "rejected" / f"{eid}.json").exists()
    assert [ep.episode_id for ep in srv2.server.store.episodes()] == good
    assert stub.Step(step_request(good[0], 2, 37)).step_index == 2
    assert srv2.server.metrics.snapshots_rejected._value.get() == len(bad)
    ch.close()


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _edit_without_checksum(path: Path) -> None:
    m = json.loads(path.read_text())
    m["next_step"] = 1
    path.write_text(json.dumps(m))


def test_snapshots_beyond_max_episodes_are_refused(make_server, tmp_path, caplog):
    state_dir = str(tmp_path / "state")
    srv = make_server(state_dir=state_dir)
    stub, ch = stub_for(srv.target)
    for seed in (40, 41, 42):
        stub.StartEpisode(start_request(seed))
    ch.close()
    srv.stop()
    caplog.set_level(logging.INFO, logger="atlasvla")
    srv2 = make_server(state_dir=state_dir, max_episodes=2)
    assert len(srv2.server.store) == 2
    refused = refusals(caplog)
    assert len(refused) == 1 and "maximum of 2 episodes" in refused[0]


def test_snapshot_settings(monkeypatch):
    with pytest.raises(ValueError):
        make_settings(snapshot_every_steps=5)  # needs --state-dir
    monkeypatch.setenv("ATLASVLA_STATE_DIR", "/var/lib/atlasvla")
    monkeypatch.setenv("ATLASVLA_SNAPSHOT_EVERY_STEPS", "5")
    s = make_settings()
    assert s.state_dir == "/var/lib/atlasvla" and s.snapshot_every_steps == 5


def test_unwritable_state_dir_stops_the_start(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cmd = serve_command(*TINY_SERVE_ARGS, "--state-dir", str(blocker / "state"))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "could not start" in proc.stderr, proc.stderr


def _serve(state_dir: Path, log_path: Path) -> contextlib.AbstractContextManager[tuple[subprocess.Popen[str], str]]:
    """A ready ``atlasvla serve`` subprocess snapshotting every 3 steps into ``state_dir``: (process, target)."""
    args = ("--max-batch", "1", "--state-dir", str(state_dir), "--snapshot-every-steps", "3")
    return serve_subprocess(*args, stderr_path=log_path)


def _wait_for_snapshot(state_dir: Path, episode_id: str, next_step: int, timeout: float = 30.0) -> None:
    path = state_dir / f"{episode_id}.json"
    deadline = time.time() + timeout
    while time.time() < deadline:
        if path.exists() and json.loads(path.read_text())["next_step"] == next_step:
            return
        time.sleep(0.05)
    raise AssertionError(f"no snapshot of {episode_id} at step {next_step}")


def test_kill_9_resumes_from_the_last_periodic_snapshot(tmp_path):
    state_dir = tmp_path / "state"
    log_path = tmp_path / "stderr.log"
    with _serve(state_dir, log_path) as (proc, target):
        stub, ch = stub_for(target)
        eid = stub.StartEpisode(start_request(60)).episode_id
        for i in range(7):  # snapshots after steps 2 and 5 (next step_index 3 and 6)
            stub.Step(step_request(eid, i, 60))
        # the control: the same frames and seed, stepped without interruption in the same process
        cid = stub.StartEpisode(start_request(60)).episode_id
        control = [actions_of(stub.Step(step_request(cid, i, 60))) for i in range(10)]
        _wait_for_snapshot(state_dir, eid, 6)
        ch.close()
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL

    with _serve(state_dir, log_path) as (proc, target):
        stub, ch = stub_for(target)
        err = rpc_error(stub.Step, step_request(eid, 7, 60))  # step 6 was lost with the process
        assert err.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "expected 6" in err.details() and "snapshot" in err.details(), err.details()
        resent = [actions_of(stub.Step(step_request(eid, i, 60))) for i in range(6, 10)]
        for i, got in zip(range(6, 10), resent):
            assert np.array_equal(got, control[i]), f"step {i} differs"
        ch.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
    text = log_path.read_text()
    assert "Traceback" not in text and "resumed from its snapshot" in text
