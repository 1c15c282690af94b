"""Frames resized on the client (``PolicyClient(resize_to_model=True)``) against frames resized by the server.

    python benchmarks/bench_frames.py --cameras 224x224,480x640 --json out/bench_frames.json

For each camera size (HxW), one synthetic scene is sent as a JPEG (``--jpeg-quality``) two ways:

- as it is: the client encodes the camera's frame; the server decodes it (``validate_step``: the checks and the
  decode) and brings it to the model's input size (``preprocess_frames``);
- resized on the client: the client brings the frame to the model's size with the service's own filter
  (``atlasvla_client.frames.resize_rgb``) and encodes that; the server decodes a frame of the model's size and
  resizes nothing.

Timed in process with the client's and the server's own functions, interleaved, with OpenCV's default threads as
the server runs them (its decode and resize run on its event loop and inference thread, a step at a time, per
robot). Also the bytes on the
wire. Prints a table and a JSON document (also written to ``--json``).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit_json, summary, synthetic_frames  # noqa: E402


def camera_sizes(text: str) -> list[tuple[int, int]]:
    """``"224x224,480x640"`` -> [(224, 224), (480, 640)] (height x width)."""
    out = []
    for part in text.split(","):
        h, _, w = part.strip().partition("x")
        if not (h.isdigit() and w.isdigit()) or int(h) < 16 or int(w) < 16:
            raise argparse.ArgumentTypeError(f"camera sizes are HxW of at least 16 pixels, got {part!r}")
        out.append((int(h), int(w)))
    return out


def _times_ms(fn: Callable[[], Any], reps: int) -> list[float]:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return ts


def measure(h: int, w: int, size: int, quality: int, reps: int, rounds: int) -> dict[str, Any]:
    """The two ways for one camera size: p50 ms of the client's and the server's work, bytes sent."""
    from atlasvla.model.policy import EpisodeSpec
    from atlasvla.model.preprocess import intrinsics_matrix, preprocess_frames
    from atlasvla.server.validation import validate_step
    from atlasvla_client._proto import policy_pb2 as pb
    from atlasvla_client.frames import resize_rgb, scaled_intrinsics_fields
    from atlasvla_client.images import encode_image

    frame = np.ascontiguousarray(synthetic_frames(1, size=max(h, w))[0][:h, :w])
    camera = dict(fx=0.9 * w, fy=0.9 * w, cx=w / 2, cy=h / 2, width=w, height=h)
    ways = {
        "as_is": (camera, frame),
        "client_resized": (scaled_intrinsics_fields(camera, size), None),  # resized inside the client's timing
    }

    def client(req: Any, img: Optional[np.ndarray]) -> None:
        encode_image(resize_rgb(frame, size) if img is None else img, "jpeg", quality=quality, out=req.wrist_rgb)

    def server(req: Any, spec: Any, K: np.ndarray) -> None:
        obs = validate_step(req, spec)
        preprocess_frames(obs.rgb[None], None, K, size)

    out: dict[str, Any] = {}
    timings: dict[str, dict[str, list[float]]] = {k: {"client": [], "server": []} for k in ways}
    for _ in range(rounds):
        for way, (cam, img) in ways.items():
            spec = EpisodeSpec(
                "x", cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"], cam["height"], np.eye(4), 0
            )
            K = intrinsics_matrix(cam["fx"], cam["fy"], cam["cx"], cam["cy"])
            req = pb.StepRequest(episode_id="e", step_index=1)
            req.proprio.ee_pose.values.extend(np.eye(4).reshape(-1).tolist())
            client(req, img)
            timings[way]["client"] += _times_ms(partial(client, req, img), reps)
            timings[way]["server"] += _times_ms(partial(server, req, spec, K), reps)
            out.setdefault(way, {})["bytes"] = req.wrist_rgb.ByteSize()
            out[way]["sent_hw"] = [int(cam["height"]), int(cam["width"])]
    for way in ways:
        out[way]["client_ms"] = summary(timings[way]["client"])["p50_ms"]
        out[way]["server_ms"] = summary(timings[way]["server"])["p50_ms"]
    out["server_saving_ms"] = out["as_is"]["server_ms"] - out["client_resized"]["server_ms"]
    out["bytes_ratio"] = out["client_resized"]["bytes"] / out["as_is"]["bytes"]
    return out


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cameras", type=camera_sizes, default=camera_sizes("224x224,480x640"), help="HxW,HxW,...")
    ap.add_argument("--checkpoint", default=None, help="the model whose input size frames go to (default: bundled)")
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--reps", type=int, default=200, help="timed calls per way and round")
    ap.add_argument("--rounds", type=int, default=3, help="the ways interleaved this many times")
    ap.add_argument("--json", default=None, help="also write the JSON result here")
    args = ap.parse_args(argv)
    from atlasvla.model.checkpoint import read_config
    from atlasvla.model.policy import DEFAULT_CHECKPOINT

    size = read_config(args.checkpoint or DEFAULT_CHECKPOINT)[0].image_size
    rows = {f"{h}x{w}": measure(h, w, size, args.jpeg_quality, args.reps, args.rounds) for h, w in args.cameras}
    result = dict(
        benchmark="bench_frames",
        model_size=size,
        jpeg_quality=args.jpeg_quality,
        reps=args.reps,
        rounds=args.rounds,
        cpu_count=os.cpu_count(),
        python=platform.python_version(),
        load_avg=list(os.getloadavg()),
        results=rows,
    )
    print(f"JPEG q{args.jpeg_quality} frames to the model's {size}x{size}: p50 ms per frame, bytes sent")
    print(f"{'camera':>10} {'way':>15} {'client ms':>10} {'server ms':>10} {'bytes':>8}")
    for cam, row in rows.items():
        for way in ("as_is", "client_resized"):
            r = row[way]
            print(f"{cam:>10} {way:>15} {r['client_ms']:>10.3f} {r['server_ms']:>10.3f} {r['bytes']:>8}")
    print()
    emit_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
