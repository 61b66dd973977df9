"""Sharded kernels (rtguide_jax.parallel) equal their single-device twins on 4 fake CPU devices."""

import math

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rtguide_jax as rg
from rtguide_jax import info, parallel
from rtguide_jax.plan import collision, search

MESH_SHAPES = [1, 2, 4]  # devices on the candidate axis; the rest split the Gaussians


def test_four_fake_devices():
    # conftest.py sets XLA_FLAGS before JAX starts: without 4 devices nothing below is sharded.
    assert jax.device_count() == 4, jax.devices()


def random_map(seed, n):
    rng = np.random.default_rng(seed)
    means = rng.uniform([0, 0, 0], [4, 4, 2], (n, 3))
    means[: n // 5, 2] = rng.uniform(0, 0.1, n // 5)  # some on the ground plane (left out)
    return rg.Gaussians.create(means, rng.uniform(0.005, 0.15, n), rng.uniform(0, 1, (n, 3)),
                               rng.uniform(0.2, 0.95, n))


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10**6), n=st.sampled_from([1, 203, 1000]), m=st.sampled_from([1, 37, 64]),
       cand=st.sampled_from(MESH_SHAPES), rr=st.floats(0.05, 0.4))
def test_sharded_collision_equals_single_device(seed, n, m, cand, rr):
    g = random_map(seed, n)
    pts = np.random.default_rng(seed + 1).uniform([-0.5, -0.5, 0], [4.5, 4.5, 2.0], (m, 3)).astype(np.float32)
    mesh = parallel.make_mesh(cand)
    ref = np.asarray(collision.hit_counts(pts, g, rr))
    np.testing.assert_array_equal(np.asarray(parallel.hit_counts(pts, g, rr, mesh=mesh)), ref)
    np.testing.assert_array_equal(np.asarray(parallel.check(pts, g, rr, mesh=mesh, tolerance=1)), ref > 1)
    idx = collision.CollisionIndex.build(g, rr)
    np.testing.assert_array_equal(np.asarray(parallel.index_hit_counts(idx, pts, mesh=mesh)), ref)
    np.testing.assert_array_equal(np.asarray(parallel.index_check(idx, pts, mesh=mesh)), ref > 0)
    flat = pts.copy()
    flat[:, 2] = 0.3
    slab = collision.CollisionIndex.build(g, rr, heights=(0.3,))
    np.testing.assert_array_equal(np.asarray(parallel.index_hit_counts(slab, flat, mesh=mesh)),
                                  np.asarray(collision.hit_counts(flat, g, rr)))


def test_sharded_planner_takes_the_same_path():
    ys = np.arange(-2.0, 2.0, 0.05)
    wall = np.stack([np.full_like(ys, 1.5), ys, np.full_like(ys, 0.3)], 1)
    wall = wall[np.abs(wall[:, 1] - 0.9) > 0.45]
    g = rg.Gaussians.create(wall, np.full(len(wall), 0.02), np.zeros((len(wall), 3)), np.full(len(wall), 0.5))
    cfg = search.PlannerConfig(goal_radius=0.4, time_limit=math.inf, max_expansions=400)
    idx = collision.CollisionIndex.build(g, cfg.robot_radius)
    mesh = parallel.make_mesh(4)
    start, goal = np.array([0.3, 0.0, 0.0]), np.array([2.6, 0.9])
    a = search.plan(start, goal, idx.check, None, cfg)
    b = search.plan(start, goal, lambda p: parallel.index_check(idx, p, mesh=mesh), None, cfg)
    assert a.status == b.status == "ok" and a.expansions == b.expansions
    np.testing.assert_array_equal(a.chosen.controls, b.chosen.controls)


def poses_around(k, seed=0):
    rng = np.random.default_rng(seed)
    ps = [rg.look_at(np.array([rng.uniform(-1, 5), rng.uniform(-1, 5), 0.5]), np.array([2.0, 2.0, 0.8]))
          for _ in range(k)]
    return rg.Pose(np.stack([p.R for p in ps]), np.stack([p.t for p in ps]))


@pytest.mark.parametrize("cand", MESH_SHAPES)
@pytest.mark.parametrize("mode", ["count", "sum"])
def test_sharded_view_utility_equals_single_device(cand, mode):
    g = random_map(5, 777)
    u = np.random.default_rng(6).exponential(1.0, g.capacity).astype(np.float32)
    intr = rg.Intrinsics.from_fov(64, 48, 90.0)
    poses = poses_around(11)
    ref = np.asarray(info.view_utility(g, u, intr, poses, mode=mode))
    got = np.asarray(parallel.view_utility(g, u, intr, poses, mesh=parallel.make_mesh(cand), mode=mode))
    assert np.any(ref != 0)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)


def test_sharded_information_scores_equal_single_device():
    g = random_map(7, 300)
    u = np.random.default_rng(8).exponential(0.01, g.capacity).astype(np.float32)
    intr = rg.Intrinsics.from_fov(32, 24, 90.0)
    poses = poses_around(5, seed=3)
    mesh = parallel.make_mesh(2)
    one = [rg.Pose(poses.R[i], poses.t[i]) for i in range(5)]
    var = info.variance_from_uncertainty(g, u)
    trace = np.array([float(info.exact_trace(g, var, intr, p)) for p in one])
    assert np.all(trace > 0)
    np.testing.assert_allclose(np.asarray(parallel.information_scores(g, var, intr, poses, mesh=mesh)), trace,
                               rtol=1e-5)
    h = info.add_views(None, g, intr, rg.Pose(poses.R[:2], poses.t[:2]))
    fisher = np.array([float(info.fisher_score(g, h, intr, p)) for p in one])
    got = parallel.information_scores(g, h, intr, poses, mesh=mesh, metric="fisher")
    np.testing.assert_allclose(np.asarray(got), fisher, rtol=1e-5)
    # The information sum over the Gaussian axis, sharded, against float64.
    ref = sum(np.sum(np.asarray(getattr(var, f), np.float64) * np.asarray(getattr(h, f), np.float64))
              for f in info.PARAMETER_FIELDS)
    assert float(parallel.tree_dot(var, h, mesh=parallel.make_mesh(1))) == pytest.approx(ref, rel=1e-5)


def test_mesh_and_metric_errors():
    with pytest.raises(ValueError, match="divide"):
        parallel.make_mesh(3)
    g = random_map(0, 10)
    intr = rg.Intrinsics.from_fov(16, 12, 90.0)
    with pytest.raises(ValueError, match="metric"):
        parallel.information_scores(g, g, intr, poses_around(1), mesh=parallel.make_mesh(), metric="nope")
    with pytest.raises(ValueError, match="mode"):
        parallel.view_utility(g, np.zeros(g.capacity), intr, poses_around(1), mesh=parallel.make_mesh(), mode="x")


@pytest.mark.parametrize("cand", [1, 4])
def test_sharded_occlusion_aware_utility_equals_single_device(cand):
    g = random_map(9, 600)
    u = np.random.default_rng(10).exponential(1.0, g.capacity).astype(np.float32)
    intr = rg.Intrinsics.from_fov(48, 36, 90.0)
    poses = poses_around(7, seed=4)
    occ = info.Occlusion(cell=8, tolerance=0.1)
    ref = np.asarray(info.view_utility(g, u, intr, poses, occlusion=occ))
    got = np.asarray(parallel.view_utility(g, u, intr, poses, mesh=parallel.make_mesh(cand), occlusion=occ))
    assert np.any(ref != np.asarray(info.view_utility(g, u, intr, poses)))  # occlusion changed something
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_sharded_explorer_follows_the_same_trajectory():
    from rtguide_jax import explore, sim
    from rtguide_jax.explore import config
    from configs import SMALL

    scene = sim.make_scene("apartment3")
    a = explore.Explorer(scene, SMALL, seed=4).run(2.0)
    b = explore.Explorer(scene, config.replace(SMALL, "shard", True), seed=4).run(2.0)
    assert b.device_mesh is not None and b.device_mesh.devices.size == 4
    xa = np.array([[r["x"], r["y"], r["theta"]] for r in a.log])
    xb = np.array([[r["x"], r["y"], r["theta"]] for r in b.log])
    np.testing.assert_allclose(xa, xb, atol=1e-5)
    # The mapper's tiles over two devices too (MapperConfig.devices): its map feeds the kernels
    # over all four, which take no array committed to one device.
    c = explore.Explorer(scene, config.replace(config.replace(SMALL, "shard", True), "mapper.devices", 2), seed=4).run(2.0)
    assert c.mapper.cfg.devices == 2
    xc = np.array([[r["x"], r["y"], r["theta"]] for r in c.log])
    np.testing.assert_allclose(xa, xc, atol=1e-4)
