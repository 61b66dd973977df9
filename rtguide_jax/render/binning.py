"""Tile binning: which Gaussians touch which tile, in depth order.

Every Gaussian's footprint (the ellipse where alpha * exp(-q) >= 1/255, see
docs/conventions.md) is intersected exactly with the rectangle of each tile's pixel
centres, so binning changes no pixel.  Pairs (tile, Gaussian) are generated in
global depth order into a buffer of static size ``max_pairs`` and stably sorted
by tile key, which is the (tile, depth) sort of 3DGS / gsplat with the depth
already in place.  Each tile keeps its ``tile_capacity`` nearest Gaussians.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rtguide_jax.render.projection import Projected
from rtguide_jax.render.sort import sort_unique, stable_argsort


class TileLists(NamedTuple):
    ids: jax.Array  # (T, K) int32 Gaussian slot per tile, depth order; N = empty
    counts: jax.Array  # (T,) int32 Gaussians touching each tile (before the capacity cut)
    overflowed_tiles: jax.Array  # () int32 tiles with more than K Gaussians
    pairs: jax.Array  # () int32 (tile, Gaussian) pairs found
    pairs_dropped: jax.Array  # () int32 pairs cut by the per-tile capacity
    candidates_unexamined: jax.Array  # () int32 bounding-box pairs past max_pairs (not examined)


_NEAR_BITS = 0x3C23D70A  # float32 bits of 0.01, below which nothing is live
_FAR = 1e6


def depth_keys(depths, live) -> tuple[jax.Array, int]:
    """(N,) int32 keys whose stable sort is the depth order of the ``live`` slots (ties by index,
    culled last), and their bit width.  The float32 bit pattern of a positive depth is monotone
    in the depth, so sorting bits (offset by the near plane's) is sorting depths, with no rounding."""
    d = jnp.clip(depths, 0.01, _FAR)
    bits = jax.lax.bitcast_convert_type(d.astype(jnp.float32), jnp.int32) - _NEAR_BITS
    far_key = int(np.asarray(np.float32(_FAR)).view(np.int32)) - _NEAR_BITS + 1
    return jnp.where(live, jnp.maximum(bits, 0), far_key), int(far_key).bit_length()


def depth_argsort(depths, live, host_sort: bool = True):
    """Exact argsort of ``depths`` over ``live`` slots, ties by index, culled last (:func:`depth_keys`)."""
    key, bits = depth_keys(depths, live)
    return stable_argsort(key, bits, host=host_sort)


def tile_grid(width: int, height: int, tile_size: int) -> tuple[int, int]:
    return -(-width // tile_size), -(-height // tile_size)


def tile_boxes(proj: Projected, width: int, height: int, tile_size: int):
    """Per Gaussian, the tiles its footprint may touch: those whose cell the footprint's extent,
    shifted by the pixel-centre offset, overlaps (conservative: the exact test comes later).
    Returns (tx0, tx1, ty0, ty1, live), inclusive ranges; ``live`` is False for culled Gaussians
    and those whose box misses the image."""
    ntx, nty = tile_grid(width, height, tile_size)
    ts = float(tile_size)
    u = jax.lax.stop_gradient(proj.means2d[:, 0])
    v = jax.lax.stop_gradient(proj.means2d[:, 1])
    radii2d = jax.lax.stop_gradient(proj.radii2d)
    ex = proj.footprint * radii2d[:, 0]  # semi-axes of the footprint ellipse, pixels
    ey = proj.footprint * radii2d[:, 1]

    def tile_range(c, e, ntiles):
        lo = jnp.floor(jnp.clip((c - e - 0.5) / ts - 1e-4, -1.0, ntiles))
        hi = jnp.floor(jnp.clip((c + e - 0.5) / ts + 1e-4, -1.0, ntiles))
        on = (hi >= 0) & (lo <= ntiles - 1)
        lo = jnp.clip(lo, 0, ntiles - 1).astype(jnp.int32)
        hi = jnp.clip(hi, 0, ntiles - 1).astype(jnp.int32)
        return lo, hi, on

    tx0, tx1, on_x = tile_range(u, ex, ntx)
    ty0, ty1, on_y = tile_range(v, ey, nty)
    return tx0, tx1, ty0, ty1, proj.visible & on_x & on_y


def candidate_pairs(proj: Projected, width: int, height: int, tile_size: int) -> jax.Array:
    """() int32: the (tile, Gaussian) bounding-box candidates :func:`bin_gaussians` examines,
    i.e. the ``max_pairs`` that leaves ``candidates_unexamined`` at 0."""
    tx0, tx1, ty0, ty1, live = tile_boxes(proj, width, height, tile_size)
    return jnp.sum(jnp.where(live, (tx1 - tx0 + 1) * (ty1 - ty0 + 1), 0))


class PairKeys(NamedTuple):
    """The (tile, Gaussian) candidate pairs of a view in global depth order (:func:`pair_keys`)."""

    key: jax.Array  # (M,) int32 tile of each pair; num_tiles where the slot holds no pair
    gid: jax.Array  # (M,) int32 Gaussian of each slot
    total: jax.Array  # () int32 bounding-box candidates (pairs past M are not examined)


class SortedPairs(NamedTuple):
    """A view's candidate pairs and the stable permutation sorting them by tile: what the binning's
    two sorts give (:func:`renderer.sorted_pairs` makes it outside the render's program)."""

    pairs: PairKeys
    perm: jax.Array  # (M,) int32 stable argsort of pairs.key


def pair_keys(proj: Projected, order, width: int, height: int, *, tile_size: int, max_pairs: int) -> PairKeys:
    """The candidate pairs of ``proj`` generated Gaussian by Gaussian in ``order`` (the depth
    order, :func:`depth_argsort`) into ``max_pairs`` slots, each kept where the footprint ellipse
    meets its tile's rectangle of pixel centres."""
    n = proj.depths.shape[0]
    ntx, nty = tile_grid(width, height, tile_size)
    num_tiles = ntx * nty
    ts = float(tile_size)

    means2d = jax.lax.stop_gradient(proj.means2d)
    radii2d = jax.lax.stop_gradient(proj.radii2d)
    u, v = means2d[:, 0], means2d[:, 1]
    tx0, tx1, ty0, ty1, live = tile_boxes(proj, width, height, tile_size)
    wx = jnp.where(live, tx1 - tx0 + 1, 0)
    wy = jnp.where(live, ty1 - ty0 + 1, 0)
    n_boxes = wx * wy  # (N,)

    n_sorted = n_boxes[order]
    ends = jnp.cumsum(n_sorted)
    starts = ends - n_sorted
    total = ends[-1] if n > 0 else jnp.int32(0)

    # Expand: slot p belongs to the last sorted Gaussian whose start <= p.
    slot = jnp.arange(max_pairs, dtype=jnp.int32)
    marks = jnp.zeros((max_pairs,), jnp.int32).at[starts].add(1, mode="drop")
    pos = jnp.clip(jnp.cumsum(marks) - 1, 0, max(n - 1, 0))
    gid = order[pos]
    local = slot - starts[pos]
    bw = jnp.maximum(wx[gid], 1)
    tx = tx0[gid] + local % bw
    ty = ty0[gid] + local // bw

    # Exact ellipse / rectangle test, in coordinates scaled by the footprint's radii.
    x_lo = tx.astype(jnp.float32) * ts + 0.5
    x_hi = jnp.minimum((tx + 1).astype(jnp.float32) * ts, float(width)) - 0.5
    y_lo = ty.astype(jnp.float32) * ts + 0.5
    y_hi = jnp.minimum((ty + 1).astype(jnp.float32) * ts, float(height)) - 0.5
    gu, gv = u[gid], v[gid]
    dx = jnp.maximum(jnp.maximum(x_lo - gu, gu - x_hi), 0.0) / radii2d[gid, 0]
    dy = jnp.maximum(jnp.maximum(y_lo - gv, gv - y_hi), 0.0) / radii2d[gid, 1]
    fp = proj.footprint[gid]
    hit = (dx * dx + dy * dy) <= fp * fp * (1.0 + 1e-5) + 1e-6
    ok = (slot < total) & hit
    key = jnp.where(ok, ty * ntx + tx, num_tiles).astype(jnp.int32)
    return PairKeys(key, gid.astype(jnp.int32), jnp.asarray(total, jnp.int32))


def tile_order(key, num_tiles: int, host_sort: bool = True):
    """(M,) int32 stable argsort of the pairs' tile ``key`` (slots are already in depth order, so
    the result is the (tile, depth) order of 3DGS / gsplat).  One packed int32 key (tile x M +
    slot, all distinct) when it fits: a single-operand integer sort is several times faster than
    a multi-operand one (and goes to NumPy on CPU, ``render.sort``)."""
    m = key.shape[0]
    slot = jnp.arange(m, dtype=jnp.int32)
    if (num_tiles + 1) * m < 2**31:
        return sort_unique(key * m + slot, host=host_sort) % m
    return jax.lax.sort((key, slot), num_keys=1, is_stable=True)[1]


def tile_lists(sp: SortedPairs, n: int, num_tiles: int, *, tile_capacity: int) -> TileLists:
    """Each tile's ``tile_capacity`` nearest Gaussians from the sorted pairs of a map of ``n`` slots."""
    key, gid, total = sp.pairs
    max_pairs = key.shape[0]
    gid_sorted = gid[sp.perm]
    counts = jnp.zeros((num_tiles + 1,), jnp.int32).at[key].add(1)[:num_tiles]
    tile_start = jnp.cumsum(counts) - counts
    k = jnp.arange(tile_capacity, dtype=jnp.int32)
    idx = jnp.clip(tile_start[:, None] + k[None, :], 0, max_pairs - 1)
    ids = jnp.where(k[None, :] < counts[:, None], gid_sorted[idx], n).astype(jnp.int32)

    pairs = jnp.sum(counts)
    return TileLists(
        ids=ids,
        counts=counts,
        overflowed_tiles=jnp.sum((counts > tile_capacity).astype(jnp.int32)),
        pairs=pairs,
        pairs_dropped=jnp.sum(jnp.maximum(counts - tile_capacity, 0)),
        candidates_unexamined=jnp.maximum(total - max_pairs, 0).astype(jnp.int32),
    )


def bin_gaussians(
    proj: Projected,
    width: int,
    height: int,
    *,
    tile_size: int,
    tile_capacity: int,
    max_pairs: int,
    host_sort: bool = True,
    sorted_pairs: SortedPairs | None = None,
) -> TileLists:
    """The tile lists of ``proj``: the depth sort, the candidate pairs (:func:`pair_keys`), their
    sort by tile (:func:`tile_order`), each tile's nearest (:func:`tile_lists`).  ``host_sort``
    False keeps the sorts in XLA on a CPU too (``sort.stable_argsort``); ``sorted_pairs`` (the
    same view's, made outside the program) sorts nothing here."""
    n = proj.depths.shape[0]
    ntx, nty = tile_grid(width, height, tile_size)
    if sorted_pairs is None:
        live = tile_boxes(proj, width, height, tile_size)[4]
        # Global depth order (ties by slot index); culled Gaussians go last with no tiles.
        order = depth_argsort(jax.lax.stop_gradient(proj.depths), live, host_sort)
        pk = pair_keys(proj, order, width, height, tile_size=tile_size, max_pairs=max_pairs)
        sorted_pairs = SortedPairs(pk, tile_order(pk.key, ntx * nty, host_sort))
    return tile_lists(sorted_pairs, n, ntx * nty, tile_capacity=tile_capacity)
