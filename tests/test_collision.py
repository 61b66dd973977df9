"""CollisionIndex on maps of mixed Gaussian sizes, against NumPy brute force.

Three radius mixes (uniform radii in [0.005, 0.05] m, a log-normal mix, a few huge Gaussians
among small ones); the 3-D grid, the slab index and its column check; the query's candidates
following the Gaussians near the points, not the size of the map; one compiled shape per
capacity; the XLA sort other backends run, checked on CPU.
"""

import dataclasses

import numpy as np
import pytest

import rtguide_jax as rg
from rtguide_jax.plan import collision

ROBOT = 0.25
BAND = 0.1


def radii_of(mix, n, rng):
    if mix == "uniform":
        return rng.uniform(0.005, 0.05, n)
    if mix == "lognormal":
        return np.minimum(np.exp(rng.normal(np.log(0.02), 0.8, n)), 0.5)
    r = rng.uniform(0.005, 0.05, n)  # "huge": a few Gaussians of 0.5 to 2 m among small ones
    r[rng.choice(n, 4, replace=False)] = rng.uniform(0.5, 2.0, 4)
    return r


def mixed_map(mix, n, seed, box=(3.0, 3.0, 1.5), capacity=512):
    rng = np.random.default_rng(seed)
    means = rng.uniform([0, 0, 0], box, (n, 3))
    return rg.Gaussians.create(means, radii_of(mix, n, rng), np.zeros((n, 3)), np.full(n, 0.5), capacity=capacity)


def brute_counts(points, g, column=0.0, robot=ROBOT):
    """Hits per point (its vertical segment up by ``column``) in float64, every Gaussian tested."""
    m = np.asarray(g.means, np.float64)
    reach = robot + 3.0 * np.asarray(g.radii, np.float64)
    keep = (np.asarray(g.active) > 0.5) & (m[:, 2] > BAND)
    p = np.asarray(points, np.float64)
    dxy = np.sum((p[:, None, :2] - m[None, :, :2]) ** 2, -1)
    z = m[None, :, 2] - p[:, None, 2]
    dz = np.maximum(0.0, np.maximum(-z, z - column))
    return np.sum((dxy + dz * dz < reach**2) & keep, axis=1)


MIXES = ["uniform", "lognormal", "huge"]


@pytest.mark.parametrize("mix", MIXES)
def test_every_radius_mix_equals_brute_force(mix):
    g = mixed_map(mix, 480, seed=MIXES.index(mix))
    rng = np.random.default_rng(10)
    pts = rng.uniform([-1, -1, 0], [4, 4, 1.5], (256, 3)).astype(np.float32)
    grid = collision.CollisionIndex.build(g, ROBOT)
    expected = brute_counts(pts, g)
    assert expected.min() == 0 and expected.max() > 5  # free and crowded points both
    np.testing.assert_array_equal(np.asarray(grid.hit_counts(pts)), expected)
    if mix == "huge":  # the huge Gaussians have grids of their own (the small ones' cells stay small), and hit points
        cells = np.asarray(grid.cell)[np.asarray(grid.dims).prod(1) > 0]
        assert cells.min() < 1.01 * (ROBOT + 3 * 0.05) and cells.max() > ROBOT + 3 * 0.5
        big = np.asarray(g.radii) > 0.4
        assert (brute_counts(pts, g) - brute_counts(pts, dataclasses.replace(g, active=np.where(big, 0.0, g.active)))).max() > 0
    heights = (0.3, 0.6)
    flat = pts.copy()
    flat[:, 2] = rng.choice(np.float32(heights), len(pts))
    slab = collision.CollisionIndex.build(g, ROBOT, heights=heights, tolerance=2)
    np.testing.assert_array_equal(np.asarray(slab.hit_counts(flat)), brute_counts(flat, g))
    np.testing.assert_array_equal(np.asarray(slab.check(flat)), brute_counts(flat, g) > 2)
    col = collision.CollisionIndex.build(g, ROBOT, heights=heights, column=0.7)
    np.testing.assert_array_equal(np.asarray(col.hit_counts(flat)), brute_counts(flat, g, 0.7))


def test_a_long_thin_map_far_from_the_origin():
    """Tiny reaches along a 300 m line 700 m from the origin (cells capped per axis, float32
    cell indices of large coordinates): still the brute-force counts, points on the hits' edges
    included."""
    rng = np.random.default_rng(6)
    n = 480
    means = np.c_[rng.uniform(700, 1000, n), rng.uniform(-0.05, 0.05, n), rng.uniform(0.2, 0.4, n)]
    g = rg.Gaussians.create(means, rng.uniform(0.002, 0.006, n), np.zeros((n, 3)), np.full(n, 0.5), capacity=512)
    # Points just inside and just outside the reach of a Gaussian, in random directions.
    direction = rng.normal(size=(256, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    k = rng.integers(0, n, 256)
    reach = 0.02 + 3.0 * np.asarray(g.radii, np.float64)[k]
    pts = (np.asarray(g.means, np.float64)[k] + direction * reach[:, None] * rng.choice([0.99, 1.01], 256)[:, None])
    pts = pts.astype(np.float32)
    expected = brute_counts(pts, g, robot=0.02)
    assert expected.min() == 0 and expected.max() > 0
    idx = collision.CollisionIndex.build(g, 0.02)
    assert np.asarray(idx.dims).max() > 1000  # many cells along the line
    np.testing.assert_array_equal(np.asarray(idx.hit_counts(pts)), expected)
    flat = pts.copy()
    flat[:, 2] = 0.3
    slab = collision.CollisionIndex.build(g, 0.02, heights=(0.3,))
    np.testing.assert_array_equal(np.asarray(slab.hit_counts(flat)), brute_counts(flat, g, robot=0.02))


@pytest.mark.parametrize("heights", [None, (0.3,)])
def test_candidates_follow_the_gaussians_near_the_points_not_the_map(heights):
    """Eleven times as many Gaussians, the extra ones far from the points (ten shifted copies of
    the near ones and four huge ones): the query tests the same candidates, up to the sparse
    classes (a slab's few grazing cuts) whose cells grow with the map's extent to bound their
    number of cells, and no more than the (point, near Gaussian) pairs."""
    rng = np.random.default_rng(3)
    n = 300
    near_means = rng.uniform([0, 0, 0.11], [2, 2, 2], (n, 3))
    near_radii = radii_of("lognormal", n, rng)
    far_means = np.concatenate([near_means + [10.0 + 3.0 * k, 0.0, 0.0] for k in range(10)]
                               + [rng.uniform([30, 0, 0.3], [40, 2, 2], (4, 3))])
    far_radii = np.r_[np.tile(near_radii, 10), np.full(4, 1.5)]
    pts = rng.uniform([0, 0, 0.3], [2, 2, 0.3], (64, 3)).astype(np.float32)

    def candidates(means, radii):
        g = rg.Gaussians.create(means, radii, np.zeros((len(radii), 3)), np.full(len(radii), 0.5), capacity=4096)
        idx = collision.CollisionIndex.build(g, ROBOT, heights=heights)
        counts, total = collision.query(idx.padded(pts)[0], *idx.query_arrays(), planar=idx.planar)
        np.testing.assert_array_equal(np.asarray(counts)[: len(pts)], brute_counts(pts, g))
        return int(total)

    alone = candidates(near_means, near_radii)
    crowded = candidates(np.r_[near_means, far_means], np.r_[near_radii, far_radii])
    assert abs(crowded - alone) <= 0.05 * alone
    assert 0 < alone < len(pts) * n


def test_maps_of_one_capacity_share_compiled_shapes():
    """Maps of every mix, size and extent within one capacity: one compiled build and query."""
    sort_before = collision._sort_cells._cache_size()
    query_before = collision.query._cache_size()
    rng = np.random.default_rng(8)
    pts = rng.uniform([0, 0, 0], [4, 4, 2], (128, 3)).astype(np.float32)
    for seed, (mix, n, box) in enumerate([("uniform", 500, (3, 3, 1.5)), ("lognormal", 300, (2, 4, 1)),
                                          ("huge", 400, (5, 3, 2))]):
        g = mixed_map(mix, n, seed, box=box)
        np.testing.assert_array_equal(np.asarray(collision.CollisionIndex.build(g, ROBOT).hit_counts(pts)),
                                      brute_counts(pts, g))
    assert collision._sort_cells._cache_size() - sort_before <= 1
    assert collision.query._cache_size() - query_before <= 1


def test_the_xla_sort_builds_the_same_index():
    """The build's sort with ``host_sort`` False is XLA's (what a GPU runs): the same index."""
    g = mixed_map("huge", 480, seed=5)
    host = collision.CollisionIndex.build(g, ROBOT)
    xla = collision.CollisionIndex.build(g, ROBOT, host_sort=False)
    assert len(np.unique(np.asarray(host.cell_start))) > 50  # many cells, in a non-trivial order
    for a, b in zip(host.query_arrays(), xla.query_arrays()):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("heights,column", [(None, 0.0), ((0.3,), 0.7)])
def test_footprint_reach_equals_brute_force_and_spares_only_faint_gaussians(heights, column):
    """With ``footprint`` a Gaussian reaches robot + min(3, sqrt(2 ln(255 alpha))) r (none below
    alpha 1/255): dense check, grid and slab index equal a float64 brute force over opacities
    from 1e-3 to 1; opaque Gaussians (alpha >= 0.36) hit exactly what they hit without it."""
    rng = np.random.default_rng(7)
    n = 480
    means = rng.uniform([0, 0, 0], (3.0, 3.0, 1.5), (n, 3))
    alpha = np.exp(rng.uniform(np.log(1e-3), 0.0, n))
    g = rg.Gaussians.create(means, radii_of("lognormal", n, rng), np.zeros((n, 3)), alpha, capacity=512)
    pts = rng.uniform([-1, -1, 0.3], [4, 4, 0.3 if heights else 1.5], (256, 3)).astype(np.float32)
    a = np.asarray(g.opacities, np.float64)  # as stored (through the logit)
    scale = np.where(a > 1 / 255, np.minimum(3.0, np.sqrt(2 * np.log(np.maximum(a * 255, 1.0)))), 0.0)
    m = np.asarray(g.means, np.float64)
    reach = ROBOT + scale * np.asarray(g.radii, np.float64)
    keep = (np.asarray(g.active) > 0.5) & (m[:, 2] > BAND) & (a > 1 / 255)
    dxy = np.sum((pts[:, None, :2] - m[None, :, :2]) ** 2, -1)
    z = m[None, :, 2] - pts[:, None, 2].astype(np.float64)
    dz = np.maximum(0.0, np.maximum(-z, z - column))
    expected = np.sum((dxy + dz * dz < reach**2) & keep, axis=1)
    assert expected.min() == 0 and expected.max() > 3
    plain = brute_counts(pts, g, column=column)
    assert np.all(expected <= plain) and np.any(expected < plain)  # faint Gaussians hit less
    idx = collision.CollisionIndex.build(g, ROBOT, heights=heights, column=column, footprint=True)
    np.testing.assert_array_equal(np.asarray(idx.hit_counts(pts)), expected)
    dense = collision.hit_counts(pts, g, ROBOT, column=column, footprint=True)
    np.testing.assert_array_equal(np.asarray(dense), expected)
    opaque = rg.Gaussians.create(means, np.asarray(g.radii)[:n], np.zeros((n, 3)), np.maximum(alpha, 0.36), capacity=512)
    np.testing.assert_array_equal(np.asarray(collision.hit_counts(pts, opaque, ROBOT, column=column, footprint=True)),
                                  brute_counts(pts, opaque, column=column))


@pytest.mark.parametrize("heights", [None, (0.3,)])
@pytest.mark.parametrize("seed", [0, 1])
def test_gaussians_just_inside_and_outside_the_reach_on_every_bearing(heights, seed):
    """Gaussians of one size (every reach the class's largest: the tightest cells) centred just
    inside and just outside the reach of each point on 64 bearings, the diagonals included,
    where the query's runs end at the ball of the reach instead of the block of cells around
    the point: every hit found, none added (brute force)."""
    rng = np.random.default_rng(seed)
    pts = np.c_[rng.uniform(0.5, 2.5, (16, 2)), np.full(16, 0.3)].astype(np.float32)
    radius = 0.03
    reach = ROBOT + 3.0 * radius
    bearings = np.linspace(0.0, 2 * np.pi, 64, endpoint=False) + rng.uniform(0, 0.1)
    means = []
    for p in pts:
        for f in (0.995, 1.005):
            means.append(np.c_[p[0] + f * reach * np.cos(bearings), p[1] + f * reach * np.sin(bearings), np.full(64, 0.3)])
    means = np.concatenate(means)
    g = rg.Gaussians.create(means, np.full(len(means), radius), np.zeros((len(means), 3)), np.full(len(means), 0.5),
                            capacity=4096)
    idx = collision.CollisionIndex.build(g, ROBOT, heights=heights)
    expected = brute_counts(pts, g)
    assert expected.min() >= 64  # each point's own inner ring at least
    np.testing.assert_array_equal(np.asarray(idx.hit_counts(pts)), expected)
