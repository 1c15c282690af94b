"""``atlasvla-client``: command-line smoke test and server info.

    atlasvla-client info  --target host:port [--token T] [--tls-root-cert F]
    atlasvla-client smoke --target host:port [--token T] [--steps N] [--stream | --unary] [--tls-root-cert F]

``smoke`` runs one short synthetic episode (random 224x224 RGB frames, a smooth circular
end-effector trajectory in the base frame, pinhole intrinsics fx = fy = 193.99 px, cx = cy = 112 px,
a rigid hand-to-camera offset), prints client round-trip and server-side latency percentiles (ms)
and exits 0; any RPC or contract failure prints the error and exits 1.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

__all__ = ["main", "synthetic_ee_pose", "SMOKE_INTRINSICS", "SMOKE_HAND_TO_CAMERA"]

#: Intrinsics of the synthetic 224x224 frames (pixels).
SMOKE_INTRINSICS: Dict[str, float] = {"fx": 193.99, "fy": 193.99, "cx": 112.0, "cy": 112.0, "width": 224, "height": 224}
#: Camera pose in the end-effector frame: identity rotation, 5 cm along +y, 2 cm along +z (metres).
SMOKE_HAND_TO_CAMERA = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.05], [0.0, 0.0, 1.0, 0.02], [0.0, 0.0, 0.0, 1.0]]
)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def synthetic_ee_pose(step: int, period: int = 80) -> np.ndarray:
    """A smooth end-effector pose (base frame, metres) at ``step``: a 5 cm circle around
    (0.45, 0, 0.30) with the gripper pointing down (+z of the tool along -z of the base) and a
    slow +-0.2 rad yaw."""
    phase = 2.0 * np.pi * step / period
    T = np.eye(4)
    down = np.diag([1.0, -1.0, -1.0])  # rotation by pi about x
    T[:3, :3] = _rot_z(0.2 * np.sin(phase)) @ down
    T[:3, 3] = [0.45 + 0.05 * np.cos(phase), 0.05 * np.sin(phase), 0.30]
    return T


def _percentiles(values: Sequence[float]) -> str:
    from atlasvla_client.latency import latency_summary

    if len(values) == 0:
        return "n/a"
    s = latency_summary(values)
    return (
        f"p50 {s['p50_ms']:8.2f}  p90 {s['p90_ms']:8.2f}  p99 {s['p99_ms']:8.2f}  mean {s['mean_ms']:8.2f}  "
        f"max {s['max_ms']:8.2f}  (n={len(values)})"
    )


def _client_kwargs(args: argparse.Namespace) -> Dict[str, Any]:
    kw: Dict[str, Any] = {"token": args.token, "timeout_s": args.timeout, "retries": args.retries}
    if args.tls_root_cert:
        kw["tls_root_cert"] = args.tls_root_cert
    if args.tls_client_cert or args.tls_client_key:
        kw["tls_client_cert"] = args.tls_client_cert
        kw["tls_client_key"] = args.tls_client_key
    if args.server_name_override:
        kw["server_name_override"] = args.server_name_override
    return kw


def _cmd_info(args: argparse.Namespace) -> int:
    from google.protobuf import json_format

    from atlasvla_client.client import PolicyClient

    with PolicyClient(args.target, **_client_kwargs(args)) as client:
        info = client.server_info()
    print(json_format.MessageToJson(info, preserving_proto_field_name=True, indent=2))
    return 0


def _cmd_smoke(args: argparse.Namespace) -> int:
    from atlasvla_client.client import PolicyClient
    from atlasvla_client.requests import StepInput

    if args.steps < 1:
        print("--steps must be >= 1", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    kw = _client_kwargs(args)
    kw["image_encoding"] = args.encoding
    kw["resize_to_model"] = args.resize_to_model
    with PolicyClient(args.target, **kw) as client:
        info = client.server_info()
        print(
            f"server {info.server_version or '?'} preset={info.preset or '?'} checkpoint={info.checkpoint_id or '?'} "
            f"chunk_length={info.chunk_length} encodings={list(info.image_encodings)}"
        )
        ep = client.start_episode(
            args.instruction, SMOKE_INTRINSICS, SMOKE_HAND_TO_CAMERA, robot_id="smoke", seed=args.seed
        )
        print(
            f"episode {ep.episode_id} (idle timeout {ep.idle_timeout_s:g} s), {args.steps} steps, "
            f"{'stream' if args.stream else 'unary'}, {args.encoding}"
        )
        rtt: List[float] = []
        server_total: List[float] = []
        model: List[float] = []
        session = client.stream(ep.episode_id) if args.stream else None
        try:
            for t in range(args.steps):
                rgb = rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
                depth = rng.uniform(0.2, 1.5, size=(224, 224)).astype(np.float32) if args.depth else None
                inp = StepInput(
                    t,
                    rgb,
                    ee_pose=synthetic_ee_pose(t),
                    gripper=float((t // 10) % 2),
                    depth=depth,
                    joint_positions=[0.0] * 7,
                )
                res = session.step(inp) if session is not None else client.step(ep.episode_id, inp)
                if res.actions.ndim != 2 or res.actions.shape[0] == 0:
                    print(f"step {t}: empty action chunk", file=sys.stderr)
                    return 1
                rtt.append(res.round_trip_ms)
                server_total.append(res.timing["total_ms"])
                model.append(res.timing["model_ms"])
                if args.verbose:
                    world = f"{res.memory['world_tokens']}/{res.memory['world_capacity']}"
                    print(
                        f"step {t:4d}  rtt {res.round_trip_ms:8.2f} ms  server {res.timing['total_ms']:8.2f} ms  "
                        f"batch {res.timing['batch_size']}  world {world}  "
                        f"a0 {np.array2string(res.actions[0], precision=3)}"
                    )
        finally:
            if session is not None:
                session.close()
        last_memory = res.memory
        summary = client.end_episode(ep.episode_id, success=None)
    print(f"actions per chunk {res.actions.shape[0]} x {res.actions.shape[1]}; memory {last_memory}")
    print(f"client round trip ms : {_percentiles(rtt)}")
    print(f"server total ms      : {_percentiles(server_total)}")
    print(f"server model ms      : {_percentiles(model)}")
    if len(rtt) > 1:
        print(f"round trip excl. first step ms: {_percentiles(rtt[1:])}")
    print(
        f"server summary: steps={summary.steps} duration={summary.duration_s:.2f} s "
        f"p50={summary.latency['p50_ms']:.2f} ms p99={summary.latency['p99_ms']:.2f} ms"
    )
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="atlasvla-client", description="AtlasVLA policy service client")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--target", required=True, help="server address, host:port")
        sp.add_argument("--token", default=None, help="bearer token")
        sp.add_argument("--tls-root-cert", default=None, help="PEM file of the CA (enables TLS)")
        sp.add_argument("--tls-client-cert", default=None, help="PEM client certificate (mutual TLS)")
        sp.add_argument("--tls-client-key", default=None, help="PEM client key (mutual TLS)")
        sp.add_argument("--server-name-override", default=None, help="TLS server name to verify")
        sp.add_argument(
            "--timeout",
            type=float,
            default=30.0,
            help="per-call deadline, seconds (a paper-preset step on a CPU takes tens of seconds to minutes: raise it)",
        )
        sp.add_argument("--retries", type=int, default=3, help="retries on UNAVAILABLE")

    common(sub.add_parser("info", help="print GetServerInfo as JSON"))
    smoke = sub.add_parser("smoke", help="run a short synthetic episode and print latencies")
    common(smoke)
    smoke.add_argument("--steps", type=int, default=20)
    mode = smoke.add_mutually_exclusive_group()
    mode.add_argument("--stream", dest="stream", action="store_true", default=True, help="use StreamSteps (default)")
    mode.add_argument("--unary", dest="stream", action="store_false", help="use unary Step")
    smoke.add_argument("--encoding", choices=("jpeg", "png", "raw"), default="jpeg")
    smoke.add_argument(
        "--resize-to-model", action="store_true", help="resize frames to the model's input size before sending"
    )
    smoke.add_argument("--depth", action="store_true", help="also send synthetic float32 depth")
    smoke.add_argument("--seed", type=int, default=0)
    smoke.add_argument("--instruction", default="put the red cube in the bowl")
    smoke.add_argument("-v", "--verbose", action="store_true", help="print every step")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``atlasvla-client``; returns the exit status."""
    from atlasvla_client.errors import AtlasVLAClientError

    args = _parser().parse_args(argv)
    try:
        code = _cmd_info(args) if args.command == "info" else _cmd_smoke(args)
        sys.stdout.flush()  # here, so that a reader who left shows below, not as an error at exit
        return code
    except AtlasVLAClientError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader of stdout left (`atlasvla-client info ... | head`)
        return reader_left()


def reader_left() -> int:
    """A command's exit after its stdout's reader left: stdout pointed at /dev/null (so that flushing it at exit
    raises no second BrokenPipeError) and 141 (128 + SIGPIPE), as a shell tool ends. Also `atlasvla`'s."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):  # stdout without a file descriptor (captured): nothing flushes to a pipe
        pass
    return 141


if __name__ == "__main__":
    sys.exit(main())
