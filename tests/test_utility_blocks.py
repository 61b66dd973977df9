"""The culled view utility (``info.culled_view_utility``, blocks of nearby Gaussians tested
against each frustum first) against the dense path that tests every Gaussian for every pose."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rtguide_jax as rg
from rtguide_jax import info

INTR = rg.Intrinsics.from_fov(40, 30, 90)
CAPACITY = 512
POSES = 48


def random_map(rng, n, box=6.0, bad=0.05):
    """n Gaussians over a box (some huge, some faint, a few non-finite or inactive) in a buffer of
    CAPACITY, with u (a few non-finite) and poses on the floor (a few non-finite)."""
    means = rng.uniform([-box, -box, 0.0], [box, box, 2.5], (n, 3))
    radii = np.where(rng.random(n) < 0.05, rng.uniform(0.5, 2.0, n), rng.lognormal(np.log(0.03), 0.6, n))
    opac = np.where(rng.random(n) < 0.1, rng.uniform(0.0, 0.006, n), rng.uniform(0.1, 0.99, n))
    g = rg.Gaussians.create(means, radii, rng.uniform(0, 1, (n, 3)), opac, capacity=CAPACITY)
    m = np.asarray(g.means).copy()
    m[:n][rng.random(n) < bad, 0] = np.nan
    active = np.asarray(g.active).copy()
    active[:n][rng.random(n) < bad] = 0.0
    g = dataclasses.replace(g, means=jnp.asarray(m), active=jnp.asarray(active))
    u = rng.lognormal(0.0, 1.0, CAPACITY).astype(np.float32)
    u[rng.random(CAPACITY) < bad] = np.inf
    u[rng.random(CAPACITY) < bad] = np.nan
    xs, ys = rng.uniform(-box, box, POSES), rng.uniform(-box, box, POSES)
    th = rng.uniform(-np.pi, np.pi, POSES)
    xs[rng.random(POSES) < bad] = np.nan
    return g, jnp.asarray(u), rg.camera_pose(xs, ys, th, 0.5)


def both(g, u, poses, mode, block, lambda_xi=1.0, host=None):
    culled = info.culled_view_utility(g, u, INTR, poses, jnp.float32(lambda_xi), mode, 5.0, 0.1, block=block,
                                      host=host)
    dense = info.view_utility(g, u, INTR, poses, mode=mode, lambda_xi=lambda_xi, culled=False)
    return np.asarray(culled), np.asarray(dense)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, CAPACITY), block=st.sampled_from([4, 16]),
       box=st.sampled_from([1.0, 6.0, 30.0]), lam=st.sampled_from([0.5, 1.0]))
def test_culled_counts_equal_the_dense_counts(seed, n, block, box, lam):
    g, u, poses = random_map(np.random.default_rng(seed), n, box)
    culled, dense = both(g, u, poses, "count", block, lam)
    np.testing.assert_array_equal(culled, dense)


@pytest.mark.parametrize("seed", [0, 1])
def test_culled_sums_equal_the_dense_sums_and_the_xla_pairs_the_host_pairs(seed):
    g, u, poses = random_map(np.random.default_rng(seed), 400)
    culled, dense = both(g, u, poses, "sum", 8)
    np.testing.assert_allclose(culled, dense, rtol=1e-5, atol=1e-4)
    for mode in ("sum", "count"):
        host, _ = both(g, u, poses, mode, 8, host=True)
        xla, _ = both(g, u, poses, mode, 8, host=False)
        np.testing.assert_array_equal(host, xla)


def test_gaussians_on_the_frustum_planes_are_decided_as_the_dense_path_decides():
    """Means within 1e-9 .. 1e-4 m of the image edges, the near and the far plane (either side),
    where a block test without slack would decide some of them the other way."""
    rng = np.random.default_rng(3)
    pose = rg.camera_pose(0.0, 0.0, 0.3, 0.5)
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
    pts = []
    for _ in range(2000):
        z = rng.uniform(0.3, 5.0)
        u_px, v_px = rng.uniform(0.5, INTR.width - 0.5), rng.uniform(0.5, INTR.height - 0.5)
        edge = rng.integers(6)
        d = rng.choice([-1, 1]) * 10.0 ** rng.uniform(-9, -4)
        if edge == 0:
            u_px = 0.5 + d * INTR.fx / z
        elif edge == 1:
            u_px = INTR.width - 0.5 + d * INTR.fx / z
        elif edge == 2:
            v_px = 0.5 + d * INTR.fy / z
        elif edge == 3:
            v_px = INTR.height - 0.5 + d * INTR.fy / z
        elif edge == 4:
            z = 5.0 + d
        else:
            z = 0.01 + abs(d)
        cam = np.array([(u_px - INTR.cx) * z / INTR.fx, (v_px - INTR.cy) * z / INTR.fy, z])
        pts.append(R @ cam + t)
    pts = np.asarray(pts)
    n = len(pts)
    # Tiny radii (footprints far below the offsets) and faint ones: the planes decide.
    g = rg.Gaussians.create(pts, np.full(n, 1e-7), np.zeros((n, 3)), np.full(n, 0.5), capacity=2048)
    u = jnp.asarray(rng.lognormal(0, 1, 2048), jnp.float32)
    poses = rg.Pose(jnp.repeat(pose.R[None], 3, 0), jnp.repeat(pose.t[None], 3, 0))
    for block in (1, 2, 64):
        culled, dense = both(g, u, poses, "count", block)
        np.testing.assert_array_equal(culled, dense)
    assert 0 < np.asarray(info.visible(g, INTR, pose)).sum() < n  # both sides of the planes


def test_blocks_wholly_inside_are_seen_whole_and_blocks_outside_not_at_all():
    g, u, poses = random_map(np.random.default_rng(5), 500, box=2.0, bad=0.0)
    cls = info.classify(u, info.planning_mask(g))
    blocks = info.utility_blocks(g, cls, u, "count", n_blocks=130, block=4)  # XLA sort
    kinds = np.asarray(blocks.slots[:, 4])
    on = kinds != info.EXCLUDED
    _, _, ok = (np.asarray(x) for x in info.view_terms(g))
    c = np.asarray(cls)
    assert int(on.sum()) == int(np.sum(ok & ((c == info.HIGH) | (c == info.LOW))))  # every counted one, once
    flat = jnp.asarray(np.asarray(blocks.slots[:, :3]).transpose(0, 2, 1).reshape(-1, 3))
    margin = blocks.slots[:, 3].reshape(-1)
    n_inside = n_outside = 0
    for p in range(POSES):
        pose = rg.Pose(poses.R[p], poses.t[p])
        inside, cut = (np.asarray(x) for x in info._block_status(blocks, INTR, pose, 5.0))
        vis = np.asarray(info.in_image(flat, margin, True, INTR, pose)).reshape(on.shape) & on
        live = on.any(axis=1)
        assert not (inside | cut)[~live].any()
        assert (vis == on)[inside].all()  # wholly inside: every counted Gaussian seen
        assert not vis[live & ~inside & ~cut].any()  # wholly outside: none
        n_inside += int(inside.sum())
        n_outside += int((live & ~inside & ~cut).sum())
    assert n_inside > 0 and n_outside > 0


def test_a_growing_map_compiles_once_per_bucket():
    """A map growing from 300 to 336 Gaussians: the block pass compiles once per bucket of blocks
    (a few), not once per map."""
    rng = np.random.default_rng(11)
    info._block_pass.clear_cache()  # other tests may have compiled some of these shapes
    buckets = set()
    for n in range(300, 340, 4):
        g, u, poses = random_map(rng, n, box=3.0, bad=0.0)
        info.culled_view_utility(g, u, INTR, poses, jnp.float32(1.0), "count", 5.0, 0.1, block=16)
        counted = int(info._classes(g, u, "count", 0.1)[1])
        buckets.add(info._block_bucket(counted, 16))
    assert info._block_pass._cache_size() == len(buckets) < 10


@pytest.mark.parametrize("chunk", [16, 100])
def test_pairs_over_several_chunks_equal_the_dense_answers(monkeypatch, chunk):
    """The pair pass's loop over chunks of cut pairs (many chunks with a small PAIR_CHUNK, the
    last one padded with dead pairs) gives the dense path's counts and sums."""
    monkeypatch.setattr(info, "PAIR_CHUNK", chunk)
    rng = np.random.default_rng(5)
    for mode in ("count", "sum"):
        g, u, poses = random_map(rng, 450, box=2.0)
        clock = {}
        culled = info.culled_view_utility(g, u, INTR, poses, jnp.float32(1.0), mode, 5.0, 0.1, block=4, clock=clock)
        dense = info.view_utility(g, u, INTR, poses, mode=mode, culled=False)
        assert clock["cut_pairs"] > 3 * chunk  # several chunks, and a partly dead last one
        if mode == "count":
            np.testing.assert_array_equal(np.asarray(culled), np.asarray(dense))
        else:
            np.testing.assert_allclose(np.asarray(culled), np.asarray(dense), rtol=1e-5, atol=1e-4)


def test_the_pair_pass_compiles_once_per_bucket_of_chunks_not_per_count_of_pairs():
    """Pose sets that cut from tens to hundreds of (pose, block) pairs of one map: one compiled
    pair pass (the pairs pad to one chunk), however many pairs each cuts."""
    rng = np.random.default_rng(3)
    g, u, _ = random_map(rng, 400, box=3.0, bad=0.0)
    info._pair_pass.clear_cache()
    cuts = set()
    for spread in (0.2, 1.0, 3.0, 6.0, 12.0):
        xs, ys = rng.uniform(-spread, spread, POSES), rng.uniform(-spread, spread, POSES)
        poses = rg.camera_pose(xs, ys, rng.uniform(-np.pi, np.pi, POSES), 0.5)
        clock = {}
        info.culled_view_utility(g, u, INTR, poses, jnp.float32(1.0), "count", 5.0, 0.1, block=4, clock=clock)
        cuts.add(clock["cut_pairs"])
    assert len(cuts) >= 4 and max(cuts) > 4 * max(min(cuts), 1)
    assert info._pair_pass._cache_size() == 1
