"""Regions (paper Sec. IV-B, high level): the known enclosing box cut evenly into cuboids.

Omega of a region is the mean uncertainty of the (planning) Gaussians inside it,
Omega_k = 1 / M_k sum_{mu in o} |mu_k - mu_{k-1}|, one segment-sum kernel.

"Evenly partition" (the paper): each axis of the box gets round(extent / size) equal cells
(at least one), so every cell is within a factor ~1.5 of the nominal 2.5 m.  Cutting from the
box's corner at exactly 2.5 m instead leaves slivers: a 2.6 m high room gets a 0.1 m top layer
that holds only the ceiling, a few hundred Gaussians seen at grazing angles from the 0.5 m
camera whose mean displacement stays high, and such slivers win the cost-benefit (the robot
then keeps looking at the ceiling of its start room).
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
    size: float  # the nominal cell size
    dims: tuple
    cell: np.ndarray  # (3,) the cells' actual extent along x, y, z


def region_grid(lo, hi, size: float = 2.5):
    """(dims, centres (R, 3), cell (3,)): round(extent / size) equal cells per axis (>= 1)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    extent = np.maximum(hi - lo, 1e-9)
    dims = tuple(int(x) for x in np.maximum(np.round(extent / size), 1))
    cell = extent / np.asarray(dims)
    ii = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), -1).reshape(-1, 3)
    centres = lo + (ii + 0.5) * cell
    return dims, centres, cell


def region_index(points, lo, cell, dims):
    """(N,) flat region index of each point (points outside the box go to the nearest cell)."""
    ijk = jnp.floor((points - jnp.asarray(lo, jnp.float32)) / jnp.asarray(cell, jnp.float32)).astype(jnp.int32)
    ijk = jnp.clip(ijk, 0, jnp.array(dims) - 1)
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]


def region_utilities(means, uncertainty, mask, bounds, *, size: float = 2.5) -> Regions:
    """Omega per region over the Gaussians in ``mask`` (planning Gaussians)."""
    lo, hi = bounds
    dims, centres, cell = region_grid(lo, hi, size)
    n_regions = int(np.prod(dims))
    means = jnp.asarray(means, jnp.float32)
    idx = region_index(means, lo, cell, dims)
    m = jnp.asarray(mask, bool)
    idx = jnp.where(m, idx, n_regions)
    counts = jax.ops.segment_sum(m.astype(jnp.float32), idx, n_regions + 1)[:n_regions]
    total = jax.ops.segment_sum(jnp.where(m, uncertainty, 0.0), idx, n_regions + 1)[:n_regions]
    sums = jax.ops.segment_sum(jnp.where(m[:, None], means, 0.0), idx, n_regions + 1)[:n_regions]
    omega = jnp.where(counts > 0, total / jnp.maximum(counts, 1), 0.0)
    centroids = jnp.where(counts[:, None] > 0, sums / jnp.maximum(counts, 1)[:, None], jnp.asarray(centres, jnp.float32))
    return Regions(omega, counts.astype(jnp.int32), centroids, centres, float(size), dims, cell)
