"""Regions (paper Sec. IV-B, high level): the known enclosing box cut into cuboids.

Omega of a region is the mean uncertainty of the (planning) Gaussians inside it,
Omega_k = 1 / M_k sum_{mu in o} |mu_k - mu_{k-1}|, one segment-sum kernel.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Regions(NamedTuple):
    omega: jax.Array  # (R,) mean uncertainty (0 for empty regions)
    counts: jax.Array  # (R,) planning Gaussians inside
    centroids: jax.Array  # (R, 3) mean of the Gaussians inside (cell centre when empty)
    centres: np.ndarray  # (R, 3) cell centres
    size: float
    dims: tuple


def region_grid(lo, hi, size: float = 2.5):
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    dims = tuple(int(x) for x in np.maximum(np.ceil((hi - lo) / size - 1e-9), 1))
    ii = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).reshape(-1, 3)
    centres = lo + (ii + 0.5) * size
    return dims, centres


def region_index(points, lo, size, dims):
    ijk = jnp.floor((points - jnp.asarray(lo, jnp.float32)) / size).astype(jnp.int32)
    ijk = jnp.clip(ijk, 0, jnp.array(dims) - 1)
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]


def region_utilities(means, uncertainty, mask, bounds, *, size: float = 2.5) -> Regions:
    """Omega per region over the Gaussians in ``mask`` (planning Gaussians)."""
    lo, hi = bounds
    dims, centres = region_grid(lo, hi, size)
    n_regions = int(np.prod(dims))
    means = jnp.asarray(means, jnp.float32)
    idx = region_index(means, lo, size, dims)
    m = jnp.asarray(mask, bool)
    idx = jnp.where(m, idx, n_regions)
    counts = jax.ops.segment_sum(m.astype(jnp.float32), idx, n_regions + 1)[:n_regions]
    total = jax.ops.segment_sum(jnp.where(m, uncertainty, 0.0), idx, n_regions + 1)[:n_regions]
    sums = jax.ops.segment_sum(jnp.where(m[:, None], means, 0.0), idx, n_regions + 1)[:n_regions]
    omega = jnp.where(counts > 0, total / jnp.maximum(counts, 1), 0.0)
    centroids = jnp.where(counts[:, None] > 0, sums / jnp.maximum(counts, 1)[:, None], jnp.asarray(centres, jnp.float32))
    return Regions(omega, counts.astype(jnp.int32), centroids, centres, float(size), dims)
