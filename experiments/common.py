"""Helpers shared by the experiment scripts: wall-time medians, the machine record, pooled rows.

Import it from a script in this folder (``from common import median_time``); Python puts the
script's own folder on ``sys.path``.
"""

from __future__ import annotations

import json
import os
import platform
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
    return {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
            "backend": jax.default_backend()}


def pool_rows(rows: list[dict], out: str, prefix: str, tags, settings: dict, keep, *,
              finished=lambda r: True, source_key: str | None = None) -> list[dict]:
    """``rows`` followed by the finished rows of ``out/PREFIX{tag}.json`` for each tag in order,
    the first row of a (scene, method) winning (``--merge TAG...`` of the drivers: runs made in
    parallel each write their own JSON, and one report takes them all).

    Raises SystemExit naming the tag and the keys when a JSON's settings differ from
    ``settings`` in any of ``keep``.  With ``source_key``, each pooled row records its tag there
    (the rows already in ``rows`` are left as they are)."""
    rows = list(rows)
    for tag in tags:
        with open(os.path.join(out, f"{prefix}{tag}.json")) as f:
            old = json.load(f)
        diff = [k for k in keep if old["settings"].get(k) != settings[k]]
        if diff:
            raise SystemExit(f"--merge {tag}: its settings differ in {', '.join(diff)}")
        for r in old["rows"]:
            if finished(r) and not any(q["scene"] == r["scene"] and q["method"] == r["method"] for q in rows):
                rows.append(dict(r, **{source_key: tag}) if source_key else r)
    return rows
