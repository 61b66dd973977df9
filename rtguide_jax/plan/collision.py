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
    sit in a dense list ``big``.  Shapes are static per build (cell capacity is a power of two).
    """

    origin: jax.Array  # (3,)
    cell: float
    dims: tuple  # (nx, ny, nz)
    order: jax.Array  # (N,) Gaussian slots sorted by cell
    cell_start: jax.Array  # (C + 1,) offsets into order
    capacity: int  # most Gaussians in one cell (power of two)
    centres: jax.Array  # (N, 3)
    reach_sq: jax.Array  # (N,)
    in_grid: jax.Array  # (N,) bool
    big: jax.Array  # (B,) slots of Gaussians with reach > cell (N = padding)
    valid: jax.Array  # (N,) bool
    tolerance: int = 0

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
        return cls(jnp.asarray(lo, jnp.float32), cell, dims, order, start, cap, centres, reach_sq, in_grid,
                   jnp.asarray(big), valid, int(tolerance))

    def hit_counts(self, points) -> jax.Array:
        points = jnp.asarray(points, jnp.float32)
        chex.assert_rank(points, 2)
        return _query(points, self.origin, self.cell, self.dims, self.order, self.cell_start, self.capacity,
                      self.centres, self.reach_sq, self.in_grid, self.big, self.valid)

    def check(self, points) -> jax.Array:
        """(M,) bool: the same answers as :func:`check` on the map the index was built from."""
        return self.hit_counts(points) > self.tolerance


def _cell_ids(points, origin, cell, dims):
    ijk = jnp.floor((points - origin) / cell).astype(jnp.int32)
    ijk = jnp.clip(ijk, 0, jnp.array(dims) - 1)
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2], ijk


def _build(centres, in_grid, origin, cell, dims):
    n_cells = dims[0] * dims[1] * dims[2]
    ids, _ = _cell_ids(centres, origin, cell, dims)
    ids = jnp.where(in_grid, ids, n_cells)
    from rtguide_jax.render._binning import radix_argsort

    order = radix_argsort(ids, int(n_cells).bit_length())
    counts = jnp.zeros((n_cells + 1,), jnp.int32).at[ids].add(1)[:n_cells]
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts)])
    cap = int(np.asarray(counts.max())) if n_cells else 1
    cap = 1 << int(max(cap - 1, 0)).bit_length()
    return order, start, cap


@functools.partial(jax.jit, static_argnames=("cell", "dims", "capacity"))
def _query(points, origin, cell, dims, order, start, capacity, centres, reach_sq, in_grid, big, valid):
    n = centres.shape[0]
    offsets = jnp.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)], jnp.int32)
    k = jnp.arange(capacity, dtype=jnp.int32)
    dims_a = jnp.array(dims, jnp.int32)

    def one(p):
        # A ball of radius <= cell around p lies in the 3 x 3 x 3 block of cells around p's cell.
        ijk = jnp.floor((p - origin) / cell).astype(jnp.int32)
        nb = ijk[None, :] + offsets  # (27, 3)
        inside = jnp.all((nb >= 0) & (nb < dims_a), axis=-1)
        cid = (nb[:, 0] * dims[1] + nb[:, 1]) * dims[2] + nb[:, 2]
        cid = jnp.where(inside, cid, 0)
        s, e = start[cid], start[cid + 1]
        idx = s[:, None] + k[None, :]
        ok = inside[:, None] & (idx < e[:, None])  # (27, K)
        slot = jnp.where(ok, order[jnp.clip(idx, 0, n - 1)], 0)
        d2 = jnp.sum((centres[slot] - p) ** 2, -1)
        grid_hits = jnp.sum((ok & (d2 < reach_sq[slot])).astype(jnp.int32))
        bslot = jnp.clip(big, 0, n - 1)
        bd2 = jnp.sum((centres[bslot] - p) ** 2, -1)
        big_hits = jnp.sum(((big < n) & valid[bslot] & (bd2 < reach_sq[bslot])).astype(jnp.int32))
        return grid_hits + big_hits

    return jax.vmap(one)(points)
