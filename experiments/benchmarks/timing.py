"""Timing by median, with the compile timed apart."""

from __future__ import annotations

import time

import jax
import numpy as np


def time_median(fn, *args, repeats: int = 5, min_seconds: float = 0.0) -> tuple[float, float, list[float]]:
    """Compile once (timed separately), then return (compile_s, median_s, all runs)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    runs = []
    while len(runs) < repeats or sum(runs) < min_seconds:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
        if len(runs) >= 50:
            break
    return compile_s, float(np.median(runs)), runs
