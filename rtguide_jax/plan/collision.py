"""Collision checks of points against every Gaussian of the map (paper Sec. IV-B).

A point collides with a Gaussian when it lies within robot_radius + radius_scale * r of its
centre (lambda_g = 3 is the test of GS-Planner); Gaussians on the ground plane (z <= ground_band)
are left out, and a point is in collision when more than ``tolerance`` Gaussians hit it (the
chance constraint: how many hits count).  Two kernels with identical answers:

* ``check``: dense, every point against every Gaussian (``collides`` for one point, vmapped over
  points, scanning the Gaussians in chunks so memory stays bounded);
* ``CollisionIndex``: grids built once per map update, one per reach class (an octave of the
  reach, the last class holding every larger one, and a class's cells as large as its largest
  reach / SPLIT), so a query looks at the cells near a point in each class's grid and its
  candidates are the Gaussians near the point, whatever the mix of sizes.  Built with
  ``heights`` (the planner's check heights), it is a *slab* index instead: 2-D grids over the
  ground plane of the Gaussians whose influence ball reaches the height range, classed by the
  radius of the ball's widest cut there, and a query looks at the cells near a point's
  column; only Gaussians near the checked heights are candidates.  The final test is the same
  3-D distance test either way, so the answers are those of ``check``.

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

from rtguide_jax.render.projection import ALPHA_MIN
from rtguide_jax.types import Gaussians, capacity_bucket


@functools.partial(jax.jit, static_argnames="footprint")
def obstacles(g: Gaussians, robot_radius, radius_scale, ground_band, footprint: bool = False):
    """Per Gaussian: centre (N, 3), squared influence radius (N,), obstacle mask (N,): the arrays
    the kernels (:func:`dense_counts`, :func:`query`) test points against.

    ``footprint`` (ours): a Gaussian reaches no farther than where it is visible at all, its
    alpha exp(-d^2 / 2 r^2) >= 1/255 (the renderer's footprint), i.e. its scale is
    min(radius_scale, sqrt(2 ln(255 alpha))), and a Gaussian of alpha at most 1/255 (which the
    renderer culls) is no obstacle.  Opaque Gaussians (alpha >= e^4.5 / 255 = 0.35 at
    radius_scale 3) keep radius_scale; the nearly transparent large ones that optimisation leaves
    at the edges of doorways (alpha 0.005-0.02, r 0.12-0.23 m at 80 x 60 images) shrink to what
    they show.  Without it (these kernels' default, GS-Planner's test) every Gaussian reaches
    radius_scale r; the explorer's planner turns it on (``PlannerConfig.footprint_reach``)."""
    valid = g.valid_mask() & (g.means[:, 2] > ground_band)
    scale = radius_scale
    if footprint:
        alpha = jnp.where(valid, g.opacities, 1.0)
        shown = alpha > ALPHA_MIN
        valid = valid & shown
        scale = jnp.minimum(radius_scale, jnp.sqrt(2.0 * jnp.log(jnp.where(shown, alpha, 1.0) / ALPHA_MIN)))
    reach = robot_radius + scale * jnp.exp(jnp.where(valid, g.log_radii, -30.0))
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
               chunk: int = 65536, column: float = 0.0, footprint: bool = False):
    """(M,) int: how many Gaussians hit each point (its column when ``column`` > 0; dense).

    Gaussians with a non-finite parameter hit nothing; a point with a non-finite coordinate gets
    the map's capacity (every slot hits it: it collides, see the module docstring)."""
    points = jnp.asarray(points, jnp.float32)
    chex.assert_rank(points, 2)
    chex.assert_axis_dimension(points, 1, 3)
    centres, reach_sq, valid = obstacles(g, robot_radius, radius_scale, ground_band, footprint)
    chunk = int(min(chunk, max(g.capacity, 1)))
    return dense_counts(points, centres, reach_sq, valid, chunk, _column(column))


def check(points, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, ground_band: float = 0.1,
          tolerance: int = 0, column: float = 0.0, footprint: bool = False) -> jax.Array:
    """(M,) bool, True = collides: more than ``tolerance`` Gaussians within reach (dense kernel;
    ``footprint`` as in :func:`obstacles`).

    A Gaussian with a NaN or inf parameter is left out (no obstacle); a point with a NaN or inf
    coordinate is True (collides), whatever the tolerance and the map."""
    counts = hit_counts(points, g, robot_radius, radius_scale, ground_band=ground_band, column=column,
                        footprint=footprint)
    return (counts > tolerance) | ~finite_points(jnp.asarray(points, jnp.float32))


@dataclasses.dataclass(frozen=True)
class CollisionIndex:
    """Grids over the map's obstacles, one per reach class, built once per map update, queried by
    every plan.

    Obstacles are sorted into ``LEVELS`` classes by their reach r (the influence radius; for a
    slab index, the radius of the ball's widest cut within the slab), one octave of r each (see
    ``_class_of``), and each class gets a grid with cells at least 1 / SPLIT of its largest
    reach (:data:`SPLIT_SLAB`).  So a point's neighbourhood of cells (those within SPLIT cells per
    axis that the ball of its class's reach meets) holds every Gaussian that can hit it, and a
    cell holds a Gaussian only if its reach is within about a factor of two of the class's
    largest: a query's candidates are the Gaussians near the points,
    whatever the mix of sizes (huge Gaussians have a grid of their own, with large cells, and are
    candidates only of the points around them).  The number of classes is fixed, so every map of
    one capacity has the same shapes (up to the bucket of its cells).  Queries test their (point,
    Gaussian) candidates in fixed chunks, as many as the candidates fill.
    """

    origin: jax.Array  # (L, 3) lowest corner of each class's grid
    cell: jax.Array  # (L,) edge of each class's cells (traced: a new map does not recompile the query)
    dims: jax.Array  # (L, 3) int32 cells per axis of each class's grid (0 for an empty class; nz = 1 in a slab)
    order: jax.Array  # (N,) Gaussian slots sorted by (class, cell); slots in no grid last
    cell_start: jax.Array  # (C + 1,) offsets into order, the classes' cells one after another, C a power of two
    capacity: int  # most Gaussians in one cell, rounded up to a power of two (reported, not a bound)
    centres: jax.Array  # (N, 3)
    reach_sq: jax.Array  # (N,)
    valid: jax.Array  # (N,) bool
    tolerance: int = 0

    planar: bool = False  # True: a slab index (2-D grids over the ground plane)
    heights: tuple | None = None  # (lowest, highest) height a slab index answers for
    column: float = 0.0  # > 0: each point checks the segment up to column above it (slab only)

    @classmethod
    def build(cls, g: Gaussians, robot_radius: float, radius_scale: float = 3.0, *, ground_band: float = 0.1,
              tolerance: int = 0, heights=None, column: float = 0.0, host_sort: bool = True,
              footprint: bool = False) -> "CollisionIndex":
        """The index of ``g``'s obstacles.

        ``heights``: None for the 3-D grid (any point); a sequence of heights for a slab index,
        which answers only points at heights within [min, max] of them (the planner checks its
        robot at fixed heights), listing only the Gaussians whose influence reaches that band.
        ``column`` > 0 (slab only): each point checks the vertical segment up to ``column`` above
        it (see the module docstring).  ``host_sort`` False sorts in XLA on a CPU too (the sort
        other backends run, ``render.sort.stable_argsort``).  ``footprint``: each Gaussian's reach
        ends at its visible footprint (:func:`obstacles`).
        """
        column = _column(column)
        if column and heights is None:
            raise ValueError("a column check needs a slab index: build it with the check heights")
        planar = heights is not None
        if planar:
            heights = tuple(float(h) for h in heights)
            if not heights:
                raise ValueError(f"a slab index needs heights, got {heights}")
            # The slab spans every height a check reaches: the points' heights and their columns.
            zlo, zhi = min(heights), max(heights) + column
        else:
            zlo = zhi = 0.0
        centres, reach_sq, valid = obstacles(g, robot_radius, radius_scale, ground_band, footprint)
        band = (jnp.float32(zlo), jnp.float32(zhi))
        stride = max(1, g.capacity // CLASS_SAMPLE)
        lowest = _lowest_octave(_octave_counts(centres, reach_sq, valid, *band, planar=planar, stride=stride))
        count, most, lo, hi = (np.asarray(a, np.float64) for a in
                               _class_summary(centres, reach_sq, valid, *band, jnp.int32(lowest), planar=planar))
        origin, cell, dims = _grids(count, most, lo, hi, planar=planar, zlo=zlo)
        n_cells = int(np.prod(dims, axis=1).sum())
        # Offsets padded to a power-of-two number of cells above a floor: one query shape (and one
        # compiled build) per bucket, however the map's extent changes between updates.
        bucket = max(MIN_CELLS, 1 << n_cells.bit_length())
        order, start, most = _sort_cells(centres, reach_sq, valid, *band, jnp.int32(lowest),
                                         jnp.asarray(origin, jnp.float32), jnp.asarray(cell, jnp.float32),
                                         jnp.asarray(dims, jnp.int32), bucket=bucket, planar=planar, host=host_sort)
        cap = 1 << int(max(int(most) - 1, 0)).bit_length()
        return cls(jnp.asarray(origin, jnp.float32), jnp.asarray(cell, jnp.float32), jnp.asarray(dims, jnp.int32),
                   order, start, cap, centres, reach_sq, valid, int(tolerance), planar=planar,
                   heights=(zlo, max(heights)) if planar else None, column=column)

    def query_arrays(self) -> tuple:
        """The arrays :func:`query` takes after the points, in its order (a sharded query
        replicates them)."""
        return (self.origin, self.cell, self.dims, self.order, self.cell_start, self.centres, self.reach_sq)

    def hit_counts(self, points) -> jax.Array:
        """(M,) hits per point.  Work follows the candidates actually near the points: their
        (point, Gaussian) pairs are tested in fixed chunks, as many as they fill (one compiled
        shape for every map and query, traced or not).  A point with a non-finite coordinate
        gets the map's capacity (every slot hits it), as :func:`hit_counts`."""
        points, m = self.padded(points)
        counts, _ = query(points, *self.query_arrays(), planar=self.planar, column=self.column)
        return counts[:m]

    def padded(self, points, multiple: int = 1):
        """(rows, 3) float32 points and M, the number of them given: M (checked) points padded to
        a power of two >= ``QUERY_MIN_POINTS`` (then to a multiple of ``multiple``, the devices of
        a sharded query) with points far outside every grid (no cell), whose answers are 0 and
        sliced off.  The plan's batches, graph links, viewpoints and contact checks of 1 to ~2000
        points share one compiled query per index shape."""
        points = jnp.asarray(points, jnp.float32)
        chex.assert_rank(points, 2)
        self._check_heights(points)
        m = points.shape[0]
        rows = capacity_bucket(m, minimum=QUERY_MIN_POINTS)
        rows += (-rows) % multiple
        if rows > m:
            far = jnp.broadcast_to(_far(self.origin), (rows - m, 3))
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


# Reach classes of an index: three octaves from the lowest (which also holds every smaller
# reach) and a last class for every larger one (huge Gaussians).  A fixed number, so that maps of
# one capacity share compiled shapes; a query's fixed work (per point, class and cell) grows with it.
LEVELS = 4
# Octaves counted for the choice of the lowest class, 2^-OCTAVES to 2^OCTAVES metres.
OCTAVES = 32
# Slots sampled (every capacity // CLASS_SAMPLE-th) to place the classes.
CLASS_SAMPLE = 1 << 16
# Class 0 is the first octave where the count of reaches up to it passes this fraction: the
# smallest few (a slab's grazing cuts) join it rather than push the classes below the bulk of
# the map (they are found: class 0's cells are its largest reach).
SMALL_FRACTION = 0.05
# A class's grid has at most max(LEVEL_MIN_CELLS SPLIT^2, CELLS_PER_GAUSSIAN SPLIT x its
# Gaussians) cells (its cells grow past its largest reach / SPLIT where the reaches are tiny
# against the map's extent), so the cell offsets stay within a few times the map's capacity.
LEVEL_MIN_CELLS = 1 << 12
CELLS_PER_GAUSSIAN = 2
# Floor of the cell-offset bucket: an exploration's index changes shape mostly when the map's
# capacity does (each new shape recompiles the query, ~1.5 s on a 2-core CPU).
MIN_CELLS = 1 << 15
# Cells per reach along each axis: a class's cells are its largest reach / SPLIT wide (with the
# margins below), so the Gaussians that can hit a point lie within SPLIT cells of its cell along
# each axis, and a query takes, per offset across the run axis, only the run of cells that the
# ball of the class's reach about the point meets there (bounded by the distance to that
# column of cells).  Finer cells fit that ball more tightly: the cells a query reads cover
# about 9 R^2 for 1, 5.5 R^2 for 2, 4.7 R^2 for 3 (slab), against pi R^2 for the disc itself,
# while the runs per point grow as 2 SPLIT + 1 (slab) or its square (3-D grid, whose runs go
# along z).  Slab 3: the planner's reaches (robot radius + lambda_g r) are nearly one size, so the
# candidates near walls fall by half; 3-D 1.
SPLIT_SLAB = 3
SPLIT_GRID = 1


def _split(planar: bool) -> int:
    return SPLIT_SLAB if planar else SPLIT_GRID


# Relative and absolute margins of a cell over its class's largest reach, and the most cells
# along one axis: float32 rounding of a cell index (about 2.4e-7 of it, at most ~1e-3 of a cell
# at 4096 cells, plus the rounding of coordinates up to ~1 km) cannot lose a neighbour.
CELL_MARGIN = (4e-3, 1e-4)
MAX_AXIS_CELLS = 1 << 12


def _far(origin):
    """(3,) a point far outside every grid of an index (below all their corners)."""
    return jnp.min(origin, axis=0) - 1e4


def _members(centres, reach_sq, valid, zlo, zhi, planar):
    """(N,) bool, the obstacles a grid lists, and (N,) their reach.  A slab index lists the
    Gaussians whose ball reaches into [zlo, zhi], with the radius of the ball's widest cut there
    (grown by 1 mm so that float32 rounding of the cut cannot lose one)."""
    if not planar:
        return valid, jnp.sqrt(reach_sq)
    z = centres[:, 2]
    dz = jnp.maximum(0.0, jnp.maximum(zlo - z, z - zhi))
    cut_sq = reach_sq - dz * dz
    return valid & (cut_sq > 0), jnp.sqrt(jnp.maximum(cut_sq, 0.0)) + 1e-3


def _octave(reach):
    """(N,) int32 floor(log2(reach)), clamped to [-OCTAVES, OCTAVES)."""
    return jnp.clip(jnp.floor(jnp.log2(jnp.maximum(reach, 1e-30))), -OCTAVES, OCTAVES - 1).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("planar", "stride"))
def _octave_counts(centres, reach_sq, valid, zlo, zhi, *, planar, stride):
    """(2 OCTAVES,) int32: how many listed obstacles among every ``stride``-th slot have their
    reach in each octave [2^k, 2^(k+1)) (a sample is enough to place the classes: any placement
    gives the same answers)."""
    member, reach = _members(centres[::stride], reach_sq[::stride], valid[::stride], zlo, zhi, planar)
    return jax.ops.segment_sum(member.astype(jnp.int32), _octave(reach) + OCTAVES, 2 * OCTAVES)


def _lowest_octave(counts) -> int:
    """Host side: the octave of class 0, the first one where the count of reaches up to it
    passes ``SMALL_FRACTION`` of them all (0 for none)."""
    below = np.cumsum(np.asarray(counts, np.int64))
    return int(np.argmax(below > SMALL_FRACTION * below[-1])) - OCTAVES if below[-1] else 0


def _class_of(reach, lowest):
    """(N,) int32 reach class: octave ``lowest`` + l for class l, class 0 every smaller reach,
    the last class every larger one."""
    return jnp.clip(_octave(reach) - lowest, 0, LEVELS - 1)


@functools.partial(jax.jit, static_argnames=("planar",))
def _class_summary(centres, reach_sq, valid, zlo, zhi, lowest, *, planar):
    """Per class, of the obstacles a grid lists: count (L,), largest reach (L,); and the lowest
    and highest listed centre ((3,) each).  Masked reductions (no scatter: XLA fuses them)."""
    member, reach = _members(centres, reach_sq, valid, zlo, zhi, planar)
    level = jnp.where(member, _class_of(reach, lowest), LEVELS)
    # One variadic reduction (a single pass over the map): per class its count and largest
    # reach, then the box of the listed centres.
    ops = ([(level == lvl).astype(jnp.int32) for lvl in range(LEVELS)]
           + [jnp.where(level == lvl, reach, 0.0) for lvl in range(LEVELS)]
           + [jnp.where(member, centres[:, a], jnp.inf) for a in range(3)]
           + [jnp.where(member, centres[:, a], -jnp.inf) for a in range(3)])
    init = [jnp.int32(0)] * LEVELS + [jnp.float32(0.0)] * LEVELS + [jnp.float32(jnp.inf)] * 3 + [jnp.float32(-jnp.inf)] * 3

    def combine(x, y):
        return tuple([x[i] + y[i] for i in range(LEVELS)] + [jnp.maximum(x[i], y[i]) for i in range(LEVELS, 2 * LEVELS)]
                     + [jnp.minimum(x[i], y[i]) for i in range(2 * LEVELS, 2 * LEVELS + 3)]
                     + [jnp.maximum(x[i], y[i]) for i in range(2 * LEVELS + 3, 2 * LEVELS + 6)])

    out = jax.lax.reduce(tuple(ops), tuple(init), combine, (0,))
    return (jnp.stack(out[:LEVELS]), jnp.stack(out[LEVELS:2 * LEVELS]), jnp.stack(out[2 * LEVELS:2 * LEVELS + 3]),
            jnp.stack(out[2 * LEVELS + 3:]))


def _grids(count, largest, lo, hi, *, planar, zlo):
    """Per class (host side, float64): the grid's corner (L, 3), cell edge (L,) and cells per
    axis (L, 3), every grid over the box of the listed centres; an empty class gets no cells."""
    axes = 2 if planar else 3
    origin = np.zeros((LEVELS, 3))
    cell = np.ones(LEVELS)
    dims = np.zeros((LEVELS, 3), np.int64)
    if not np.all(np.isfinite(lo)):
        return origin, cell, dims
    corner, extent = lo - 1e-3, hi - lo + 2e-3
    for lvl in range(LEVELS):
        if count[lvl] <= 0:
            continue
        split = _split(planar)
        edge = (largest[lvl] * (1.0 + CELL_MARGIN[0]) + CELL_MARGIN[1]) / split
        budget = max(LEVEL_MIN_CELLS * split * split, CELLS_PER_GAUSSIAN * split * int(count[lvl]))
        while (np.prod(np.ceil(extent[:axes] / edge)) > budget
               or np.max(np.ceil(extent[:axes] / edge)) > MAX_AXIS_CELLS):
            edge *= 1.25
        n = np.maximum(np.ceil(extent / edge), 1).astype(np.int64)
        origin[lvl], cell[lvl], dims[lvl] = corner, edge, n
        if planar:
            origin[lvl, 2], dims[lvl, 2] = zlo, 1
    return origin, cell, dims


def _level_offsets(dims):
    """(L,) first flat cell of each class and the number of cells of them all."""
    sizes = dims[:, 0] * dims[:, 1] * dims[:, 2]
    ends = jnp.cumsum(sizes)
    return ends - sizes, ends[-1]


def _cell_coords(points, origin, cell, dims, outside: int = 1):
    """(..., 3) int32 cell coordinates of points (..., 3) in a grid (its corner (3,), edge (),
    cells (3,)), clamped to ``outside`` + 1 cells outside the grid (so far points cannot overflow
    int32, and no cell within ``outside`` of a clamped one lies in the grid)."""
    f = jnp.floor((points - origin) / cell)
    return jnp.clip(f, -1.0 - outside, (dims + outside).astype(jnp.float32)).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("bucket", "planar", "host"))
def _sort_cells(centres, reach_sq, valid, zlo, zhi, lowest, origin, cell, dims, *, bucket, planar, host=True):
    """(order (N,), cell_start (bucket + 1,), most Gaussians in a cell ()): the obstacles sorted by
    (class, cell) with a stable sort of their flat cell ids (those in no grid last)."""
    from rtguide_jax.render.sort import stable_argsort

    member, reach = _members(centres, reach_sq, valid, zlo, zhi, planar)
    lvl = _class_of(reach, lowest)
    base, total = _level_offsets(dims)

    def pick(table):  # table[lvl] (N, ...) from a (L, ...) table: selects, cheaper than a gather on a CPU
        out = jnp.broadcast_to(table[0], lvl.shape + table.shape[1:])
        for k in range(1, LEVELS):
            out = jnp.where((lvl == k).reshape(lvl.shape + (1,) * (table.ndim - 1)), table[k], out)
        return out

    d = pick(dims)  # (N, 3)
    ijk = jnp.clip(_cell_coords(centres, pick(origin), pick(cell)[:, None], d), 0, jnp.maximum(d - 1, 0))
    if planar:
        ijk = ijk.at[:, 2].set(0)
    ids = pick(base) + (ijk[:, 0] * d[:, 1] + ijk[:, 1]) * d[:, 2] + ijk[:, 2]
    ids = jnp.where(member, ids, total)
    order = stable_argsort(ids, int(bucket).bit_length(), host=host)
    # Cell c's Gaussians are order[start[c]:start[c + 1]]: the first sorted id >= c (the padding
    # cells past the last all start where the unlisted Gaussians do).
    cells = jnp.minimum(jnp.arange(bucket + 1, dtype=jnp.int32), total)
    start = jnp.searchsorted(ids[order], cells, side="left").astype(jnp.int32)
    return order, start, jnp.max(jnp.diff(start))


# Candidate pairs tested per loop iteration of a query: work is ceil(pairs / chunk) chunks.
QUERY_CHUNK = 1 << 13
# Index queries run on a power of two of points, at least this many (padding costs little: the
# padded points have no candidates): the explorer's point batches (1, 64, 512, 1920, ...) share
# one compiled shape.
QUERY_MIN_POINTS = 1 << 11


@functools.partial(jax.jit, static_argnames=("planar", "column", "chunk"))
def query(points, origin, cell, dims, order, start, centres, reach_sq, planar=False, column=0.0, chunk=QUERY_CHUNK):
    """Hits per point from the cells around it in every class's grid (those within SPLIT cells
    that the ball of the class's reach meets, see :data:`SPLIT_SLAB`); returns (counts,
    candidate pairs tested).  ``column`` > 0 (slab): distances to each
    point's vertical segment.  The arrays are a :class:`CollisionIndex`'s ``query_arrays()``,
    passed one by one so that the sharded query (``parallel.index_hit_counts``) can replicate
    them.  A point with a non-finite coordinate takes no candidates and gets N hits, the number
    of slots."""
    n = centres.shape[0]
    m = points.shape[0]
    # A point with a non-finite coordinate collides (it gets n hits, below): it is moved outside
    # every grid first, as the padding points are, so that it takes no candidates.
    finite = finite_points(points)
    points = jnp.where(finite[:, None], points, _far(origin))
    # A ball of reach R <= SPLIT cells about p has its centre within SPLIT cells of p's cell
    # along each axis.  Cells are numbered with the last axis fastest (z; y in a slab), so for
    # each offset across that axis (the head: (dx, dy) in a grid, dx in a slab) the cells the
    # ball meets are one run of consecutive cells along it, whose Gaussians are consecutive in
    # ``order``: one (point, run) pair each.  The run is bounded by the ball: at head distance
    # e (cell units, from p to the head's column of cells) it spans p's coordinate +- sqrt(R^2
    # - e^2), with R = SPLIT in cell units (the cells carry the margins over the largest reach,
    # CELL_MARGIN, far above the rounding of these coordinates).
    k_cells = _split(planar)
    ijk = _cell_coords(points[:, None, :], origin[None], cell[None, :, None], dims[None], k_cells)  # (M, L, 3)
    local = (points[:, None, :] - origin[None]) / cell[None, :, None]  # (M, L, 3) in cells
    d = dims[None, :, None, :]  # (1, L, 1, 3)
    axis = 1 if planar else 2  # the runs' axis
    near = tuple(range(-k_cells, k_cells + 1))
    across = jnp.array([(a, b) for a in near for b in ((0,) if planar else near)], jnp.int32)  # (k, 2)
    head = ijk[:, :, None, :2] + across[None, None]  # (M, L, k, 2) the other axes' cells
    if planar:
        head = head.at[..., 1].set(0)
    other = (0,) if planar else (0, 1)
    gap_sq = 0.0
    for a in other:  # squared distance (cells) from p to the head's column, along the head axes
        lo_a = head[..., a].astype(jnp.float32)
        x = local[:, :, None, a]
        gap = jnp.maximum(0.0, jnp.maximum(lo_a - x, x - (lo_a + 1.0)))
        gap_sq = gap_sq + gap * gap
    half = jnp.sqrt(jnp.maximum(float(k_cells * k_cells) - gap_sq, 0.0))
    x = jnp.clip(local[:, :, None, axis], -1.0 - k_cells, d[..., axis].astype(jnp.float32) + k_cells)
    run = ijk[:, :, None, axis]
    low = jnp.maximum(jnp.maximum(jnp.floor(x - half).astype(jnp.int32), run - k_cells), 0)
    high = jnp.minimum(jnp.minimum(jnp.floor(x + half).astype(jnp.int32), run + k_cells), d[..., axis] - 1)
    inside = jnp.all(jnp.stack([(head[..., a] >= 0) & (head[..., a] < d[..., a]) for a in other]), axis=0)
    inside = inside & (low <= high) & (gap_sq <= float(k_cells * k_cells))
    base, _ = _level_offsets(dims)
    base = base[None, :, None]
    if planar:  # cells ix * ny + iy (nz = 1)
        first, last = base + head[..., 0] * d[..., 1] + low, base + head[..., 0] * d[..., 1] + high
    else:  # cells (ix * ny + iy) * nz + iz
        row = (head[..., 0] * d[..., 1] + head[..., 1]) * d[..., 2]
        first, last = base + row + low, base + row + high
    cid = jnp.where(inside, first, 0).reshape(-1)
    stop = jnp.where(inside, last + 1, 0).reshape(-1)
    per_point = inside.shape[1] * inside.shape[2]
    cnt = start[stop] - start[cid]  # (M * L * k,) candidates of each (point, run) pair
    total = jnp.sum(cnt)
    return jnp.where(finite, _walk_pairs(cnt, start[cid], per_point, points, order, centres, reach_sq, column,
                                         m, chunk), jnp.int32(n)), total


# Candidates of one (point, run) pair a work unit of the walk tests: a unit's candidates are
# consecutive in ``order``, so only the unit, not each candidate, looks up its pair.
WALK_DEPTH = 16


def _walk_pairs(cnt, first, per_point, points, order, centres, reach_sq, column, m, chunk):
    """(M,) hits: for each (point, run) pair q, its ``cnt[q]`` candidates ``order[first[q] + j]``
    tested against its point.  Each pair's candidates are cut into units of WALK_DEPTH (the last
    one padded), numbered over all pairs; a while loop takes ``chunk / WALK_DEPTH`` units at a
    time, so the work follows the candidates (plus at most WALK_DEPTH - 1 padding per pair) and
    one search finds the pair of WALK_DEPTH candidates."""
    n, q = centres.shape[0], cnt.shape[0]
    width = max(chunk // WALK_DEPTH, 1)
    units = (cnt + WALK_DEPTH - 1) // WALK_DEPTH
    ends = jnp.cumsum(units)
    starts = ends - units
    total = ends[-1] if q else jnp.int32(0)
    depth = jnp.arange(WALK_DEPTH, dtype=jnp.int32)

    def body(state):
        i, hits = state
        u = i * width + jnp.arange(width, dtype=jnp.int32)
        pair = jnp.clip(jnp.searchsorted(ends, u, side="right"), 0, max(q - 1, 0))
        jj = (u - starts[pair])[:, None] * WALK_DEPTH + depth[None, :]  # (width, D) candidates of the unit
        ok = (u < total)[:, None] & (jj < cnt[pair][:, None])
        gauss = order[jnp.clip(first[pair][:, None] + jj, 0, max(n - 1, 0))]
        owner = pair // per_point
        d2 = _dist_sq(centres[gauss], points[owner][:, None, :], column)
        hit = jnp.sum(ok & (d2 < reach_sq[gauss]), axis=1, dtype=jnp.int32)
        return i + 1, hits + jax.ops.segment_sum(hit, owner, m)

    rounds = (total + width - 1) // width
    return jax.lax.while_loop(lambda s: s[0] < rounds, body, (jnp.int32(0), jnp.zeros((m,), jnp.int32)))[1]

