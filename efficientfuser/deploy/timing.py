"""The one timer of the benchmarks: wall-clock milliseconds of repeated calls."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Optional

Runner = Callable[[], object]


def call_times_ms(
    fn: Runner, runs: int, min_seconds: float = 0.0, sync: Optional[Callable[[], None]] = None
) -> list[float]:
    """Milliseconds of each of ``runs`` calls of ``fn``, and of more calls until ``min_seconds``
    have passed. ``sync`` runs inside each timed call, after ``fn`` (a GPU's synchronise: its
    work is queued, not done, when ``fn`` returns)."""
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < runs or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        if sync is not None:
            sync()
        times.append((time.perf_counter() - t0) * 1000)
    return times


def median_ms(fn: Runner, runs: int, min_seconds: float = 0.0, sync: Optional[Callable[[], None]] = None) -> float:
    """The median of :func:`call_times_ms`."""
    return statistics.median(call_times_ms(fn, runs, min_seconds, sync))
