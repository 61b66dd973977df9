"""Wall-time helpers shared by the benchmark scripts (medians after warm-up, as the README asks)."""
from __future__ import annotations

import time

import jax
import numpy as np


def run_times(fn, reps: int, warmup: int = 1) -> np.ndarray:
    """Seconds of each of ``reps`` calls of ``fn`` (its result blocked on), after ``warmup``
    untimed calls (the first compiles)."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return np.asarray(ts)


def median_time(fn, reps: int, warmup: int = 1) -> float:
    """The median of :func:`run_times`."""
    return float(np.median(run_times(fn, reps, warmup)))


def machine_info() -> dict:
    """What the figures of a result file were measured on."""
    import os
    import platform

    return {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
            "backend": jax.default_backend()}
