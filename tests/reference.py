"""Slow, obviously correct references of the tests that the library has no use for.

The dense reference renderer is ``rtguide_jax.render.reference`` (benchmarks use it too).
"""

from __future__ import annotations

import heapq
import math

import numpy as np


def brute_dijkstra(passable, start, res):
    """Textbook Dijkstra on the 8-connected grid (steps res and res * sqrt 2)."""
    dist = np.full(passable.shape, np.inf)
    passable = passable.copy()
    passable[start] = True
    dist[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if (di or dj) and 0 <= a < passable.shape[0] and 0 <= b < passable.shape[1] and passable[a, b]:
                    nd = d + res * math.hypot(di, dj)
                    if nd < dist[a, b] - 1e-12:
                        dist[a, b] = nd
                        heapq.heappush(heap, (nd, (a, b)))
    return dist
