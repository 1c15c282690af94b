"""A fleet on loopback: Debian's nginx with the shipped ``deploy/nginx/atlasvla.conf`` in front of three real
``atlasvla serve --preset tiny`` replicas, 20 robots with several episodes each.

- Affinity: every call of a robot (unary and streamed) lands on one replica, read from ``x-atlasvla-replica``
  both at the client and in the proxy's access log.
- Losing a replica (SIGKILL) affects only its robots: their next call fails with UNAVAILABLE or NOT_FOUND, a
  new episode starts on a surviving replica; the other robots keep stepping on their replicas.
- nginx's own failures reach clients as the gRPC status UNAVAILABLE.
"""

from __future__ import annotations

import collections
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Optional

import grpc
import pytest

from atlasvla_client import REPLICA_METADATA_KEY, PolicyClient, PolicyError, StepInput
from atlasvla_client._proto import policy_pb2 as pb
from atlasvla_client._proto import policy_pb2_grpc as pbg

from .conftest import INTRINSICS, SERVICE_PREFIX, Proxy, ee_pose, frame, hand_to_camera

ROBOTS = 20
EPISODES_BEFORE = 2  # complete episodes per robot before the replica loss
STEPS = 3  # steps per episode
WORKERS = 4  # robots stepping at the same time
LOSS_CODES = {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.NOT_FOUND}


@dataclass
class Robot:
    """One robot: its own client (one channel) to the proxy, unary or streamed steps."""

    index: int
    target: str
    streamed: bool
    client: PolicyClient = field(init=False)
    name: str = field(init=False)
    episode_id: str = ""
    step_index: int = 0
    steps_done: int = 0
    errors: list[str] = field(default_factory=list)
    _stream: Any = None

    def __post_init__(self) -> None:
        self.name = f"robot-{self.index:02d}"
        # Half the robots name themselves with the client option, half through start_episode's robot id.
        explicit = self.name if self.index % 2 else None
        self.client = PolicyClient(self.target, robot_id=explicit, timeout_s=30.0, retries=2, backoff_initial_s=0.05)

    def start(self) -> None:
        seed = self.index * 100 + self.steps_done
        ep = self.client.start_episode("put the red cube in the bowl", INTRINSICS, hand_to_camera(), self.name, seed)
        self.episode_id, self.step_index = ep.episode_id, 0
        self._stream = self.client.stream(ep.episode_id) if self.streamed else None

    def step(self) -> None:
        t = self.step_index
        inp = StepInput(t, frame(self.index, t), ee_pose(t), 0.0)
        result = self._stream.step(inp) if self._stream is not None else self.client.step(self.episode_id, inp)
        assert result.step_index == t
        self.step_index += 1
        self.steps_done += 1

    def end(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        self.client.end_episode(self.episode_id, success=False)

    def episode(self, steps: int = STEPS) -> None:
        self.start()
        for _ in range(steps):
            self.step()
        self.end()

    def close(self) -> None:
        if self._stream is not None:
            self._stream.close()
        self.client.close()


def replicas_by_robot(calls: list[dict[str, Any]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = collections.defaultdict(set)
    for c in calls:
        out[c["robot_id"]].add(c["replica"])
    return out


def direct_replica(target: str, robot: str) -> tuple[Optional[str], Optional[str]]:
    """The ``x-atlasvla-replica`` a client sees through the proxy for ``robot``: a unary call and a stream."""
    with grpc.insecure_channel(target) as channel:
        stub = pbg.PolicyServiceStub(channel)
        md = (("x-robot-id", robot),)
        _, call = stub.GetServerInfo.with_call(pb.GetServerInfoRequest(), metadata=md, timeout=10)
        unary = dict(call.initial_metadata()).get(REPLICA_METADATA_KEY)
        stream = stub.StreamSteps(iter(()), metadata=md, timeout=10)
        streamed = dict(stream.initial_metadata()).get(REPLICA_METADATA_KEY)
        list(stream)
    return unary, streamed


@pytest.mark.timeout(240)
def test_fleet_affinity_and_replica_loss(replicas, proxy, capsys):
    t_start = time.monotonic()
    fleet = replicas(3, "--max-batch", "4", "--max-batch-wait-ms", "2", "--drain-grace-s", "2")
    proxy_: Proxy = proxy([f"127.0.0.1:{r.port}" for r in fleet])
    by_port = {f"127.0.0.1:{r.port}": r.name for r in fleet}
    robots = [Robot(i, proxy_.target, streamed=i % 4 < 2) for i in range(ROBOTS)]
    pool = ThreadPoolExecutor(max_workers=WORKERS)
    try:
        # -- phase 1: every robot runs a few complete episodes -----------------------------------------------
        list(pool.map(lambda r: [r.episode() for _ in range(EPISODES_BEFORE)], robots))
        calls = proxy_.settled_calls(expected_at_least=ROBOTS * EPISODES_BEFORE * 3)
        robot_calls = [c for c in calls if c["robot_id"].startswith("robot-")]
        assert {c["robot_id"] for c in robot_calls} == {r.name for r in robots}
        home = {}
        for name, names in replicas_by_robot(robot_calls).items():
            assert len(names) == 1, f"{name}'s calls landed on {sorted(names)}"
            home[name] = names.pop()
        for c in robot_calls:  # the header names the upstream nginx chose
            assert by_port[c["upstream"]] == c["replica"] == home[c["robot_id"]], c
            assert c["grpc_status"] == "0", c
        methods = collections.Counter(c["method"][len(SERVICE_PREFIX) :] for c in robot_calls)
        streamed = sum(r.streamed for r in robots)
        assert methods["StartEpisode"] == methods["EndEpisode"] == ROBOTS * EPISODES_BEFORE
        assert methods["StreamSteps"] == streamed * EPISODES_BEFORE
        assert methods["Step"] == (ROBOTS - streamed) * EPISODES_BEFORE * STEPS
        # What the client sees: the same replica, on unary calls and on streams.
        for r in robots[:4]:
            assert direct_replica(proxy_.target, r.name) == (home[r.name], home[r.name])
        per_replica = collections.Counter(home.values())
        assert len(per_replica) >= 2, f"20 robots hashed onto one replica: {per_replica}"

        # -- phase 2: episodes in flight, one replica dies -----------------------------------------------------
        def begin(r: Robot) -> None:
            r.start()
            r.step()

        list(pool.map(begin, robots))
        victim_name = per_replica.most_common(1)[0][0]
        victim = next(r for r in fleet if r.name == victim_name)
        victim.kill()
        hit = {r.name for r in robots if home[r.name] == victim_name}
        n_before = len(proxy_.calls())

        def carry_on(r: Robot) -> Optional[grpc.StatusCode]:
            try:
                r.step()
            except PolicyError as exc:
                r.errors.append(f"{exc.code.name}: {exc.details}")
                if r._stream is not None:
                    r._stream.close()
                    r._stream = None
                r.episode()  # start anew
                return exc.code
            for _ in range(STEPS - 2):
                r.step()
            r.end()
            r.episode()
            return None

        outcomes = dict(zip((r.name for r in robots), pool.map(carry_on, robots)))
        for name, code in outcomes.items():
            if name in hit:
                assert code in LOSS_CODES, f"{name} (on the killed replica) saw {code}"
            else:
                assert code is None, f"{name} (on {home[name]}) failed: {code}"
        after = [c for c in proxy_.settled_calls(n_before + 1)[n_before:] if c["robot_id"].startswith("robot-")]
        # Streams the kill cut off may be logged just after it, still naming the killed replica.
        cut = [c for c in after if c["replica"] == victim_name]
        assert all(c["robot_id"] in hit and c["method"].endswith("/StreamSteps") for c in cut), cut
        after = [c for c in after if c not in cut]
        moved = {}
        for name, names in replicas_by_robot(after).items():
            if name in hit:
                assert len(names) == 1 and victim_name not in names, f"{name} after the loss: {names}"
                moved[name] = next(iter(names))
            else:
                assert names == {home[name]}, f"{name} moved from {home[name]} to {names}"

        # The open streams of the killed replica's robots were reset by nginx (no gRPC status; retried by the client).
        resets = [
            c
            for c in proxy_.calls()
            if c["method"].endswith("/StreamSteps") and c["replica"] == victim_name and c["grpc_status"] != "0"
        ]
        streaming_hit = sorted(r.name for r in robots if r.name in hit and r.streamed)
        assert sorted(c["robot_id"] for c in resets) == streaming_hit

        # -- nginx's own failure: no replica left -> UNAVAILABLE --------------------------------------------
        for r in fleet:
            r.stop()
        with grpc.insecure_channel(proxy_.target) as channel:
            stub = pbg.PolicyServiceStub(channel)
            with pytest.raises(grpc.RpcError) as err:
                stub.GetServerInfo(pb.GetServerInfoRequest(), metadata=(("x-robot-id", "robot-00"),), timeout=10)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        assert "no AtlasVLA replica reachable" in (err.value.details() or "")
    finally:
        pool.shutdown(wait=True)
        for r in robots:
            r.close()

    seen = collections.Counter(e.split(":", 1)[0] for r in robots for e in r.errors)
    steps = sum(r.steps_done for r in robots)
    with capsys.disabled():
        print(
            f"\nfleet: {ROBOTS} robots on {len(fleet)} replicas {dict(sorted(per_replica.items()))}; "
            f"{steps} steps, {len(calls) + len(after)} proxied calls; killed {victim_name} ({len(hit)} robots): "
            f"they saw {dict(seen)} ({len(resets)} of them streaming: stream reset, retried), "
            f"restarted on {dict(collections.Counter(moved.values()))}; "
            f"the other {ROBOTS - len(hit)} kept stepping; {time.monotonic() - t_start:.1f} s"
        )
