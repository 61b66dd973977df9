"""The frontier baseline's grid against brute force: BFS, inflation, paths, clusters, ray casting."""

import math

import numpy as np
import pytest

import rtguide_jax as rg
from rtguide_jax.baselines import FREE, OCCUPIED, UNKNOWN, FrontierMap
from reference import brute_dijkstra


def random_map(seed, radius):
    fm = FrontierMap((np.zeros(3), np.array([3.0, 2.0, 2.0])), robot_radius=radius)
    rng = np.random.default_rng(seed)
    fm.grid[:] = FREE
    fm.grid[rng.uniform(size=fm.grid.shape) < 0.03] = OCCUPIED
    fm.grid[:, 20] = OCCUPIED
    fm.grid[10:18, 20] = FREE  # a door
    fm.grid[45:, :] = UNKNOWN
    return fm


def brute_passable(fm):
    occ = np.argwhere(fm.grid == OCCUPIED)
    out = np.zeros(fm.shape, bool)
    for i, j in np.argwhere(fm.grid == FREE):
        d = np.min(np.hypot(occ[:, 0] - i, occ[:, 1] - j)) * fm.res if len(occ) else np.inf
        out[i, j] = d > fm.robot_radius
    return out


@pytest.mark.parametrize("seed, radius", [(0, 0.0), (1, 0.1), (2, 0.15)])
def test_distances_and_paths_equal_brute_force(seed, radius):
    fm = random_map(seed, radius)
    np.testing.assert_array_equal(fm.passable(), brute_passable(fm))
    start = (0.52, 0.33)
    dist = fm.distances(start)
    ref = brute_dijkstra(fm.passable(), tuple(fm.cell(start)), fm.res)
    np.testing.assert_allclose(dist, ref)
    assert np.isfinite(dist).sum() > 50
    passable = fm.passable()
    for target in np.argwhere(np.isfinite(dist))[::97]:
        xy = fm.origin + (target + 0.5) * fm.res
        path = fm.path(dist, xy)
        cells = fm.cell(path)
        assert tuple(cells[0]) == tuple(fm.cell(start)) and tuple(cells[-1]) == tuple(target)
        steps = np.diff(cells, axis=0)
        assert np.all(np.abs(steps).max(1) == 1)  # 8-connected steps
        assert fm.res * np.hypot(steps[:, 0], steps[:, 1]).sum() == pytest.approx(dist[tuple(target)])  # shortest
        assert all(passable[tuple(c)] for c in cells[1:])
    far = np.argwhere(~np.isfinite(dist))[0]
    assert len(fm.path(dist, fm.origin + (far + 0.5) * fm.res)) == 0


@pytest.mark.parametrize("seed, radius, box, unknown", [(0, 0.1, ((0.4, 0.2), (1.6, 1.0)), False),
                                                       (1, 0.15, ((1.2, 0.0), (2.5, 2.0)), True),
                                                       (2, 0.0, ((0.9, 0.5), (1.2, 0.7)), True)])
def test_distances_within_a_box_equal_brute_force_over_the_box(seed, radius, box, unknown):
    """distances(within=, radius=): Dijkstra over the passable cells (clearance ``radius`` from
    every occupied cell of the whole grid, inside the box or not) of the box and the source's
    cell (which the second box leaves out), inf beyond."""
    fm = random_map(seed, 0.0)
    start = (1.03, 0.61)
    dist = fm.distances(start, unknown, radius=radius, within=box)
    occ = np.argwhere(fm.grid == OCCUPIED)
    cells = np.indices(fm.shape).reshape(2, -1).T
    near = np.min(np.hypot(cells[:, None, 0] - occ[None, :, 0], cells[:, None, 1] - occ[None, :, 1]), 1) * fm.res
    free = (fm.grid != OCCUPIED) if unknown else (fm.grid == FREE)
    passable = free & (near.reshape(fm.shape) > radius)
    c = fm.cell(start)
    lo, hi = np.minimum(fm.cell(box[0]), c), np.maximum(fm.cell(box[1]), c)
    i, j = np.indices(fm.shape)
    inside = (i >= lo[0]) & (i <= hi[0]) & (j >= lo[1]) & (j <= hi[1])
    ref = brute_dijkstra(passable & inside, tuple(c), fm.res)
    np.testing.assert_allclose(dist, ref)
    assert np.isfinite(dist).sum() > 20 and not np.isfinite(dist[~inside]).any()
    xy = np.array([start, (0.0, 0.0), (50.0, 1.0)])
    np.testing.assert_allclose(fm.lookup(dist, xy), [0.0, dist[0, 0], np.inf])


def test_clusters_follow_their_definition():
    fm = FrontierMap((np.zeros(3), np.array([2.0, 2.0, 2.0])), min_cluster=3)
    fm.grid[:] = FREE
    fm.grid[:, 30:] = UNKNOWN  # a long frontier along column 29
    fm.grid[5, 5] = UNKNOWN  # a one-cell hole: 4 frontier cells, kept (>= 3)
    fm.grid[20:23, 29] = OCCUPIED  # splits the long frontier in two
    c = fm.clusters((0.1, 0.1))
    sizes = sorted(x["size"] for x in c)
    assert sizes == sorted([4, 20, len(range(23, fm.shape[0]))])
    assert [x["distance"] for x in c] == sorted(x["distance"] for x in c)  # nearest first
    hole = c[0]
    # Start cell (2, 2); the nearest frontier cell around the hole at (5, 5) is (4, 5) (or (5, 4)):
    # two diagonal steps and one straight.
    assert hole["size"] == 4 and hole["distance"] == pytest.approx(fm.res * (1 + 2 * math.sqrt(2)), abs=1e-9)
    fm.min_cluster = 5
    assert sorted(x["size"] for x in fm.clusters((0.1, 0.1))) == sizes[1:]


def test_a_wide_cluster_is_cut_into_lattice_pieces_and_a_narrow_one_kept_whole():
    """A disc of known floor (radius 2 m) in unknown space: its frontier is one ring cluster, whose
    mean is the disc's centre.  With ``piece`` the ring falls into one cluster per lattice square
    it crosses (sizes equal to a per-square count of the ring's cells), each centroid in its own
    square; a 1 m frontier across a lattice line stays one cluster."""
    fm = FrontierMap((np.zeros(3), np.array([8.0, 8.0, 2.0])), min_cluster=3)
    centres = fm.origin + (np.stack(np.meshgrid(np.arange(fm.shape[0]), np.arange(fm.shape[1]), indexing="ij"), -1)
                           + 0.5) * fm.res
    fm.grid[np.linalg.norm(centres - [4.1, 3.9], axis=-1) < 2.0] = FREE
    ring = fm.frontier_mask()
    (whole,) = fm.clusters((4.1, 3.9))
    assert whole["size"] == ring.sum()
    pieces = fm.clusters((4.1, 3.9), piece=1.5)
    squares = {}
    for i, j in np.argwhere(ring):
        key = tuple(np.floor((fm.origin + (np.array([i, j]) + 0.5) * fm.res) / 1.5).astype(int))
        squares[key] = squares.get(key, 0) + 1
    assert sorted(c["size"] for c in pieces) == sorted(n for n in squares.values() if n >= 3)
    assert len(pieces) >= 8
    keys = [tuple(np.floor(np.asarray(c["centroid"]) / 1.5).astype(int)) for c in pieces]
    assert len(set(keys)) == len(pieces) and set(keys) <= set(squares)
    assert [c["distance"] for c in pieces] == sorted(c["distance"] for c in pieces)
    small = FrontierMap((np.zeros(3), np.array([4.0, 4.0, 2.0])), min_cluster=3)
    small.grid[:, :40] = FREE  # y < 2 m known free, unknown beyond: the frontier along column 39
    small.grid[:20] = OCCUPIED
    small.grid[40:] = OCCUPIED  # x in [1, 2) m: 1 m of frontier, across the lattice line x = 1.5 m
    (one,) = small.clusters((1.5, 1.0), piece=1.5)
    assert one["size"] == 20 and one == small.clusters((1.5, 1.0))[0]


def test_integrate_marks_free_space_and_the_wall():
    fm = FrontierMap((np.array([-1.0, -1.0, 0]), np.array([4.0, 2.0, 2.0])), ray_stride=2)
    intr = rg.Intrinsics.from_fov(32, 24, 90.0)
    pose = rg.camera_pose(0.0, 0.5, 0.0, 0.5)  # looking along +x
    depth = np.full((24, 32), 2.0, np.float32)  # a wall 2 m ahead
    fm.integrate(depth, pose, intr)
    occ = fm.origin + (np.argwhere(fm.grid == OCCUPIED) + 0.5) * fm.res
    assert len(occ) >= 8 and np.all(np.abs(occ[:, 0] - 2.0) <= fm.res)  # ray ends: on the wall only
    assert np.all(np.abs(occ[:, 1] - 0.5) <= 2.0 + fm.res)  # within the 90 degree footprint
    # Pixels of the stride-2 ray grid: every point of their rays lies within one cell of a free
    # cell (the ray is rasterised between cell centres).
    for jj in (11, 17, 21):  # rays that end inside the grid
        ray = np.array([(jj + 0.5 - intr.cx) / intr.fx * 2.0, (13 + 0.5 - intr.cy) / intr.fy * 2.0, 2.0])
        end = np.asarray(pose.R) @ ray + np.asarray(pose.t)
        for f in np.linspace(0.05, 0.85, 12):
            i, j = fm.cell(np.asarray(pose.t)[:2] + f * (end[:2] - np.asarray(pose.t)[:2]))
            assert np.any(fm.grid[i - 1 : i + 2, j - 1 : j + 2] == FREE)
    assert fm.grid[tuple(fm.cell((3.0, 0.5)))] == UNKNOWN  # behind the wall
    # The footprint of a 90 degree camera: cells far off to the side stay unknown.
    assert fm.grid[fm.cell((0.5, 1.9))[0], fm.cell((0.5, 1.9))[1]] == UNKNOWN
    # The fan of free rays is connected through the camera's cell: most of it is reachable.
    assert np.isfinite(fm.distances((0.0, 0.5))[fm.grid == FREE]).mean() > 0.5


@pytest.mark.parametrize("growing", [False, True])
def test_known_free_and_marked_discs_equal_their_definitions(growing):
    rng = np.random.default_rng(3)
    fm = FrontierMap(None if growing else (np.array([-2.0, -2.0, 0]), np.array([3.0, 3.0, 2.0])))
    if growing:
        fm.ensure(np.array([-2.0, -2.0]), np.array([3.0, 3.0]))
    fm.grid[:] = rng.choice([UNKNOWN, FREE, OCCUPIED], size=fm.grid.shape, p=[0.5, 0.3, 0.2])
    before = fm.grid.copy()
    xy = rng.uniform(-3.0, 4.0, (400, 2))
    expect = [(np.all((p - fm.origin) // fm.res >= 0) and np.all((p - fm.origin) // fm.res < fm.shape)
               and before[int((p[0] - fm.origin[0]) // fm.res), int((p[1] - fm.origin[1]) // fm.res)] == FREE)
              for p in xy]
    np.testing.assert_array_equal(fm.known_free(xy), expect)
    centre, radius = np.array([0.37, 1.12]), 0.3
    fm.mark_disc(centre, radius)
    ii, jj = np.indices(before.shape)
    inside = np.hypot(fm.origin[0] + (ii + 0.5) * fm.res - centre[0], fm.origin[1] + (jj + 0.5) * fm.res - centre[1]) <= radius
    np.testing.assert_array_equal(fm.grid, np.where(inside & (before != OCCUPIED), FREE, before))


def reference_integrate(fm, depth, pose, intr):
    """FrontierMap.integrate ray by ray: each cast ray rasterised into n cells between the
    camera's cell and its last (n from the longest ray of the frame), marked free unless known
    occupied before the frame (its last cell not, when it holds an obstacle in range), then
    the returns within ``obstacle_range`` occupied."""
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
    rays = []
    for i in range(fm.stride // 2, intr.height, fm.stride):
        for j in range(fm.column_stride // 2, intr.width, fm.column_stride):
            d = float(depth[i, j])
            valid = d > 0
            d = d if valid else fm.max_range
            ray = np.array([(j + 0.5 - intr.cx) / intr.fx, (i + 0.5 - intr.cy) / intr.fy, 1.0])
            end = R @ (ray * d) + t
            obstacle = valid and fm.band[0] < end[2] < fm.band[1] and d <= fm.max_range
            if d > fm.max_range:
                end = R @ (ray * fm.max_range) + t
            rays.append((end, obstacle, obstacle and d <= fm.obstacle_range))
    if fm.growing:
        xy = np.array([r[0][:2] for r in rays] + [t[:2]])
        fm.ensure(xy.min(0) - fm.margin, xy.max(0) + fm.margin)
    start = fm.cell(t[:2])
    stops = [fm.cell(r[0][:2]) for r in rays]
    n = max([int(np.abs(s - start).max()) for s in stops] + [1]) + 1
    before = fm.grid.copy()
    for (end, obstacle, hit), stop in zip(rays, stops):
        for k, f in enumerate(np.linspace(0.0, 1.0, n)):
            if k == n - 1 and obstacle:
                continue
            c = np.round(start + f * (stop - start)).astype(int)
            if before[c[0], c[1]] != OCCUPIED:
                fm.grid[c[0], c[1]] = FREE
    for (end, obstacle, hit), stop in zip(rays, stops):
        if hit:
            fm.grid[stop[0], stop[1]] = OCCUPIED


@pytest.mark.parametrize("growing,obstacle_range", [(False, None), (True, None), (False, 1.2)])
def test_integrate_equals_the_ray_by_ray_reference_over_a_sequence_of_frames(growing, obstacle_range):
    """Depth frames of a procedural room along a short path (walls, furniture, returns beyond
    the range, missing pixels): the grid after each frame equals the ray-by-ray reference's."""
    from rtguide_jax import sim

    scene = sim.make_scene("room0")
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    rng = np.random.default_rng(2)
    bounds = None if growing else (np.array([-1.0, -1.0, 0]), np.array([7.0, 7.0, 2.0]))
    fast, slow = (FrontierMap(bounds, ray_stride=3, max_range=3.0, obstacle_range=obstacle_range) for _ in range(2))
    xy = scene.sample_free(5, rng, 0.25)
    for k, (x, y) in enumerate(xy):
        pose = rg.camera_pose(float(x), float(y), float(rng.uniform(-np.pi, np.pi)), 0.5)
        _, depth = scene.render(intr, pose)
        depth = np.asarray(depth).copy()
        depth[rng.random(depth.shape) < 0.05] = 0.0  # missing returns
        fast.integrate(depth, pose, intr)
        reference_integrate(slow, depth, pose, intr)
        np.testing.assert_array_equal(fast.origin, slow.origin)
        np.testing.assert_array_equal(fast.grid, slow.grid)
        assert (fast.grid == OCCUPIED).sum() > 0 and (fast.grid == FREE).sum() > 0
