"""Side-by-side timing: candidates timed in turn, round after round, so that a shared
machine's load falls on all of them alike."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np


def alternate(fns: dict[str, Callable[[], object]], runs: int, warmup: int = 3) -> dict[str, dict[str, float]]:
    """Median and p95 (ms) of each callable over ``runs`` rounds after ``warmup``."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for i in range(warmup + runs):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            if i >= warmup:
                times[name].append((time.perf_counter() - t) * 1000)
    return {k: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "runs": runs} for k, v in times.items()}


def repeat_ms(fn: Callable[[], object], reps: int) -> tuple[float, float, float]:
    """Median, p95 and max (ms) of ``reps`` calls of one callable in a row (the store
    benches' latencies: the p95 is the sorted list's entry at 95 % of the way)."""
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1000)
    ts.sort()
    return statistics.median(ts), ts[int(0.95 * (len(ts) - 1))], ts[-1]
