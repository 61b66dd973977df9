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
  influence is larger than a cell.  Built with ``heights`` (the planner's check heights), it is
  a *slab* index instead: a 2-D grid of small cells over the ground plane, each listing every
  Gaussian whose influence ball reaches into the cell's column within the height range, so a
  query looks at one cell, and only Gaussians near the checked heights are candidates.  The
  final test is the same 3-D distance test either way, so the answers are those of ``check``.

``column`` > 0 checks a vertical capsule instead of a ball: a point p stands for the robot's
axis from p_z up to p_z + column, and a Gaussian hits it when its centre lies within its reach
of that segment (horizontal distance and the height outside [p_z, p_z + column]).  One query per
point covers the robot's whole height band, where checking several heights takes one query per
height (and leaves the gaps between the balls unchecked).  GS-Planner checks a ball; a column is
our addition for ground robots whose body spans table-top heights.

Non-finite inputs (the same rule in every kernel, dense, grid, slab and column):

* A Gaussian with a NaN or inf parameter (``Gaussians.valid_mask``) is *left out*: it is no
  obstacle and hits no point.  Its centre or its radius is unknown, so it cannot be located; a
  map whose parameters went NaN is the mapper's fault to fix (it prunes such Gaussians at the end
  of every round, ``mapping.prune_mask``), not something to plan around.
* A query point with a NaN or inf coordinate cannot be placed, so it is answered with the safe
  answer: it *collides*.  Its hit count is the number of slots of the kernel's map (every slot
  counts as hitting it; under ``parallel``'s split of the Gaussians, the sum over the shards) and
  ``check`` / ``CollisionIndex.check`` return True for it whatever the tolerance and the map (an
  empty map included).  It takes no candidates from the grid (it is moved outside it, as the
  padding points are), and a slab index does not refuse it for its height.

Finite points and finite maps get exactly the answers they got before these rules.
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax.types import Gaussians, capacity_bucket


def obstacles(g: Gaussians, robot_radius, radius_scale, ground_band):
    """Per Gaussian: centre (N, 3), squared influence radius (N,), obstacle mask (N,): the arrays
    the kernels (:func:`dense_counts`, :func:`query`) test points against."""
    valid = g.valid_mask() & (g.means[:, 2] > ground_band)
    reach = robot_radius + radius_scale * jnp.exp(jnp.where(valid, g.log_radii, -30.0))
    return jnp.where(valid[:, None], g.means, 0.0), reach**2, valid


def _dist_sq(centres, points, column: float = 0.0):
    """Squared distance from centres (..., 3) to the points (..., 3), or (``column`` > 0, a static
    float) to the vertical segments from each point up by ``column``."""
    if not column:
        return jnp.sum((centres - points) ** 2, axis=-1)
    dxy = jnp.sum((centres[..., :2] - points[..., :2]) ** 2, axis=-1)
    z = centres[..., 2] - points[..., 2]
    dz = jnp.maximum(0.0, jnp.maximum(-z, z - column))
    return dxy + dz * dz


def finite_points(points) -> jax.Array:
    """(M,) bool: the points (M, 3) whose three coordinates are finite (the others collide)."""
    return jnp.all(jnp.isfinite(points), axis=-1)


def collides(point, centres, reach_sq, valid, column: float = 0.0):
    """Number of Gaussians hitting one point (3,) (or its column); a NaN point hits nothing here
    (the kernels, :func:`dense_counts` and :func:`query`, answer non-finite points themselves)."""
    d2 = _dist_sq(centres, point, column)
    return jnp.sum((valid & (d2 < reach_sq)).astype(jnp.int32))


@functools.partial(jax.jit, static_argnames=("chunk", "column"))
def dense_counts(points, centres, reach_sq, valid, chunk, column=0.0):
    """(M,) int32 hits per point against every obstacle (arrays of :func:`obstacles`), the
    obstacles scanned ``chunk`` at a time so memory stays bounded (the dense kernel).  A point
    with a non-finite coordinate gets N, the number of slots (every slot hits it)."""
    n = centres.shape[0]
    pad = (-n) % chunk
    centres = jnp.pad(centres, ((0, pad), (0, 0)))
    reach_sq = jnp.pad(reach_sq, (0, pad))
    valid = jnp.pad(valid, (0, pad))

    def body(counts, blk):
        c, r, v = blk
        return counts + jax.vmap(lambda p: collides(p, c, r, v, column))(points), None

    blocks = (centres.reshape(-1, chunk, 3), reach_sq.reshape(-1, chunk), valid.reshape(-1, chunk))
    counts, _ = jax.lax.scan(body, jnp.zeros(points.shape[0], jnp.int32), blocks)
    return jnp.where(finite_points(points), counts, jnp.int32(n))


def _column(column) -> float:
    column = float(column)
    if not (column >= 0.0 and np.isfinite(column)):
        raise ValueError(f"column must be a finite height >= 0, got {column}")
    return column


def hit_counts(points, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, ground_band: float = 0.1,
               chunk: int = 65536, column: float = 0.0):
    """(M,) int: how many Gaussians hit each point (its column when ``column`` > 0; dense).

    Gaussians with a non-finite parameter hit nothing; a point with a non-finite coordinate gets
    the map's capacity (every slot hits it: it collides, see the module docstring)."""
    points = jnp.asarray(points, jnp.float32)
    chex.assert_rank(points, 2)
    chex.assert_axis_dimension(points, 1, 3)
    centres, reach_sq, valid = obstacles(g, robot_radius, radius_scale, ground_band)
    chunk = int(min(chunk, max(g.capacity, 1)))
    return dense_counts(points, centres, reach_sq, valid, chunk, _column(column))


def check(points, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, ground_band: float = 0.1,
          tolerance: int = 0, column: float = 0.0) -> jax.Array:
    """(M,) bool, True = collides: more than ``tolerance`` Gaussians within reach (dense kernel).

    A Gaussian with a NaN or inf parameter is left out (no obstacle); a point with a NaN or inf
    coordinate is True (collides), whatever the tolerance and the map."""
    counts = hit_counts(points, g, robot_radius, radius_scale, ground_band=ground_band, column=column)
    return (counts > tolerance) | ~finite_points(jnp.asarray(points, jnp.float32))


@dataclasses.dataclass(frozen=True)
class CollisionIndex:
    """A uniform grid over the map's obstacles, built once per map update, queried by every plan.

    Cells have the edge ``cell`` >= the influence radius of every Gaussian in the grid, so the
    27 cells around a point hold every Gaussian that can hit it; Gaussians with a larger reach
    sit in a dense list ``big``.  Queries test their (point, Gaussian) candidates in fixed chunks,
    as many as the candidates fill, so their work follows the Gaussians near the points.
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

    span: int = 1  # cells searched on each side of a point's cell: 1 (3-D grid), 0 (slab)
    heights: tuple | None = None  # (lowest, highest) height a slab index answers for
    column: float = 0.0  # > 0: each point checks the segment up to column above it (slab only)

    @classmethod
    def build(cls, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, ground_band: float = 0.1,
              tolerance: int = 0, quantile: float = 0.99, heights=None,
              slab_cell: float = 0.1, column: float = 0.0) -> "CollisionIndex":
        """The index of ``g``'s obstacles.

        ``heights``: None for the 3-D grid (any point); a sequence of heights for a slab index,
        which answers only points at heights within [min, max] of them (the planner checks its
        robot at fixed heights) with ``slab_cell``-metre cells.  ``column`` > 0 (slab only): each
        point checks the vertical segment up to ``column`` above it (see the module docstring).
        """
        column = _column(column)
        if column and heights is None:
            raise ValueError("a column check needs a slab index: build it with the check heights")
        centres, reach_sq, valid = obstacles(g, robot_radius, radius_scale, ground_band)
        if heights is not None:
            return cls._build_slab(g, centres, reach_sq, valid, tuple(float(h) for h in heights), float(slab_cell),
                                   int(tolerance), column)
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
        big = _pow2_pad(np.flatnonzero(v & ~np.asarray(in_grid)), g.capacity).astype(np.int32)
        return cls(jnp.asarray(lo, jnp.float32), jnp.float32(cell), jnp.asarray(dims, jnp.int32), order, start, cap,
                   centres, reach_sq, jnp.asarray(big), valid, int(tolerance))

    @classmethod
    def _build_slab(cls, g, centres, reach_sq, valid, heights, cell, tolerance, column=0.0):
        if not heights or cell <= 0:
            raise ValueError(f"a slab index needs heights and a positive cell, got {heights} and {cell}")
        # The slab spans every height a check reaches: the points' heights and their columns.
        zlo, zhi = min(heights), max(heights) + column
        c = np.asarray(centres, np.float64)
        r2 = np.asarray(reach_sq, np.float64)
        v = np.asarray(valid)
        # Squared radius of the ball's widest cut within [zlo, zhi]: a point of the slab can only
        # be hit from within this disk.  Grown by 1 mm so float32 cell rounding cannot lose one.
        dz = np.maximum(0.0, np.maximum(zlo - c[:, 2], c[:, 2] - zhi))
        in_slab = v & (r2 - dz * dz > 0)
        rho = np.sqrt(np.maximum(r2 - dz * dz, 0.0)) + 1e-3
        n = g.capacity
        if in_slab.any():
            lo = (c[in_slab, :2] - rho[in_slab, None]).min(0) - 1e-3
            hi = (c[in_slab, :2] + rho[in_slab, None]).max(0) + 1e-3
        else:
            lo, hi = np.zeros(2), np.ones(2)
        dims = np.maximum(np.ceil((hi - lo) / cell), 1).astype(np.int64)
        i0 = np.clip(np.floor((c[:, :2] - rho[:, None] - lo) / cell), 0, dims - 1).astype(np.int64)
        i1 = np.clip(np.floor((c[:, :2] + rho[:, None] - lo) / cell), 0, dims - 1).astype(np.int64)
        w = np.where(in_slab[:, None], i1 - i0 + 1, 0)
        ncells = w[:, 0] * w[:, 1]
        # Gaussians spanning more than 16 x 16 cells are few (huge ones): a dense list, as the grid's.
        huge = ncells > 256
        ncells = np.where(huge, 0, ncells)
        gid = np.repeat(np.arange(n), ncells)
        local = np.arange(len(gid)) - np.repeat(np.cumsum(ncells) - ncells, ncells)
        wx = np.maximum(w[gid, 0], 1)
        ix, iy = i0[gid, 0] + local % wx, i0[gid, 1] + local // wx
        cid = ix * dims[1] + iy
        order = gid[np.argsort(cid, kind="stable")]
        n_cells = int(dims[0] * dims[1])
        counts = np.bincount(cid, minlength=n_cells)
        # Powers of two (cells, list length, big list) above floors: few compiled query shapes
        # across the map updates of an exploration.
        # The floors are sized so that an exploration's index changes shape mostly when the map's
        # capacity does: 2^15 cells of 10 cm (a 330 m2 floor), 64 list entries per slot (an
        # exploration's maps list 30-40), 256 big Gaussians.  Each new shape recompiles the query
        # (~1.5 s on a 2-core CPU), and the list sizes cost nothing per query (gathers only).
        bucket = max(SLAB_MIN_CELLS, 1 << int(n_cells).bit_length())
        start = np.zeros(bucket + 1, np.int64)
        start[1: n_cells + 1] = np.cumsum(counts)
        start[n_cells + 1:] = start[n_cells]
        order = _pow2_pad(order, 0, floor=max(1 << 16, SLAB_ENTRIES_PER_SLOT * n))
        big = _pow2_pad(np.flatnonzero(huge), n, floor=SLAB_MIN_BIG)
        cap = 1 << int(max(int(counts.max()) if n_cells else 1, 1) - 1).bit_length()
        return cls(jnp.asarray(np.r_[lo, zlo], jnp.float32), jnp.float32(cell),
                   jnp.asarray([dims[0], dims[1], 1], jnp.int32), jnp.asarray(order, jnp.int32),
                   jnp.asarray(start, jnp.int32), cap, centres, reach_sq, jnp.asarray(big, jnp.int32), valid,
                   int(tolerance), span=0, heights=(zlo, max(heights)), column=column)

    def hit_counts(self, points) -> jax.Array:
        """(M,) hits per point.  Work follows the candidates actually near the points: their
        (point, Gaussian) pairs are tested in fixed chunks, as many as they fill (one compiled
        shape for every map and query, traced or not).  A point with a non-finite coordinate
        gets the map's capacity (every slot hits it), as :func:`hit_counts`."""
        points, m = self.padded(points)
        counts, _ = query(points, self.origin, self.cell, self.dims, self.order, self.cell_start, self.centres,
                          self.reach_sq, self.big, self.valid, span=self.span, column=self.column)
        return counts[:m]

    def padded(self, points, multiple: int = 1):
        """(rows, 3) float32 points and M, the number of them given: M (checked) points padded to
        a power of two >= ``QUERY_MIN_POINTS`` (then to a multiple of ``multiple``, the devices of
        a sharded query) with points far outside the index (no cell, out of every big Gaussian's
        reach), whose answers are 0 and sliced off.  The plan's batches, graph links, viewpoints
        and contact checks of 1 to ~2000 points share one compiled query per index shape."""
        points = jnp.asarray(points, jnp.float32)
        chex.assert_rank(points, 2)
        self._check_heights(points)
        m = points.shape[0]
        rows = capacity_bucket(m, minimum=QUERY_MIN_POINTS)
        rows += (-rows) % multiple
        if rows > m:
            far = jnp.broadcast_to(self.origin - 1e4, (rows - m, 3))
            points = jnp.concatenate([points, far.astype(jnp.float32)])
        return points, m

    def check(self, points) -> jax.Array:
        """(M,) bool: the same answers as :func:`check` on the map the index was built from
        (Gaussians with a non-finite parameter are no obstacle; a point with a non-finite
        coordinate is True, collides, whatever the tolerance and the map)."""
        counts = self.hit_counts(points)
        return (counts > self.tolerance) | ~finite_points(jnp.asarray(points, jnp.float32))

    def _check_heights(self, points):
        """A slab index answers only for points at its heights (concrete points are checked;
        points with a non-finite coordinate are answered, True, wherever they are)."""
        if self.heights is None or isinstance(points, jax.core.Tracer):
            return
        p = np.asarray(points)
        z = p[np.all(np.isfinite(p), axis=-1), 2]
        lo, hi = self.heights
        if z.size and (z.min() < lo - 1e-6 or z.max() > hi + 1e-6):
            raise ValueError(f"this slab index answers for heights in [{lo}, {hi}]; got points at "
                             f"{float(z.min()):.3f}..{float(z.max()):.3f} (build it with those heights)")


def _pow2_pad(ids, fill, floor: int = 1):
    """``ids`` padded with ``fill`` to the next power of two >= max(len, floor): one compiled query
    shape per bucket, however the map changes between updates."""
    size = max(floor, 1 << int(max(len(ids), 1) - 1).bit_length())
    return np.concatenate([ids, np.full(size - len(ids), fill, dtype=np.asarray(ids).dtype)])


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
    from rtguide_jax.render.sort import stable_argsort

    n_cells = dims[0] * dims[1] * dims[2]
    ids, _ = _cell_ids(centres, origin, cell, dims)
    ids = jnp.where(in_grid, ids, n_cells)
    order = stable_argsort(ids, int(bucket).bit_length())
    counts = jnp.zeros((bucket,), jnp.int32).at[ids].add(1)
    counts = jnp.where(jnp.arange(bucket) < n_cells, counts, 0)
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts)])
    return order, start, jnp.max(counts)


# Candidate pairs tested per loop iteration of a query: work is ceil(pairs / chunk) chunks.
QUERY_CHUNK = 1 << 13
# Index queries run on a power of two of points, at least this many (padding costs little: the
# padded points have no candidates): the explorer's point batches (1, 64, 512, 1920, ...) share
# one compiled shape.
QUERY_MIN_POINTS = 1 << 11
# Floors of a slab index's shapes (see CollisionIndex._build_slab).
SLAB_MIN_CELLS = 1 << 15
SLAB_ENTRIES_PER_SLOT = 64
SLAB_MIN_BIG = 256


@functools.partial(jax.jit, static_argnames=("span", "column", "chunk"))
def query(points, origin, cell, dims, order, start, centres, reach_sq, big, valid, span=1, column=0.0,
          chunk=QUERY_CHUNK):
    """Hits per point from the cells around it (27 for span 1, its own for span 0) plus the big
    list; returns (counts, candidate pairs tested).  ``column`` > 0 (span 0): distances to each
    point's vertical segment.  The arrays are a :class:`CollisionIndex`'s fields, passed one by
    one so that the sharded query (``parallel.index_hit_counts``) can replicate them.  A point with
    a non-finite coordinate takes no candidates and gets N hits, the number of slots."""
    n = centres.shape[0]
    m = points.shape[0]
    # A point with a non-finite coordinate collides (it gets n hits, below): it is moved outside
    # the grid first, as the padding points are, so that it takes no candidates.
    finite = finite_points(points)
    points = jnp.where(finite[:, None], points, origin - 1e4)
    near = tuple(range(-span, span + 1))
    offsets = jnp.array([(a, b, c) for a in near for b in near for c in near], jnp.int32)
    k = offsets.shape[0]
    # A ball of radius <= cell around p lies in the 3 x 3 x 3 block of cells around p's cell (a
    # slab index lists each Gaussian in every cell its disk reaches: p's own cell suffices).
    ijk = jnp.floor((points - origin) / cell).astype(jnp.int32)
    if span == 0:
        ijk = ijk.at[:, 2].set(0)  # the slab is one cell high
    nb = ijk[:, None, :] + offsets[None]  # (M, k, 3)
    inside = jnp.all((nb >= 0) & (nb < dims), axis=-1)
    cid = jnp.where(inside, (nb[..., 0] * dims[1] + nb[..., 1]) * dims[2] + nb[..., 2], 0).reshape(-1)
    cnt = jnp.where(inside.reshape(-1), start[cid + 1] - start[cid], 0)  # (M * k,)
    ends = jnp.cumsum(cnt)
    first = ends - cnt
    total = ends[-1] if m else jnp.int32(0)

    # (point, cell) pairs expand into (point, Gaussian) candidates, numbered 0 .. total - 1 in
    # pair order; candidate q belongs to the first pair whose end is past q.  A while loop takes
    # them ``chunk`` at a time, so the work follows the candidates and no buffer is sized.
    def body(state):
        i, hits = state
        slot = i * chunk + jnp.arange(chunk, dtype=jnp.int32)
        pair = jnp.clip(jnp.searchsorted(ends, slot, side="right"), 0, m * k - 1)
        gauss = order[jnp.clip(start[cid[pair]] + slot - first[pair], 0, order.shape[0] - 1)]
        owner = pair // k
        d2 = _dist_sq(centres[gauss], points[owner], column)
        hit = (slot < total) & (d2 < reach_sq[gauss])
        return i + 1, hits + jax.ops.segment_sum(hit.astype(jnp.int32), owner, m)

    rounds = (total + chunk - 1) // chunk
    _, grid_hits = jax.lax.while_loop(lambda s: s[0] < rounds, body, (jnp.int32(0), jnp.zeros((m,), jnp.int32)))
    bslot = jnp.clip(big, 0, n - 1)
    bd2 = _dist_sq(centres[bslot][None], points[:, None], column)
    big_hits = jnp.sum(((big < n) & valid[bslot])[None] & (bd2 < reach_sq[bslot][None]), axis=1)
    counts = grid_hits + big_hits.astype(jnp.int32)
    return jnp.where(finite, counts, jnp.int32(n)), total
