"""Measuring primitives: wall time of one call, median / min of repeated calls, peak RSS."""
from __future__ import annotations

import sys
import time

import numpy as np


def _timed(fn, *a, **k):
    t = time.perf_counter()
    r = fn(*a, **k)
    return r, time.perf_counter() - t


def _time_calls(fn, repeats: int) -> dict:
    fn()  # warm-up
    ts = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return {"median_s": float(np.median(ts)), "min_s": float(np.min(ts)), "runs": len(ts)}


def _rss_mb() -> float:
    """Peak resident set size of this process so far, MB (getrusage; NaN where unavailable)."""
    try:
        import resource
    except ImportError:  # not POSIX
        return float("nan")
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2**20
