"""Latency percentiles, the one summary every report of this project uses (server episode summaries,
the client's smoke test, the simulator bridge, evaluation and the benchmarks)."""

from __future__ import annotations

from typing import Dict, Iterable

import numpy as np

__all__ = ["LATENCY_KEYS", "latency_summary"]

#: The keys of :func:`latency_summary`, all milliseconds.
LATENCY_KEYS = ("p50_ms", "p90_ms", "p99_ms", "mean_ms", "max_ms")


def latency_summary(values_ms: Iterable[float], empty: float = 0.0) -> Dict[str, float]:
    """p50 / p90 / p99 / mean / max of ``values_ms`` (milliseconds); NaNs are ignored. Every key is
    ``empty`` when there are no finite values."""
    a = np.asarray(list(values_ms), dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {k: float(empty) for k in LATENCY_KEYS}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "p50_ms": float(p50),
        "p90_ms": float(p90),
        "p99_ms": float(p99),
        "mean_ms": float(a.mean()),
        "max_ms": float(a.max()),
    }
