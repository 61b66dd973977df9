"""Planner kernels against brute force, ODEs and their laws."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rtguide_jax as rg
from rtguide_jax.baselines import FREE, OCCUPIED, FrontierMap
from rtguide_jax.plan import collision, graph, primitives, regions, search


# ---------------------------------------------------------------- primitives

def rk4(state, u, t, steps=2000):
    s = np.array(state, np.float64)
    h = t / steps
    f = lambda s: np.array([u[0] * math.cos(s[2]), u[0] * math.sin(s[2]), u[1]])  # noqa: E731
    for _ in range(steps):
        k1 = f(s); k2 = f(s + h / 2 * k1); k3 = f(s + h / 2 * k2); k4 = f(s + h * k3)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


@settings(max_examples=30, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3.1, 3.1), st.floats(0, 0.6), st.floats(-0.9, 0.9), st.floats(0.1, 2.0))
def test_unicycle_matches_ode_and_closed_form(x, y, th, v, w, t):
    got = np.asarray(primitives.integrate(jnp.array([x, y, th]), jnp.array([v, w]), t))
    np.testing.assert_allclose(got, rk4((x, y, th), (v, w), t, steps=400), atol=2e-4)
    if abs(w) > 1e-2:
        closed = [x + v / w * (math.sin(th + w * t) - math.sin(th)), y - v / w * (math.cos(th + w * t) - math.cos(th)), th + w * t]
        np.testing.assert_allclose(got, closed, atol=2e-4)


@settings(max_examples=30, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3.1, 3.1), st.floats(0, 0.6), st.floats(-0.9, 0.9),
       st.floats(0.1, 1.5), st.floats(0.1, 1.5))
def test_unicycle_laws(x, y, th, v, w, t1, t2):
    s = jnp.array([x, y, th])
    np.testing.assert_allclose(primitives.integrate(s, jnp.zeros(2), t1), s, atol=1e-6)  # zero control stays
    straight = np.asarray(primitives.integrate(s, jnp.array([v, 0.0]), t1))
    assert np.linalg.norm(straight[:2] - [x, y]) == pytest.approx(v * t1, abs=1e-4)  # length v dt
    u = jnp.array([v, w])
    two = primitives.integrate(primitives.integrate(s, u, t1), u, t2)  # composition
    np.testing.assert_allclose(two, primitives.integrate(s, u, t1 + t2), atol=2e-4)


def test_control_set_is_the_papers_grid():
    c = primitives.control_set()
    assert c.shape == (15, 2)
    np.testing.assert_allclose(sorted(set(np.round(c[:, 0], 6))), [0.0, 0.3, 0.6])
    np.testing.assert_allclose(sorted(set(np.round(c[:, 1], 6))), [-0.9, -0.45, 0.0, 0.45, 0.9])


# ----------------------------------------------------------------- collision

def random_map(seed, n):
    rng = np.random.default_rng(seed)
    means = rng.uniform([0, 0, 0], [4, 4, 2], (n, 3))
    means[: n // 5, 2] = rng.uniform(0, 0.1, n // 5)  # some on the ground plane
    return rg.Gaussians.create(means, rng.uniform(0.005, 0.15, n), np.zeros((n, 3)), np.full(n, 0.5))


def brute_counts(points, g, robot_radius, scale, band):
    m = np.asarray(g.means)
    r = np.asarray(g.radii)
    keep = (np.asarray(g.active) > 0.5) & (m[:, 2] > band)
    d = np.linalg.norm(points[:, None, :] - m[None], axis=-1)
    return np.sum((d < robot_radius + scale * r) & keep, axis=1)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([1, 50, 400]), rr=st.floats(0.05, 0.4), tol=st.integers(0, 3))
def test_dense_and_culled_collision_equal_brute_force(seed, n, rr, tol):
    g = random_map(seed, n)
    rng = np.random.default_rng(seed + 1)
    pts = rng.uniform([-0.5, -0.5, 0], [4.5, 4.5, 2.0], (64, 3)).astype(np.float32)
    expected = brute_counts(pts, g, rr, 3.0, 0.1) > tol
    dense = np.asarray(collision.check(pts, g, rr, 3.0, tolerance=tol))
    idx = collision.CollisionIndex.build(g, rr, 3.0, tolerance=tol)
    culled = np.asarray(idx.check(pts))
    # Points exactly on a boundary may differ by float rounding; there are none at random.
    np.testing.assert_array_equal(dense, expected)
    np.testing.assert_array_equal(culled, dense)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([1, 50, 400]), rr=st.floats(0.05, 0.4), tol=st.integers(0, 3),
       heights=st.sampled_from([(0.3,), (0.2, 0.6), (0.05, 0.3, 1.2)]))
def test_slab_index_equals_brute_force_at_its_heights(seed, n, rr, tol, heights):
    g = random_map(seed, n)
    rng = np.random.default_rng(seed + 2)
    pts = rng.uniform([-0.5, -0.5, 0], [4.5, 4.5, 0], (96, 3)).astype(np.float32)
    pts[:, 2] = rng.choice(np.asarray(heights, np.float32), len(pts))
    idx = collision.CollisionIndex.build(g, rr, 3.0, tolerance=tol, heights=heights)
    expected = brute_counts(pts, g, rr, 3.0, 0.1)
    np.testing.assert_array_equal(np.asarray(idx.hit_counts(pts)), expected)
    np.testing.assert_array_equal(np.asarray(idx.check(pts)), expected > tol)


def brute_column_counts(points, g, robot_radius, scale, band, column):
    """Hits on the vertical segments from each point up by ``column``: the textbook distance to a
    segment a + t (b - a), t = clip(projection, 0, 1), in float64."""
    m = np.asarray(g.means, np.float64)
    r = np.asarray(g.radii, np.float64)
    keep = (np.asarray(g.active) > 0.5) & (m[:, 2] > band)
    a = np.asarray(points, np.float64)
    d = np.array([0.0, 0.0, column])
    t = np.clip(((m[None] - a[:, None]) @ d) / (d @ d), 0.0, 1.0)  # (M, N)
    nearest = a[:, None] + t[..., None] * d
    dist = np.linalg.norm(m[None] - nearest, axis=-1)
    return np.sum((dist < robot_radius + scale * r) & keep, axis=1)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([1, 50, 400]), rr=st.floats(0.05, 0.4), tol=st.integers(0, 3),
       heights=st.sampled_from([(0.3,), (0.2, 0.6)]), column=st.floats(0.05, 1.0))
def test_column_check_equals_the_distance_to_a_segment(seed, n, rr, tol, heights, column):
    g = random_map(seed, n)
    rng = np.random.default_rng(seed + 3)
    pts = rng.uniform([-0.5, -0.5, 0], [4.5, 4.5, 0], (96, 3)).astype(np.float32)
    pts[:, 2] = rng.choice(np.asarray(heights, np.float32), len(pts))
    expected = brute_column_counts(pts, g, rr, 3.0, 0.1, column)
    np.testing.assert_array_equal(np.asarray(collision.hit_counts(pts, g, rr, 3.0, column=column)), expected)
    idx = collision.CollisionIndex.build(g, rr, 3.0, tolerance=tol, heights=heights, column=column)
    np.testing.assert_array_equal(np.asarray(idx.hit_counts(pts)), expected)
    np.testing.assert_array_equal(np.asarray(idx.check(pts)), expected > tol)
    # A column holds every ball along it: nothing a check at its foot, middle or top finds is missed.
    for f in (0.0, 0.5, 1.0):
        at = pts + np.float32([0.0, 0.0, f * column])
        assert np.all(brute_counts(at, g, rr, 3.0, 0.1) <= expected)


def test_column_needs_a_slab_and_a_sane_height():
    g = random_map(0, 50)
    with pytest.raises(ValueError, match="slab"):
        collision.CollisionIndex.build(g, 0.2, column=0.5)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="column"):
            collision.CollisionIndex.build(g, 0.2, heights=(0.3,), column=bad)
    idx = collision.CollisionIndex.build(g, 0.2, heights=(0.3,), column=0.7)
    with pytest.raises(ValueError, match="heights"):  # points stand for columns' feet, at 0.3
        idx.check(np.array([[1.0, 1.0, 0.7]], np.float32))


@pytest.mark.parametrize("heights, column", [(None, 0.0), ((0.3,), 0.0), ((0.3,), 0.7)])
def test_a_query_of_many_chunks_equals_brute_force(heights, column):
    """Candidates fill several of the query loop's chunks (and end inside one): the counts are
    still exact, for the 3-D grid, the slab and the column."""
    rng = np.random.default_rng(7)
    n = 3000
    means = rng.uniform([0, 0, 0.1], [1.5, 1.5, 1.3], (n, 3))
    g = rg.Gaussians.create(means, rng.uniform(0.005, 0.03, n), np.zeros((n, 3)), np.full(n, 0.5))
    idx = collision.CollisionIndex.build(g, 0.2, heights=heights, column=column)
    pts = rng.uniform([0, 0, 0.3], [1.5, 1.5, 0.3], (301, 3)).astype(np.float32)
    counts, total = collision.query(jnp.asarray(pts), *idx.query_arrays(), planar=idx.planar, column=idx.column)
    assert int(total) > 3 * collision.QUERY_CHUNK and int(total) % collision.QUERY_CHUNK
    expected = brute_column_counts(pts, g, 0.2, 3.0, 0.1, column) if column else brute_counts(pts, g, 0.2, 3.0, 0.1)
    np.testing.assert_array_equal(np.asarray(counts), expected)
    np.testing.assert_array_equal(np.asarray(idx.hit_counts(pts)), expected)


def test_queries_of_any_batch_size_share_one_compiled_shape():
    """The explorer queries 1 to ~2000 points at a time: each size padded to the same rows, with
    the same answers; two maps of one capacity and different extent and size index alike."""
    def map_of(seed, n, extent):
        rng = np.random.default_rng(seed)
        means = rng.uniform([0, 0, 0], [extent, extent, 2], (n, 3))
        return rg.Gaussians.create(means, rng.uniform(0.005, 0.15, n), np.zeros((n, 3)), np.full(n, 0.5),
                                   capacity=512)

    g = map_of(3, 400, 4.0)
    idx = collision.CollisionIndex.build(g, 0.2, heights=(0.3,), column=0.7)
    rng = np.random.default_rng(5)
    before = collision.query._cache_size()
    for m in (1, 64, 511, 1920, collision.QUERY_MIN_POINTS):
        pts = rng.uniform([-0.5, -0.5, 0.3], [4.5, 4.5, 0.3], (m, 3)).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(idx.hit_counts(pts)), brute_column_counts(pts, g, 0.2, 3.0, 0.1, 0.7))
    assert collision.query._cache_size() - before <= 1
    small = map_of(4, 150, 2.0)  # the same capacity, fewer Gaussians in a smaller box
    other = collision.CollisionIndex.build(small, 0.2, heights=(0.3,), column=0.7)
    assert g.capacity == small.capacity
    assert [a.shape for a in idx.query_arrays()] == [a.shape for a in other.query_arrays()]
    pts = rng.uniform([-0.5, -0.5, 0.3], [2.5, 2.5, 0.3], (700, 3)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(other.hit_counts(pts)), brute_column_counts(pts, small, 0.2, 3.0, 0.1, 0.7))
    assert collision.query._cache_size() - before <= 1
    wide = rng.uniform([0, 0, 0.3], [1, 1, 0.3], (collision.QUERY_MIN_POINTS + 1, 3)).astype(np.float32)
    assert idx.hit_counts(wide).shape == (len(wide),)
    assert collision.query._cache_size() - before <= 2


def test_slab_index_refuses_points_off_its_heights():
    g = random_map(0, 50)
    idx = collision.CollisionIndex.build(g, 0.2, heights=(0.3, 0.5))
    idx.check(np.array([[1.0, 1.0, 0.4]], np.float32))  # between the heights: answered
    with pytest.raises(ValueError, match="heights"):
        idx.check(np.array([[1.0, 1.0, 0.3], [1.0, 1.0, 0.9]], np.float32))
    with pytest.raises(ValueError, match="heights"):
        collision.CollisionIndex.build(g, 0.2, heights=())


def test_collision_symmetry_and_monotonicity():
    g = random_map(3, 200)
    pts = np.random.default_rng(0).uniform([0, 0, 0.2], [4, 4, 1.5], (100, 3)).astype(np.float32)
    small = np.asarray(collision.hit_counts(pts, g, 0.1))
    large = np.asarray(collision.hit_counts(pts, g, 0.3))
    assert np.all(large >= small) and large.sum() > small.sum()
    # Symmetry: a point hits Gaussian k exactly when Gaussian k's centre is within reach of it.
    one = rg.Gaussians.create(pts[:1], np.array([0.05]), np.zeros((1, 3)), np.array([0.5]))
    back = np.asarray(collision.check(np.asarray(g.means), one, 0.1)) & (np.asarray(g.means)[:, 2] > 0.1)
    d = np.linalg.norm(np.asarray(g.means) - pts[0], axis=1)
    assert np.array_equal(back, (d < 0.1 + 3 * 0.05) & (np.asarray(g.means)[:, 2] > 0.1))


# ------------------------------------------------------------------ A* search

def box_world():
    """Two walls of Gaussians with a gap, between start and goal."""
    ys = np.arange(-2.0, 2.0, 0.05)
    wall = np.stack([np.full_like(ys, 1.5), ys, np.full_like(ys, 0.3)], 1)
    wall = wall[np.abs(wall[:, 1] - 0.9) > 0.45]  # gap around y = 0.9
    return rg.Gaussians.create(wall, np.full(len(wall), 0.02), np.zeros((len(wall), 3)), np.full(len(wall), 0.5))


def grid_of(g, lo, hi):
    """A floor grid whose occupied cells hold the means of ``g``, every other cell free."""
    fm = FrontierMap((np.asarray(lo, float), np.asarray(hi, float)))
    fm.grid[:] = FREE
    ij = fm.cell(np.asarray(g.means)[:, :2])
    fm.grid[ij[:, 0], ij[:, 1]] = OCCUPIED
    return fm


def travel_field(g, goal, radius, lo=(-1.0, -5.0), hi=(5.0, 5.0)):
    """The A*'s ``travel`` lower bound from a grid of ``g``: Dijkstra from the goal over the cells
    farther than ``radius`` (at most the planner's margin) from every mean."""
    fm = grid_of(g, lo, hi)
    field = fm.distances(goal, radius=radius)
    return lambda xy: fm.lookup(field, xy)


@pytest.mark.parametrize("travel", [False, True])
def test_astar_returns_the_exhaustive_optimum(travel):
    """With the straight heuristic and with a floor grid's travel distance (admissible: the grid's
    clearance is below the planner's margin), the exhaustive optimum."""
    cfg = search.PlannerConfig(resolution=None, goal_radius=0.45, n_traj=1, max_expansions=10**6, time_limit=math.inf)
    g = box_world()
    idx = collision.CollisionIndex.build(g, cfg.robot_radius)
    start, goal = np.array([0.5, 0.0, 0.3]), np.array([1.45, 0.85])
    field = travel_field(g, goal, cfg.robot_radius - 0.05) if travel else None
    status, found, *_ = search.astar(start, goal, idx.check, cfg, travel=field)
    assert status == "ok"
    controls = primitives.control_set()
    costs = np.asarray(primitives.control_cost(controls, 1.0, cfg.time_weight))
    best = np.inf
    # Exhaustive search over every control sequence of up to 3 primitives: all children of a
    # state are expanded and collision-checked in one call, and a colliding child ends its branch.
    frontier = [(jnp.asarray(start, jnp.float32), 0.0)]
    for depth in (1, 2, 3):
        nxt = []
        for s, cost in frontier:
            ends, samples = primitives.expand(s, controls, 1.0, cfg.samples_per_primitive)
            hit = np.asarray(idx.check(search.sample_points(np.asarray(samples), cfg.check_heights)))
            hit = hit.reshape(len(controls), -1).any(axis=1)
            for c in np.flatnonzero(~hit):
                end, total = ends[c], cost + costs[c]
                if np.linalg.norm(np.asarray(end)[:2] - goal) <= cfg.goal_radius:
                    best = min(best, total)
                nxt.append((end, total))
        frontier = nxt
    assert np.isfinite(best)
    assert found[0].cost == pytest.approx(best, abs=1e-5)


def door_world():
    """A wall across x = 1.5 with a 1.2 m doorway at y 1.6-2.8, 3.2 m to the side of the line
    from the start to the goal."""
    ys = np.arange(-4.0, 4.0, 0.05)
    wall = np.stack([np.full_like(ys, 1.5), ys, np.full_like(ys, 0.3)], 1)
    wall = wall[np.abs(wall[:, 1] - 2.2) > 0.6]
    return rg.Gaussians.create(wall, np.full(len(wall), 0.02), np.zeros((len(wall), 3)), np.full(len(wall), 0.5))


def test_the_travel_heuristic_leads_through_a_doorway_with_the_same_optimum():
    """Behind a wall whose doorway lies off the straight line: the travel heuristic reaches the
    same trajectory cost with a third of the straight heuristic's expansions or fewer, and cut
    short, its best partial trajectory ends nearer the goal by travel (towards the doorway, not
    against the wall the straight line meets)."""
    g = door_world()
    cfg = search.PlannerConfig(robot_radius=0.2, resolution=(0.2, 2 * math.pi / 16), max_expansions=20000,
                               time_limit=math.inf)
    idx = collision.CollisionIndex.build(g, cfg.robot_radius)
    start, goal = np.array([0.3, -1.0, 0.0]), np.array([3.0, -1.0])
    travel = travel_field(g, goal, cfg.robot_radius)
    straight, led = (search.plan(start, goal, idx.check, None, cfg, travel=t) for t in (None, travel))
    assert straight.status == led.status == "ok"
    assert led.chosen.cost == pytest.approx(straight.chosen.cost, rel=1e-6)
    assert led.expansions * 3 <= straight.expansions
    short = dataclasses.replace(cfg, max_expansions=300)
    ends = [search.astar(start, goal, idx.check, short, travel=t)[2].states[-1] for t in (None, travel)]
    assert travel(np.array([ends[1][:2]]))[0] + 1.0 < travel(np.array([ends[0][:2]]))[0]


def test_chosen_trajectory_never_collides_and_maximises_utility():
    g = box_world()
    cfg = search.PlannerConfig(goal_radius=0.4, time_limit=math.inf)
    idx = collision.CollisionIndex.build(g, cfg.robot_radius)
    util = lambda states: np.asarray(states)[:, 1]  # noqa: E731 - prefer trajectories to the left
    res = search.plan(np.array([0.3, 0.0, 0.0]), np.array([2.6, 0.9]), idx.check, util, cfg)
    assert res.status == "ok" and res.chosen is not None and len(res.candidates) == cfg.n_traj
    assert res.utilities[np.argmax(res.utilities)] == pytest.approx(np.asarray(res.chosen.states)[:, 1].sum())
    for traj in res.candidates:
        s = jnp.asarray(traj.states[0], jnp.float32)
        for u in traj.controls:
            _, samples = primitives.expand(s, u[None], cfg.dt, 32)  # finer than the planner's samples
            dense = collision.check(search.sample_points(np.asarray(samples), cfg.check_heights), g, cfg.robot_radius)
            assert not bool(np.any(np.asarray(dense)))
            s = primitives.integrate(s, jnp.asarray(u), cfg.dt)


def test_no_path_and_start_in_collision_are_statuses():
    ys = np.arange(-6, 6, 0.05)
    wall = np.stack([np.full_like(ys, 1.0), ys, np.full_like(ys, 0.3)], 1)
    g = rg.Gaussians.create(wall, np.full(len(wall), 0.02), np.zeros((len(wall), 3)), np.full(len(wall), 0.5))
    idx = collision.CollisionIndex.build(g, 0.25)
    cfg = search.PlannerConfig(max_expansions=300, time_limit=math.inf)
    res = search.plan(np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.0]), idx.check, None, cfg)
    assert res.status in ("no_path", "timeout")
    assert res.chosen is None or np.linalg.norm(res.chosen.states[-1][:2] - [2.0, 0.0]) > cfg.goal_radius
    res = search.plan(np.array([1.0, 0.0, 0.0]), np.array([2.0, 0.0]), idx.check, None, cfg)
    assert res.status == "start_in_collision" and res.chosen is None



def test_an_overhang_blocks_only_a_planner_that_checks_its_height():
    """A table top 0.72-0.78 m above the floor with nothing under it (a contact the mesh
    apartment's tables can cause): the default check height (0.3 m) drives
    under it, check heights up to the robot's body (the mesh scene counts 0.1-1.2 m) or a column
    from 0.3 to 1.0 m go around."""
    xs, ys = np.meshgrid(np.arange(1.0, 2.0, 0.04), np.arange(-0.5, 0.5, 0.04))
    top = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.75)], 1)
    g = rg.Gaussians.create(top, np.full(len(top), 0.02), np.zeros((len(top), 3)), np.full(len(top), 0.9))
    start, goal = np.array([0.0, 0.0, 0.0]), np.array([3.0, 0.0])
    for heights, column, under in (((0.3,), 0.0, True), ((0.3, 0.7, 1.0), 0.0, False), ((0.3,), 0.7, False)):
        cfg = search.PlannerConfig(check_heights=heights, check_column=column, time_limit=math.inf, max_expansions=20000)
        idx = collision.CollisionIndex.build(g, cfg.robot_radius, heights=heights, column=column)
        res = search.plan(start, goal, idx.check, None, cfg)
        assert res.status == "ok" and res.chosen is not None
        xy = np.asarray(res.chosen.states)[:, :2]
        inside = (xy[:, 0] > 1.0 - cfg.robot_radius) & (xy[:, 0] < 2.0 + cfg.robot_radius) & \
                 (np.abs(xy[:, 1]) < 0.5 + cfg.robot_radius)
        assert bool(inside.any()) == under, heights

# ------------------------------------------------------------ graph, regions

def goal_by_dense_walk(path, robot, horizon, n=4000):
    """The last of many points sampled along the polyline that lies within ``horizon``."""
    pts = np.asarray(path, np.float64)
    best = None
    for a, b in zip(pts[:-1], pts[1:]):
        t = np.linspace(0, 1, n)[:, None]
        s = a + t * (b - a)
        inside = np.flatnonzero(np.linalg.norm(s - robot, axis=1) <= horizon)
        if len(inside):
            best = s[inside.max()]
    return best


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 7), st.floats(0.5, 6.0))
def test_goal_on_path_is_the_furthest_point_along_the_path_within_the_horizon(seed, n, horizon):
    rng = np.random.default_rng(seed)
    robot = rng.uniform(-1, 1, 2)
    path = np.vstack([robot, rng.uniform(-8, 8, (n - 1, 2))])  # the guidance path starts at the robot
    got = search.goal_on_path(path, robot, horizon)
    want = goal_by_dense_walk(path, robot, horizon)
    assert np.linalg.norm(got - robot) <= horizon + 1e-9
    # The dense walk's last point lies within one sample's step before the exact crossing.
    step = max(np.linalg.norm(b - a) for a, b in zip(path[:-1], path[1:])) / 4000
    assert np.linalg.norm(got - want) <= step + 1e-9


def test_goal_on_path_leaves_the_robot_when_the_next_vertex_is_beyond_the_horizon():
    robot = np.array([1.0, 2.0])
    got = search.goal_on_path([robot, (9.0, 8.0)], robot, 5.0)  # a straight 10 m link
    np.testing.assert_allclose(got, robot + 5.0 * np.array([0.8, 0.6]), atol=1e-9)
    # A path wholly outside the disc: the horizon's point towards its first vertex.
    np.testing.assert_allclose(search.goal_on_path([(10.0, 0.0), (20.0, 0.0)], (0.0, 0.0), 5.0), [5.0, 0.0])
    # Within the horizon everywhere: the path's end.
    np.testing.assert_allclose(search.goal_on_path([(0.0, 0.0), (1.0, 1.0), (2.0, 0.0)], (0.0, 0.0), 5.0), [2.0, 0.0])
    with pytest.raises(ValueError, match="at least one point"):
        search.goal_on_path(np.zeros((0, 2)), (0.0, 0.0), 5.0)


def test_dijkstra_equals_floyd_warshall():
    rng = np.random.default_rng(0)
    n = 30
    w = np.full((n, n), np.inf)
    edges = {}
    for _ in range(80):
        a, b = rng.integers(n, size=2)
        if a != b:
            c = float(rng.uniform(0.1, 3.0))
            w[a, b] = w[b, a] = min(w[a, b], c)
    for a in range(n):
        for b in range(n):
            if np.isfinite(w[a, b]):
                edges.setdefault(a, []).append((b, w[a, b]))
    fw = w.copy()
    np.fill_diagonal(fw, 0)
    for k in range(n):
        fw = np.minimum(fw, fw[:, k:k + 1] + fw[k:k + 1, :])
    dist, prev = graph.dijkstra(n, edges, 0)
    np.testing.assert_allclose(dist, fw[0])
    for t in range(n):
        if np.isfinite(dist[t]):
            p = graph.path_to(prev, t)
            assert p[0] == 0 and p[-1] == t
            assert sum(w[a, b] for a, b in zip(p, p[1:])) == pytest.approx(dist[t])


def test_cost_benefit_picks_its_definition():
    omega = np.array([1.0, 3.0, 2.0, 5.0])
    dist = np.array([0.5, 2.0, 0.1, np.inf])
    s = graph.cost_benefit(omega, dist, scale=1.0)
    np.testing.assert_allclose(s, [np.exp(-0.5), 3 * np.exp(-2.0), 2 * np.exp(-0.1), 0.0])
    assert int(np.argmax(s)) == 2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_views_taken_equal_a_loop_over_the_poses(seed):
    """A viewpoint is taken when one pose lies within the radius and its heading within the yaw
    tolerance, the wrap at +-pi included."""
    rng = np.random.default_rng(seed)
    vps = np.c_[rng.uniform(0, 3, (200, 2)), rng.uniform(-4, 4, 200)]
    poses = np.c_[rng.uniform(0, 3, (30, 2)), rng.uniform(-4, 4, 30)]
    got = graph.views_taken(vps, poses, radius=0.5, yaw=math.radians(45))
    ref = [any(math.hypot(v[0] - p[0], v[1] - p[1]) <= 0.5
               and abs((v[2] - p[2] + math.pi) % (2 * math.pi) - math.pi) <= math.radians(45) for p in poses) for v in vps]
    np.testing.assert_array_equal(got, ref)
    assert 0 < got.sum() < len(vps)
    # Across the wrap: headings 3.1 and -3.1 are 0.08 rad apart.
    assert graph.views_taken([[0.0, 0.0, 3.1]], [[0.1, 0.0, -3.1]], radius=0.5, yaw=0.1)[0]
    assert not graph.views_taken([[0.0, 0.0, 3.1]], [], radius=0.5, yaw=0.1).any()


def test_guidance_graph_plans_to_the_best_viewpoint():
    gg = graph.GuidanceGraph(spacing=0.5)
    for x in np.arange(0, 3.01, 0.25):
        gg.add_odometry((x, 0.0))
    assert len(gg.odom) == 7  # one every 0.5 m
    vps = np.array([[3.2, 0.5, 0.0], [0.2, 0.4, 0.0]])
    best, path, scores = gg.plan((0.0, 0.0), vps, np.array([1.0, 0.5]), scale=1.0)
    assert scores[1] > scores[0] and best == 1 and np.allclose(path[-1], [0.2, 0.4])


def test_guidance_graph_links_checked_in_one_call_equal_a_loop():
    """Links through a wall are refused; one batched check per call gives the edges a
    per-segment loop (the textbook rule: link to the nearest free of the 3 nearest) gives."""
    rng = np.random.default_rng(1)
    calls = []

    def crosses(a, b):  # a closed wall at x = 1
        t = (1.0 - a[:, 0]) / np.where(b[:, 0] == a[:, 0], np.inf, b[:, 0] - a[:, 0])
        y = a[:, 1] + t * (b[:, 1] - a[:, 1])
        return (t > 0) & (t < 1) & np.isfinite(y)

    def free(a, b):
        calls.append(len(a))
        return ~crosses(a, b)

    gg = graph.GuidanceGraph(spacing=0.4)
    pts = rng.uniform([-1, -1.5], [3, 1.5], (30, 2))
    for p in pts:
        gg.add_odometry(p, free)
    assert all(n <= gg.neighbours for n in calls)
    for i, e in gg.odom_edges.items():
        for j, _ in e:
            assert not crosses(np.asarray([gg.odom[i]]), np.asarray([gg.odom[j]]))[0]
    vps = np.c_[rng.uniform([-1, -1.5], [3, 1.5], (12, 2)), np.zeros(12)]
    calls.clear()
    omegas = rng.uniform(0.5, 2, 12)
    best, path, scores = gg.plan(pts[0], vps, omegas, free)
    assert len(calls) == 1
    odom = np.asarray(gg.odom)
    start = gg.nearest_odometry(pts[0])
    # Reference: per viewpoint, the nearest of its 3 nearest odometry nodes with a free link.
    edges = {k: list(v) for k, v in gg.odom_edges.items()}
    for i, vp in enumerate(vps):
        d = np.linalg.norm(odom - vp[:2], axis=1)
        for j in np.argsort(d)[:3]:
            if not crosses(odom[j][None], vp[None, :2])[0]:
                edges.setdefault(int(j), []).append((len(odom) + i, float(d[j])))
                break
    dist, _ = graph.dijkstra(len(odom) + len(vps), edges, start)
    np.testing.assert_allclose(scores, graph.cost_benefit(omegas, dist[len(odom):], scale=1.0))
    reachable = np.isfinite(dist[len(odom):])
    assert reachable.any() and not reachable.all()  # the wall cuts some viewpoints off
    assert best == int(np.argmax(scores))


def test_region_utilities_equal_numpy():
    rng = np.random.default_rng(0)
    means = rng.uniform([0, 0, 0], [7, 5, 2.6], (500, 3))
    u = rng.exponential(1.0, 500)
    mask = rng.uniform(size=500) > 0.2
    reg = regions.region_utilities(means, jnp.asarray(u, jnp.float32), mask, (np.zeros(3), np.array([7, 5, 2.6])), size=2.5)
    # Even partition: round(7 / 2.5) = 3, round(5 / 2.5) = 2, round(2.6 / 2.5) = 1 equal cells.
    assert reg.dims == (3, 2, 1)
    np.testing.assert_allclose(reg.cell, [7 / 3, 2.5, 2.6])
    idx = np.minimum((means // np.array([7 / 3, 2.5, 2.6])).astype(int), np.array(reg.dims) - 1)
    flat = idx[:, 0] * 2 + idx[:, 1]
    for r in range(6):
        sel = mask & (flat == r)
        assert float(reg.omega[r]) == pytest.approx(u[sel].mean() if sel.any() else 0.0, rel=1e-5)
        assert int(reg.counts[r]) == sel.sum()


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.3, 12.0), min_size=3, max_size=3), st.floats(1.0, 3.0))
def test_region_grid_is_an_even_partition(extent, size):
    """Equal cells per axis, none a sliver: within [0.75, 1.5) x size where the box is >= size."""
    lo = np.array([0.05, -1.0, 0.0])
    hi = lo + np.asarray(extent)
    dims, centres, cell = regions.region_grid(lo, hi, size)
    np.testing.assert_allclose(cell * np.asarray(dims), hi - lo, rtol=1e-9)
    for e, c in zip(extent, cell):
        if e >= size:
            assert 0.75 * size - 1e-9 <= c < 1.5 * size + 1e-9
        else:
            assert c == pytest.approx(e)  # one cell
    # Every point of the box lies in the cell whose bounds hold it (brute force over the cells).
    pts = np.random.default_rng(0).uniform(lo, hi, (200, 3))
    idx = np.asarray(regions.region_index(jnp.asarray(pts, jnp.float32), lo, cell, dims))
    c = centres[idx]
    assert np.all(np.abs(pts - c) <= cell / 2 + 1e-4)


@pytest.mark.parametrize("fraction", [1.0, 0.4])
def test_viewpoints_lie_at_the_viewing_distance_and_face_the_centroid(fraction):
    """sample_viewpoints: distances in [fraction R, R] (on the circle R for the paper's 1.0),
    yaw towards the centroid, only the top regions with Gaussians, their Omega attached."""
    intr = rg.Intrinsics.from_fov(160, 120, 90.0)
    centroids = np.array([[1.0, 1.0, 1.0], [4.0, 2.0, 1.0], [2.0, 5.0, 1.0]])
    omegas, counts = np.array([3.0, 2.0, 5.0]), np.array([10, 10, 0])
    vps, om = graph.sample_viewpoints(centroids, omegas, counts, intr, size=2.5, n_per_region=50, top_regions=2,
                                      min_fraction=fraction, rng=np.random.default_rng(1))
    far = graph.viewing_distance(2.5, math.pi / 2, 2 * math.atan(60 / intr.fy))
    assert len(vps) == 100 and set(om) == {3.0, 2.0}  # region 2 holds no Gaussian
    c = np.where((om == 3.0)[:, None], centroids[0, :2], centroids[1, :2])
    d = np.linalg.norm(vps[:, :2] - c, axis=1)
    assert np.all(d >= fraction * far - 1e-9) and np.all(d <= far + 1e-9)
    if fraction < 1:
        assert d.min() < 0.6 * far  # the range is used
    look = np.arctan2(c[:, 1] - vps[:, 1], c[:, 0] - vps[:, 0])
    np.testing.assert_allclose(np.cos(vps[:, 2] - look), 1.0, atol=1e-9)


def test_the_first_segment_test_binds_only_the_start_and_changes_nothing_when_it_passes():
    """``first`` is asked of the primitives from the start only: a test that passes everything
    leaves the plan as it was; one that refuses every moving primitive from the start makes the
    plan begin by turning in place and still reach the goal."""
    cfg = search.PlannerConfig(goal_radius=0.4, max_expansions=4000, time_limit=math.inf)
    free = lambda pts: np.zeros(len(pts), bool)  # noqa: E731 - an empty world
    start, goal = np.array([0.0, 0.0, 0.0]), np.array([1.2, 1.2])
    base = search.plan(start, goal, free, None, cfg)
    same = search.plan(start, goal, free, None, cfg, first=lambda s: np.ones(len(s), bool))
    assert base.status == same.status == "ok"
    np.testing.assert_array_equal(base.chosen.controls, same.chosen.controls)
    assert base.chosen.controls[0][0] > 0  # unconstrained, it sets off at once
    asked = []

    def turn_only(samples):
        asked.append(np.asarray(samples)[:, 0].copy())
        return np.all(np.linalg.norm(np.asarray(samples)[:, :, :2] - start[:2], axis=-1) < 1e-6, axis=1)

    res = search.plan(start, goal, free, None, cfg, first=turn_only)
    assert res.status == "ok" and res.chosen.controls[0][0] == 0.0 and np.any(res.chosen.controls[:, 0] > 0)
    assert np.linalg.norm(res.chosen.states[-1][:2] - goal) <= cfg.goal_radius
    # Asked once, of the start's children: their first samples lie one sample's travel from it.
    assert len(asked) == 1
    assert np.linalg.norm(asked[0][:, :2] - start[:2], axis=1).max() <= cfg.v_max * cfg.dt / cfg.samples_per_primitive + 1e-6


def test_a_segment_after_turning_in_place_meets_the_test_of_what_no_turn_changes():
    """``turned`` is asked of the primitives from the states the start reaches by turning in
    place alone.  A wall of known obstacle just ahead (x > 0.05 refused to any segment leaving
    the start's position): with ``first`` alone the plan turns a little and then drives through it
    (the dither of the closed loop: one step on, that segment is the first and is refused); with
    ``turned`` too, the plan turns until a moving segment clears it, and still reaches the goal."""
    cfg = search.PlannerConfig(goal_radius=0.4, max_expansions=6000, time_limit=math.inf)
    free = lambda pts: np.zeros(len(pts), bool)  # noqa: E731 - an empty world
    start, goal = np.array([0.0, 0.0, 0.0]), np.array([1.5, 0.0])
    asked = []

    def behind(samples):
        samples = np.asarray(samples)
        asked.append(samples[:, 0].copy())
        return np.all(samples[:, :, 0] <= 0.05, axis=1)

    def leaving_start(traj):
        """The controls up to and including the first moving one, and the samples of that one."""
        k = int(np.flatnonzero(traj.controls[:, 0] > 0)[0])
        _, samples = search._children(traj.states[k][None].astype(np.float32), traj.controls[k:k + 1], cfg)
        return k, samples[0]

    old = search.plan(start, goal, free, None, cfg, first=behind)
    assert old.status == "ok"
    k, samples = leaving_start(old.chosen)
    assert k > 0 and not behind(samples).all()  # it turns, then drives through the refused space
    asked.clear()
    res = search.plan(start, goal, free, None, cfg, first=behind, turned=behind)
    assert res.status == "ok" and np.linalg.norm(res.chosen.states[-1][:2] - goal) <= cfg.goal_radius
    k, samples = leaving_start(res.chosen)
    assert np.all(res.chosen.controls[:k, 0] == 0.0) and behind(samples).all()
    assert np.all(np.abs(res.chosen.states[:k + 1, :2] - start[:2]) < 1e-6)
    # Asked only of segments leaving the start's position: their first samples lie within one
    # sample's travel of it.
    reach = cfg.v_max * cfg.dt / cfg.samples_per_primitive + 1e-6
    assert len(asked) > 1 and all(np.linalg.norm(a[:, :2] - start[:2], axis=1).max() <= reach for a in asked)
