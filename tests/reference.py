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


def brute_utility(means, u, keep, intr, R, t, mode, radius=0.05):
    """xi of one pose in NumPy (eq. 10, or the sum of u), over the Gaussians ``keep`` (the
    finite ones above the band): classes by their mean and std, visible by the footprint's box
    (a >= 1/255 at opacity 0.5 for Gaussians of ``radius``) touching the pixel centres."""
    m, s = u[keep].mean(), u[keep].std()
    high = low = 0
    total = 0.0
    for k in np.flatnonzero(keep):
        pc = R.T @ (means[k] - t)
        if pc[2] <= 0.01 or pc[2] > 5.0:
            continue
        uu, vv = intr.fx * pc[0] / pc[2] + intr.cx, intr.fy * pc[1] / pc[2] + intr.cy
        e = np.sqrt(2 * np.log(255 * 0.5)) * radius / pc[2]
        ex, ey = e * intr.fx, e * intr.fy
        if not (uu + ex >= 0.5 and uu - ex <= intr.width - 0.5 and vv + ey >= 0.5 and vv - ey <= intr.height - 0.5):
            continue
        high += u[k] > m + 0.5 * s
        low += u[k] < m - 0.5 * s
        total += u[k]
    return total if mode == "sum" else high - low


def brute_sq_norms(g, intr, pose, *, rgb_only: bool = False):
    """diag(J^T J) per parameter field by jacfwd of the dense reference renderer, summed over
    pixels and over (r, g, b, depth), or (r, g, b) alone with ``rgb_only``."""
    import jax

    from rtguide_jax.render.reference import depth_order, render_dense_jax

    fields = ("means", "colors", "log_radii", "logit_opacities")
    params = {f: getattr(g, f) for f in fields}
    order = depth_order(g.means, pose.R, pose.t)
    channels = slice(0, 3) if rgb_only else slice(None)
    jac = jax.jacfwd(lambda p: render_dense_jax(p, order, intr, pose.R, pose.t)[..., channels])(params)
    return {f: np.sum(np.asarray(jac[f], np.float64) ** 2, axis=(0, 1, 2)) for f in fields}
