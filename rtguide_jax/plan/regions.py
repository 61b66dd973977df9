"""Regions (paper Sec. IV-B, high level): the known box cut evenly into cuboids.

The known box is the map's extent (:func:`known_box`: the Gaussians and the floor grid's known
cells), not the scene's: it grows as the robot sees more, and so do the regions.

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

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax.types import capacity_bucket


class Regions(NamedTuple):
    omega: np.ndarray  # (R,) float32 mean uncertainty (0 for empty regions)
    counts: np.ndarray  # (R,) int32 planning Gaussians inside
    centroids: np.ndarray  # (R, 3) float32 mean of the Gaussians inside (cell centre when empty)
    centres: np.ndarray  # (R, 3) cell centres
    size: float  # the nominal cell size
    dims: tuple
    cell: np.ndarray  # (3,) the cells' actual extent along x, y, z
    lo: np.ndarray  # (3,) the partitioned box's lowest corner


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


def known_box(means, active, floor_box=None, *, margin: float = 0.5, height: float = 0.0):
    """(lo (3,), hi (3,)): the known space's box, which the regions partition (the paper's regions
    come from the map's extent): the active Gaussians' means (N, 3) with ``active`` (N,) and the
    floor grid's known cells ``floor_box`` ((lo (2,), hi (2,)) or None), grown by ``margin``
    metres in x and y, from the floor (z = 0) up to the highest mean (at least ``height``)."""
    pts = np.asarray(means, np.float64)[np.asarray(active, bool)]
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    xy = [pts[:, :2]] if len(pts) else []
    if floor_box is not None:
        xy.append(np.asarray(floor_box, np.float64).reshape(2, 2))
    if not xy:
        return np.zeros(3), np.array([margin, margin, max(height, 1e-3)])
    xy = np.concatenate(xy)
    top = max(float(pts[:, 2].max()) if len(pts) else 0.0, height, 1e-3)
    lo = np.array([*(xy.min(0) - margin), 0.0])
    hi = np.array([*(xy.max(0) + margin), top])
    return lo, hi


@functools.partial(jax.jit, static_argnames=("n_segments",))
def _region_sums(means, uncertainty, mask, lo, cell, dims, *, n_segments: int):
    """Counts, uncertainty sums and mean sums per region, over ``n_segments`` (a capacity bucket
    of the regions, + 1 for the Gaussians outside ``mask``): one compiled shape per bucket."""
    ijk = jnp.clip(jnp.floor((means - lo) / cell).astype(jnp.int32), 0, dims - 1)
    idx = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    idx = jnp.where(mask, idx, n_segments - 1)
    counts = jax.ops.segment_sum(mask.astype(jnp.float32), idx, n_segments)
    total = jax.ops.segment_sum(jnp.where(mask, uncertainty, 0.0), idx, n_segments)
    sums = jax.ops.segment_sum(jnp.where(mask[:, None], means, 0.0), idx, n_segments)
    return counts, total, sums


def region_utilities(means, uncertainty, mask, bounds, *, size: float = 2.5) -> Regions:
    """Omega per region of the box ``bounds`` over the Gaussians in ``mask`` (planning Gaussians).

    The kernel's segment count is a power-of-two bucket of the regions, so a box that grows with
    the map recompiles it only when the bucket does."""
    lo, hi = bounds
    dims, centres, cell = region_grid(lo, hi, size)
    n_regions = int(np.prod(dims))
    counts, total, sums = _region_sums(jnp.asarray(means, jnp.float32), jnp.asarray(uncertainty, jnp.float32),
                                       jnp.asarray(mask, bool), jnp.asarray(lo, jnp.float32),
                                       jnp.asarray(cell, jnp.float32), jnp.asarray(dims, jnp.int32),
                                       n_segments=capacity_bucket(n_regions + 1, minimum=16))
    counts, total, sums = (np.asarray(x)[:n_regions] for x in (counts, total, sums))
    omega = np.where(counts > 0, total / np.maximum(counts, 1), 0.0).astype(np.float32)
    centroids = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], centres).astype(np.float32)
    return Regions(omega, counts.astype(np.int32), centroids, centres, float(size), dims, cell,
                   np.asarray(lo, np.float64))


def region_near(reg: Regions, xy) -> int:
    """The region (flat index) of ``reg`` holding planning Gaussians whose centroid lies nearest
    the floor position ``xy`` (x, y) (0 when none holds any): where a viewpoint facing a
    centroid of an earlier partition of a smaller known box looks in this one."""
    held = np.flatnonzero(np.asarray(reg.counts) > 0)
    if not len(held):
        return 0
    d = np.linalg.norm(np.asarray(reg.centroids)[held, :2] - np.asarray(xy, np.float64)[:2], axis=1)
    return int(held[np.argmin(d)])
