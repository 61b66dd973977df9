"""Collision checks of points against every Gaussian of the map (paper Sec. IV-B).

A point collides with a Gaussian when it lies within robot_radius + radius_scale * r of its
centre (lambda_g = 3 is the test of GS-Planner); Gaussians on the ground plane (z <= ground_band)
are left out, and a point is in collision when more than ``tolerance`` Gaussians hit it (the
chance constraint: how many hits count).  Two kernels with identical answers:

* ``check``: dense, every point against every Gaussian (``collides`` for one point, vmapped over
  points, scanning the Gaussians in chunks so memory stays bounded);
* ``CollisionIndex``: a uniform grid built once per map update; a query looks at the 27 cells
  around a point (cells as large as the influence radius of ordinary Gaussians, so they hold
  every Gaussian that can reach it) plus a short dense list of the few Gaussians whose
  influence is larger than a cell.
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax.types import Gaussians


def _obstacles(g: Gaussians, robot_radius, radius_scale, ground_band):
    """Per Gaussian: centre (N, 3), squared influence radius (N,), obstacle mask (N,)."""
    valid = g.valid_mask() & (g.means[:, 2] > ground_band)
    reach = robot_radius + radius_scale * jnp.exp(jnp.where(valid, g.log_radii, -30.0))
    return jnp.where(valid[:, None], g.means, 0.0), reach**2, valid


def collides(point, centres, reach_sq, valid):
    """Number of Gaussians hitting one point (3,)."""
    d2 = jnp.sum((centres - point) ** 2, axis=-1)
    return jnp.sum((valid & (d2 < reach_sq)).astype(jnp.int32))


@functools.partial(jax.jit, static_argnames=("chunk",))
def _dense_counts(points, centres, reach_sq, valid, chunk):
    n = centres.shape[0]
    pad = (-n) % chunk
    centres = jnp.pad(centres, ((0, pad), (0, 0)))
    reach_sq = jnp.pad(reach_sq, (0, pad))
    valid = jnp.pad(valid, (0, pad))

    def body(counts, blk):
        c, r, v = blk
        return counts + jax.vmap(lambda p: collides(p, c, r, v))(points), None

    blocks = (centres.reshape(-1, chunk, 3), reach_sq.reshape(-1, chunk), valid.reshape(-1, chunk))
    counts, _ = jax.lax.scan(body, jnp.zeros(points.shape[0], jnp.int32), blocks)
    return counts


def hit_counts(points, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, ground_band: float = 0.1,
               chunk: int = 65536):
    """(M,) int: how many Gaussians hit each point (dense)."""
    points = jnp.asarray(points, jnp.float32)
    chex.assert_rank(points, 2)
    chex.assert_axis_dimension(points, 1, 3)
    centres, reach_sq, valid = _obstacles(g, robot_radius, radius_scale, ground_band)
    chunk = int(min(chunk, max(g.capacity, 1)))
    return _dense_counts(points, centres, reach_sq, valid, chunk)


def check(points, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, ground_band: float = 0.1,
          tolerance: int = 0) -> jax.Array:
    """(M,) bool, True = collides: more than ``tolerance`` Gaussians within reach (dense kernel)."""
    return hit_counts(points, g, robot_radius, radius_scale, ground_band=ground_band) > tolerance


@dataclasses.dataclass(frozen=True)
class CollisionIndex:
    """A uniform grid over the map's obstacles, built once per map update, queried by every plan.

    Cells have the edge ``cell`` >= the influence radius of every Gaussian in the grid, so the
    27 cells around a point hold every Gaussian that can hit it; Gaussians with a larger reach
    sit in a dense list ``big``.  Queries expand (point, Gaussian) candidates into a buffer that
    grows in powers of two, so their work follows the Gaussians near the points.
    """

    origin: jax.Array  # (3,)
    cell: jax.Array  # () edge of a cell (traced: a new map does not recompile the query)
    dims: jax.Array  # (3,) int32 (nx, ny, nz)
    order: jax.Array  # (N,) Gaussian slots sorted by cell
    cell_start: jax.Array  # (C + 1,) offsets into order
    capacity: int  # most Gaussians in one cell, rounded up to a power of two (reported, not a bound)
    centres: jax.Array  # (N, 3)
    reach_sq: jax.Array  # (N,)
    big: jax.Array  # (B,) slots of Gaussians with reach > cell (N = padding)
    valid: jax.Array  # (N,) bool
    tolerance: int = 0
    _budget: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)  # pair buffer per query size

    @classmethod
    def build(cls, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, ground_band: float = 0.1,
              tolerance: int = 0, quantile: float = 0.99) -> "CollisionIndex":
        centres, reach_sq, valid = _obstacles(g, robot_radius, radius_scale, ground_band)
        reach = np.sqrt(np.asarray(reach_sq))
        v = np.asarray(valid)
        if v.any():
            cell = float(max(np.quantile(reach[v], quantile), 1e-3))
            lo = np.asarray(centres)[v].min(0) - 1e-3
            hi = np.asarray(centres)[v].max(0) + 1e-3
        else:
            cell, lo, hi = 1.0, np.zeros(3), np.ones(3)
        dims = tuple(int(x) for x in np.maximum(np.ceil((hi - lo) / cell), 1))
        in_grid = valid & (jnp.sqrt(reach_sq) <= cell)
        order, start, cap = _build(centres, in_grid, jnp.asarray(lo, jnp.float32), cell, dims)
        big = np.flatnonzero(v & ~np.asarray(in_grid))
        nbig = max(1, 1 << int(max(len(big) - 1, 0)).bit_length())
        big = np.concatenate([big, np.full(nbig - len(big), g.capacity)]).astype(np.int32)
        return cls(jnp.asarray(lo, jnp.float32), jnp.float32(cell), jnp.asarray(dims, jnp.int32), order, start, cap,
                   centres, reach_sq, jnp.asarray(big), valid, int(tolerance))

    def hit_counts(self, points) -> jax.Array:
        """(M,) hits per point.  Work follows the candidates actually near the points: their
        (point, Gaussian) pairs fill a buffer whose size doubles (eagerly) until all fit."""
        points = jnp.asarray(points, jnp.float32)
        chex.assert_rank(points, 2)
        m = points.shape[0]
        key = m
        budget = self._budget.get(key, 1 << int(max(64 * m, 1024) - 1).bit_length())
        while True:
            counts, total = _query(points, self.origin, self.cell, self.dims, self.order, self.cell_start,
                                   self.centres, self.reach_sq, self.big, self.valid, budget)
            if isinstance(total, jax.core.Tracer) or int(total) <= budget:
                self._budget[key] = budget
                return counts
            budget = 1 << (int(total) - 1).bit_length()

    def check(self, points) -> jax.Array:
        """(M,) bool: the same answers as :func:`check` on the map the index was built from."""
        return self.hit_counts(points) > self.tolerance


def _cell_ids(points, origin, cell, dims):
    ijk = jnp.floor((points - origin) / cell).astype(jnp.int32)
    ijk = jnp.clip(ijk, 0, jnp.array(dims) - 1)
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2], ijk


def _build(centres, in_grid, origin, cell, dims):
    n_cells = dims[0] * dims[1] * dims[2]
    # Offsets padded to a power-of-two number of cells: one query shape (and one compiled
    # build) per bucket, however the map's extent changes between updates.
    bucket = 1 << int(n_cells).bit_length()
    order, start, most = _build_jit(centres, in_grid, origin, jnp.float32(cell), jnp.asarray(dims, jnp.int32),
                                    bucket=bucket)
    cap = int(most) if n_cells else 1
    cap = 1 << int(max(cap - 1, 0)).bit_length()
    return order, start, cap


@functools.partial(jax.jit, static_argnames=("bucket",))
def _build_jit(centres, in_grid, origin, cell, dims, *, bucket):
    from rtguide_jax.render._binning import radix_argsort

    n_cells = dims[0] * dims[1] * dims[2]
    ids, _ = _cell_ids(centres, origin, cell, dims)
    ids = jnp.where(in_grid, ids, n_cells)
    order = radix_argsort(ids, int(bucket).bit_length())
    counts = jnp.zeros((bucket,), jnp.int32).at[ids].add(1)
    counts = jnp.where(jnp.arange(bucket) < n_cells, counts, 0)
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts)])
    return order, start, jnp.max(counts)


@functools.partial(jax.jit, static_argnames=("budget",))
def _query(points, origin, cell, dims, order, start, centres, reach_sq, big, valid, budget):
    """Hits per point from the 27 cells around it plus the big list; returns (counts, pairs needed)."""
    n = centres.shape[0]
    m = points.shape[0]
    offsets = jnp.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)], jnp.int32)
    # A ball of radius <= cell around p lies in the 3 x 3 x 3 block of cells around p's cell.
    ijk = jnp.floor((points - origin) / cell).astype(jnp.int32)
    nb = ijk[:, None, :] + offsets[None]  # (M, 27, 3)
    inside = jnp.all((nb >= 0) & (nb < dims), axis=-1)
    cid = jnp.where(inside, (nb[..., 0] * dims[1] + nb[..., 1]) * dims[2] + nb[..., 2], 0).reshape(-1)
    cnt = jnp.where(inside.reshape(-1), start[cid + 1] - start[cid], 0)  # (M * 27,)
    ends = jnp.cumsum(cnt)
    first = ends - cnt
    total = ends[-1]
    # Expand (point, cell) pairs into (point, Gaussian) candidates: slot q belongs to the last
    # pair whose first slot is <= q (pairs with no Gaussians share their successor's start).
    slot = jnp.arange(budget, dtype=jnp.int32)
    marks = jnp.zeros((budget,), jnp.int32).at[first].add(1, mode="drop")
    pair = jnp.clip(jnp.cumsum(marks) - 1, 0, m * 27 - 1)
    gauss = order[jnp.clip(start[cid[pair]] + slot - first[pair], 0, n - 1)]
    owner = pair // 27
    d2 = jnp.sum((centres[gauss] - points[owner]) ** 2, -1)
    hit = (slot < total) & (d2 < reach_sq[gauss])
    grid_hits = jax.ops.segment_sum(hit.astype(jnp.int32), owner, m)
    bslot = jnp.clip(big, 0, n - 1)
    bd2 = jnp.sum((centres[bslot][None] - points[:, None]) ** 2, -1)
    big_hits = jnp.sum(((big < n) & valid[bslot])[None] & (bd2 < reach_sq[bslot][None]), axis=1)
    return grid_hits + big_hits.astype(jnp.int32), total
