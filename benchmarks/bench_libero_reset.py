"""LIBERO resets: reloading the model (LIBERO's default hard reset) against `LiberoEnv.reset`'s in-place reset.

    .venv-libero/bin/python benchmarks/bench_libero_reset.py                  # LIBERO-Object task 0, 5 of each
    .venv-libero/bin/python benchmarks/bench_libero_reset.py --suite libero_spatial --task 3 --repeats 8 --json out.json

Runs in the LIBERO venv (``make libero-venv``). One env, 128 x 128 wrist RGB-D; interleaved per round: a hard
reset (robosuite's ``hard_reset`` on: model, sim and renderer rebuilt, as every episode of LIBERO's own evaluation
pays) to initial state ``i``, then ``LiberoEnv.reset(i)`` (the sim reset in place, what the bridge's evaluation and
the converter use). Both end with the state set; the observation of the two is compared too (it must be equal).
Prints a table and the JSON document (also written to ``--json``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from typing import Any, Dict, List

import numpy as np
from _common import emit_json  # noqa: E402  (benchmarks/ is on sys.path when run as a script)


def _hard_reset(env: Any, init_state: int) -> Dict[str, Any]:
    robo = env.robosuite_env
    robo.hard_reset = True
    try:
        return env.reset(init_state)
    finally:
        robo.hard_reset = False


def main(argv: List[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=5, help="resets of each kind")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--json", default=None, help="also write the JSON result here")
    args = ap.parse_args(argv)

    from atlasvla_client.envs.libero.env import LiberoEnv

    hard: List[float] = []
    soft: List[float] = []
    equal = True
    t0 = time.perf_counter()
    with LiberoEnv(args.suite, args.task, image_size=args.image_size) as env:
        build_s = time.perf_counter() - t0
        for i in range(args.repeats):
            state = i % env.num_init_states
            t = time.perf_counter()
            a = _hard_reset(env, state)
            hard.append(time.perf_counter() - t)
            t = time.perf_counter()
            b = env.reset(state)
            soft.append(time.perf_counter() - t)
            equal = equal and all(np.array_equal(a[k], b[k]) for k in ("rgb", "depth", "ee_pose", "joints"))
    res: Dict[str, Any] = {
        "benchmark": "libero_reset",
        "suite": args.suite,
        "task": args.task,
        "image_size": args.image_size,
        "repeats": args.repeats,
        "build_s": round(build_s, 3),
        "hard_reset_s": [round(x, 3) for x in hard],
        "in_place_reset_s": [round(x, 3) for x in soft],
        "hard_reset_median_s": round(statistics.median(hard), 3),
        "in_place_reset_median_s": round(statistics.median(soft), 3),
        "ratio": round(statistics.median(hard) / statistics.median(soft), 1),
        "observations_equal": bool(equal),
        "cpu_count": os.cpu_count(),
        "load_avg": list(os.getloadavg()),
        "python": platform.python_version(),
    }
    print("| reset | median s | all |")
    print("| --- | --- | --- |")
    print(f"| hard (model reloaded) | {res['hard_reset_median_s']} | {res['hard_reset_s']} |")
    print(f"| in place (LiberoEnv.reset) | {res['in_place_reset_median_s']} | {res['in_place_reset_s']} |")
    print(f"ratio {res['ratio']}x, observations equal: {equal}")
    emit_json(res, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
