"""Shared helper of the bench scripts."""

import statistics
import time


def median_time(fn, repeats: int, warmup: int = 1) -> float:
    """Median wall time (s) of `fn()` over `repeats` runs, after `warmup` untimed runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
