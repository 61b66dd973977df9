"""The tiled renderer against the dense NumPy reference, finite differences and laws."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rtguide_jax as rg
from rtguide_jax.render import compositing
from rtguide_jax.render.binning import bin_gaussians, candidate_pairs
from rtguide_jax.render.projection import project
from rtguide_jax.render.reference import render_dense

SHAPES = [(32, 24, 8), (40, 30, 16), (33, 17, 8)]  # width, height, tile (partial tiles included)


def random_scene(seed, n, *, spread=1.0):
    rng = np.random.default_rng(seed)
    means = rng.uniform([-2.0, -1.5, 0.5], [2.0, 1.5, 6.0], (n, 3)) * spread
    radii = rng.uniform(0.03, 0.5, n)
    colors = rng.uniform(0.0, 1.0, (n, 3))
    opac = rng.uniform(0.05, 0.999, n)
    return rg.Gaussians.create(means, radii, colors, opac)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def dense(g, intr, pose, t_stop=0.0):
    return render_dense(g.means, g.colors, g.log_radii, g.logit_opacities, g.active, intr, pose.R, pose.t,
                        t_stop=t_stop)


def assert_matches_dense(out, ref, atol=1e-5):
    c, d, s = ref
    np.testing.assert_allclose(np.asarray(out.color), c, atol=atol)
    np.testing.assert_allclose(np.asarray(out.depth), d, atol=atol * 10)  # depth in metres, up to ~6
    np.testing.assert_allclose(np.asarray(out.silhouette), s, atol=atol)


IDENTITY = rg.Pose(np.eye(3), np.zeros(3))


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), shape=st.sampled_from(SHAPES), n=st.sampled_from([1, 24, 80]))
def test_tiled_equals_dense_reference(seed, shape, n):
    w, h, ts = shape
    g = random_scene(seed, n)
    intr = rg.Intrinsics(0.9 * w, 1.1 * w, w / 2 + 0.3, h / 2 - 0.2, w, h)
    out = rg.render.render(g, intr, IDENTITY, tile_size=ts, tile_capacity=128, max_pairs=4096)
    assert int(out.overflowed_tiles) == 0 and int(out.candidates_unexamined) == 0
    assert_matches_dense(out, dense(g, intr, IDENTITY))


@pytest.mark.parametrize("jit", [True, False])
def test_rotated_camera_matches_dense(jit):
    rng = np.random.default_rng(3)
    g = random_scene(5, 60, spread=1.5)
    intr = rg.Intrinsics.from_fov(40, 30, 80.0)
    pose = rg.look_at([0.3, -4.0, 1.0], [0.0, 1.0, 2.0])
    fn = (lambda g, p: rg.render.render(g, intr, p))
    fn = jax.jit(fn) if jit else fn
    out = fn(g, pose)
    assert_matches_dense(out, dense(g, intr, pose))
    del rng


@pytest.mark.parametrize("t_stop", [1e-3, 1e-2, 0.1])
def test_early_stop_matches_dense(t_stop):
    """The early end of the mapper's training renders is the dense blend with that rule, and
    what it leaves out of a pixel weighs less than t_stop."""
    g = random_scene(7, 200)
    intr = rg.Intrinsics.from_fov(32, 24, 80.0)
    out = rg.render.render(g, intr, IDENTITY, t_stop=t_stop, tile_capacity=256, max_pairs=8192)
    assert_matches_dense(out, dense(g, intr, IDENTITY, t_stop))
    full = rg.render.render(g, intr, IDENTITY, tile_capacity=256, max_pairs=8192)
    left_out = np.asarray(full.silhouette) - np.asarray(out.silhouette)
    assert left_out.max() > 0.04 * t_stop  # the rule changed some pixels
    assert left_out.min() > -1e-6 and left_out.max() < t_stop
    assert np.abs(np.asarray(full.color) - np.asarray(out.color)).max() < t_stop
    with pytest.raises(ValueError, match="t_stop"):
        rg.render.render(g, intr, IDENTITY, t_stop=1.0)


# ----------------------------------------------------------------- gradients

def _weights(h, w, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(h, w, 3)), rng.normal(size=(h, w)), rng.normal(size=(h, w))


@pytest.mark.parametrize("t_stop", [0.0, 0.05])
def test_gradients_match_central_differences(t_stop):
    """Analytic (float32, custom VJP) against central differences of the float64 reference.

    A step of 1e-6 in float64 crosses the 1/255 and 1e-4 cut-offs at no pixel, so the
    difference quotient is the derivative of the piecewise-smooth image that autodiff
    computes.
    """
    n = 30
    g = random_scene(11, n)
    intr = rg.Intrinsics(30.0, 34.0, 15.3, 12.1, 32, 24)
    wc, wd, ws = _weights(24, 32)

    def loss(g):
        o = rg.render.render(g, intr, IDENTITY, t_stop=t_stop)
        return jnp.sum(o.color * wc) + jnp.sum(o.depth * wd) + jnp.sum(o.silhouette * ws)

    grads = jax.grad(loss)(g)
    params = {k: np.asarray(getattr(g, k), np.float64) for k in ("means", "colors", "log_radii", "logit_opacities")}

    def loss_ref(p):
        c, d, s = render_dense(p["means"], p["colors"], p["log_radii"], p["logit_opacities"], np.ones(n), intr, np.eye(3), np.zeros(3),
                               t_stop=t_stop)
        return np.sum(c * wc) + np.sum(d * wd) + np.sum(s * ws)

    rng = np.random.default_rng(0)
    eps = 1e-6
    checked = 0
    for name, value in params.items():
        analytic = np.asarray(getattr(grads, name))
        # Every Gaussian that is on screen, for a random component of each parameter group.
        for i in range(n):
            idx = (i,) if value.ndim == 1 else (i, int(rng.integers(value.shape[1])))
            plus = {k: v.copy() for k, v in params.items()}
            minus = {k: v.copy() for k, v in params.items()}
            plus[name][idx] += eps
            minus[name][idx] -= eps
            numeric = (loss_ref(plus) - loss_ref(minus)) / (2 * eps)
            np.testing.assert_allclose(analytic[idx], numeric, rtol=2e-3, atol=2e-4, err_msg=f"{name}{idx}")
            checked += abs(numeric) > 1e-3
    assert checked > 40  # the check is not vacuous: most parameters move the image


def test_gradients_finite_in_extreme_cases():
    means = np.array(
        [
            [0.0, 0.0, -1.0],  # behind the camera
            [0.0, 0.0, 0.01],  # on the near plane
            [0.1, 0.0, 0.011],  # just past it
            [0.0, 0.0, 2.0],
            [0.3, 0.2, 3.0],
            [-0.2, 0.1, 1.0],
            [50.0, 0.0, 1.0],  # far off screen
        ]
    )
    radii = np.array([0.1, 0.1, 10.0, 1e-4, 10.0, 0.05, 1.0])
    opac = np.array([0.5, 0.5, 1 - 1e-6, 0.999999, 1e-6, 0.5, 0.5])
    g = rg.Gaussians.create(means, radii, np.full((7, 3), 0.5), opac)
    intr = rg.Intrinsics.from_fov(32, 24, 90)

    def loss(g):
        o = rg.render.render(g, intr, IDENTITY)
        return jnp.sum(o.color) + jnp.sum(o.depth) + jnp.sum(o.silhouette)

    value, grads = jax.value_and_grad(loss)(g)
    assert np.isfinite(float(value))
    for leaf in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf)))
    out = rg.render.render(g, intr, IDENTITY)
    for x in (out.color, out.depth, out.silhouette):
        assert np.all(np.isfinite(np.asarray(x)))
    assert_matches_dense(out, dense(g, intr, IDENTITY), atol=2e-5)


@pytest.mark.parametrize("capacity", [0, 8])
def test_empty_and_all_inactive_maps(capacity):
    g = rg.Gaussians.empty(capacity)
    intr = rg.Intrinsics.from_fov(16, 16, 90)
    out = rg.render.render(g, intr, IDENTITY)
    assert float(jnp.abs(out.color).max()) == 0.0 and float(out.silhouette.max()) == 0.0
    grads = jax.grad(lambda g: jnp.sum(rg.render.render(g, intr, IDENTITY).color))(g)
    for leaf in jax.tree_util.tree_leaves(grads):
        assert np.all(np.asarray(leaf) == 0.0)


# ---------------------------------------------------------------------- laws

def test_rigid_motion_of_world_and_camera_changes_nothing():
    rng = np.random.default_rng(7)
    g = random_scene(2, 50)
    intr = rg.Intrinsics.from_fov(32, 24, 80)
    R = random_rotation(rng)
    t = rng.normal(size=3) * 3
    moved = dataclasses.replace(g, means=jnp.asarray(np.asarray(g.means) @ R.T + t, jnp.float32))
    pose = rg.Pose(R, t)  # camera moved by the same motion (it sat at the identity)
    a = rg.render.render(g, intr, IDENTITY)
    b = rg.render.render(moved, intr, pose)
    np.testing.assert_allclose(a.color, b.color, atol=2e-4)
    np.testing.assert_allclose(a.depth, b.depth, atol=2e-3)


def test_permuting_gaussians_changes_nothing():
    g = random_scene(4, 70)
    perm = np.random.default_rng(0).permutation(70)
    gp = jax.tree_util.tree_map(lambda x: x[perm], g)
    intr = rg.Intrinsics.from_fov(32, 24, 80)
    a, b = rg.render.render(g, intr, IDENTITY), rg.render.render(gp, intr, IDENTITY)
    np.testing.assert_allclose(a.color, b.color, atol=1e-6)
    np.testing.assert_allclose(a.silhouette, b.silhouette, atol=1e-6)


def test_inactive_zero_opacity_and_behind_camera_change_nothing():
    g = random_scene(8, 40)
    intr = rg.Intrinsics.from_fov(32, 24, 80)
    base = rg.render.render(g, intr, IDENTITY)
    extra = random_scene(9, 10)
    variants = {
        "inactive": dataclasses.replace(extra, active=jnp.zeros(10, jnp.float32)),
        "zero_opacity": dataclasses.replace(extra, logit_opacities=jnp.full(10, -40.0)),
        "behind": dataclasses.replace(extra, means=extra.means * jnp.array([1.0, 1.0, -1.0])),
    }
    for name, e in variants.items():
        both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), g, e)
        out = rg.render.render(both, intr, IDENTITY)
        np.testing.assert_allclose(out.color, base.color, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(out.depth, base.depth, atol=1e-6, err_msg=name)
    # Growing the capacity (padding with free slots) leaves every pixel unchanged.
    grown = rg.render.render(g.with_capacity(256), intr, IDENTITY)
    np.testing.assert_array_equal(np.asarray(grown.color), np.asarray(base.color))


def test_nan_gaussian_is_left_out():
    g = random_scene(8, 40)
    intr = rg.Intrinsics.from_fov(32, 24, 80)
    base = rg.render.render(g, intr, IDENTITY)
    bad = random_scene(9, 3)
    bad = dataclasses.replace(bad, means=bad.means.at[0, 1].set(jnp.nan), colors=bad.colors.at[1, 0].set(jnp.inf),
                              log_radii=bad.log_radii.at[2].set(jnp.nan))
    both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), g, bad)
    out = rg.render.render(both, intr, IDENTITY)
    np.testing.assert_allclose(out.color, base.color, atol=1e-6)
    grads = jax.grad(lambda g: jnp.sum(rg.render.render(g, intr, IDENTITY).color))(both)
    for leaf in jax.tree_util.tree_leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf)))


# ------------------------------------------------------------------ overflow

def test_overflow_is_reported_and_keeps_the_nearest():
    # 40 small Gaussians stacked along the optical axis, all inside one 8x8 tile.
    n = 40
    depths = np.linspace(1.0, 3.0, n)[::-1].copy()  # stored far-to-near: order must come from depth
    means = np.stack([np.full(n, 0.01) * depths, np.full(n, 0.012) * depths, depths], 1)
    rng = np.random.default_rng(0)
    g = rg.Gaussians.create(means, 0.004 * depths, rng.uniform(0, 1, (n, 3)), np.full(n, 0.3))
    intr = rg.Intrinsics(100.0, 100.0, 4.0, 4.0, 8, 8)
    out = rg.render.render(g, intr, IDENTITY, tile_size=8, tile_capacity=16, chunk=16)
    assert int(out.overflowed_tiles) == 1
    assert int(out.pairs) == n and int(out.pairs_dropped) == n - 16
    nearest = np.argsort(depths)[:16]
    keep = jax.tree_util.tree_map(lambda x: x[nearest], g)
    assert_matches_dense(out, dense(keep, intr, IDENTITY))
    full = rg.render.render(g, intr, IDENTITY, tile_size=8, tile_capacity=64, chunk=16)
    assert int(full.overflowed_tiles) == 0
    assert_matches_dense(full, dense(g, intr, IDENTITY))
    # A candidate buffer too small for the map also drops the farthest first, and says so.
    short = rg.render.render(g, intr, IDENTITY, tile_size=8, tile_capacity=64, chunk=16, max_pairs=16)
    assert int(short.candidates_unexamined) == n - 16
    assert_matches_dense(short, dense(keep, intr, IDENTITY))


# ----------------------------------------------------------------- bad input

def test_bad_shapes_and_types_fail_clearly():
    g = random_scene(0, 5)
    intr = rg.Intrinsics.from_fov(16, 16, 90)
    with pytest.raises(AssertionError):
        rg.render.render(dataclasses.replace(g, means=g.means[:, :2]), intr, IDENTITY)
    with pytest.raises(AssertionError):
        rg.render.render(dataclasses.replace(g, log_radii=g.log_radii[:3]), intr, IDENTITY)
    with pytest.raises(AssertionError):
        rg.render.render(dataclasses.replace(g, colors=g.colors.astype(jnp.int32)), intr, IDENTITY)
    with pytest.raises(AssertionError):
        rg.render.render(g, intr, rg.Pose(np.eye(4), np.zeros(3)))
    with pytest.raises(TypeError):
        rg.render.render(np.zeros((5, 3)), intr, IDENTITY)
    with pytest.raises(ValueError):
        rg.render.render(g, rg.Intrinsics(10.0, 10.0, 0.0, 0.0, 0, 16), IDENTITY)
    with pytest.raises(AssertionError):
        rg.Gaussians.create(np.zeros((4, 3)), np.ones(3), np.zeros((4, 3)), np.ones(4))


def test_repeated_renders_do_not_retrace():
    intr = rg.Intrinsics.from_fov(32, 24, 80)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def colour(g, pose):
        return rg.render.render(g, intr, pose).color

    for seed in range(4):
        g = random_scene(seed, 64)
        pose = rg.look_at([0.0, 0.0, -0.5 * seed], [0.0, 0.1, 3.0])
        colour(g, pose).block_until_ready()


def test_render_batch_matches_single():
    g = random_scene(1, 30)
    intr = rg.Intrinsics.from_fov(16, 12, 80)
    poses = rg.camera_pose(jnp.array([0.0, 0.1]), jnp.array([0.0, -0.2]), jnp.array([0.0, 0.3]), 0.0)
    # camera_pose looks along +x; put the scene in front of it.
    g = dataclasses.replace(g, means=g.means[:, jnp.array([2, 0, 1])])
    batch = rg.render.render_batch(g, intr, poses)
    for i in range(2):
        single = rg.render.render(g, intr, rg.Pose(poses.R[i], poses.t[i]))
        np.testing.assert_allclose(batch.color[i], single.color, atol=1e-6)


def test_grouped_walk_equals_lockstep(monkeypatch):
    """Tiles walked in groups of similar list length give what walking them all in lockstep
    (one group) gives: colour, depth, silhouette and every gradient, with one crowded corner."""
    rng = np.random.default_rng(0)
    crowd = rng.uniform([-1.6, -1.2, 2.0], [-1.0, -0.7, 4.0], (300, 3))
    rest = rng.uniform([-2.0, -1.5, 1.0], [2.0, 1.5, 5.0], (40, 3))
    means = np.concatenate([crowd, rest])
    g = rg.Gaussians.create(means, rng.uniform(0.02, 0.08, len(means)), rng.uniform(0, 1, (len(means), 3)),
                            rng.uniform(0.05, 0.6, len(means)))
    intr = rg.Intrinsics.from_fov(52, 44, 80.0)  # 7 x 6 = 42 tiles: 16 groups of 3, 6 padding tiles
    proj = project(g, intr, IDENTITY)
    tiles = bin_gaussians(proj, intr.width, intr.height, tile_size=8, tile_capacity=512, max_pairs=1 << 15)
    counts = np.asarray(tiles.counts)
    assert counts.max() > 8 * max(np.median(counts), 1) and counts.max() <= 512
    n_steps = jnp.int32(-(-counts.max() // 16))
    pixels = compositing.tile_pixels(intr.width, intr.height, 8)
    params = (proj.means2d, proj.radii2d, proj.alphas, proj.colors, proj.depths)
    cot = tuple(jnp.asarray(rng.normal(size=s), jnp.float32) for s in
                ((pixels.shape[0], pixels.shape[1], 3), pixels.shape[:2], pixels.shape[:2]))

    def run():  # a fresh jit: traced anew, with whatever TILE_GROUPS is at the time
        def both(params, cot):
            out, vjp = jax.vjp(lambda *p: compositing.composite(*p, tiles.ids, n_steps, 16, pixels), *params)
            return out, vjp(cot)

        return jax.jit(both)(params, cot)

    grouped = run()
    monkeypatch.setattr(compositing, "TILE_GROUPS", 1)
    lockstep = run()
    # Equal to float rounding: XLA may vectorise a chunk's sums differently for another group size.
    for a, b in zip(jax.tree_util.tree_leaves(grouped[0]), jax.tree_util.tree_leaves(lockstep[0])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(grouped[1]), jax.tree_util.tree_leaves(lockstep[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
        assert np.abs(np.asarray(a)).max() > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_candidate_count_is_the_buffer_that_examines_everything(seed):
    """candidate_pairs = sum over Gaussians of their footprint's tile boxes (a NumPy loop), and a
    buffer of exactly that size leaves nothing unexamined while one fewer leaves one."""
    g = random_scene(seed, 60)
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    proj = rg.render.project(g, intr, IDENTITY)
    count = int(candidate_pairs(proj, intr.width, intr.height, 8))
    u, v = np.asarray(proj.means2d).T
    ex, ey = (np.asarray(proj.footprint)[:, None] * np.asarray(proj.radii2d)).T
    brute = 0
    for k in np.flatnonzero(np.asarray(proj.visible)):
        # A tile is a candidate when the footprint's extent, shifted by the pixel-centre offset,
        # overlaps the tile's cell [8 tx, 8 tx + 8) (the conservative box before the exact test).
        tiles_x = [tx for tx in range(5) if u[k] - ex[k] - 0.5 < tx * 8 + 8 and u[k] + ex[k] - 0.5 >= tx * 8]
        tiles_y = [ty for ty in range(4) if v[k] - ey[k] - 0.5 < ty * 8 + 8 and v[k] + ey[k] - 0.5 >= ty * 8]
        brute += len(tiles_x) * len(tiles_y)
    assert count == brute and count > 60
    exact = rg.render.render(g, intr, IDENTITY, max_pairs=count)
    assert int(exact.candidates_unexamined) == 0
    assert int(rg.render.render(g, intr, IDENTITY, max_pairs=count - 1).candidates_unexamined) == 1
    big = rg.render.render(g, intr, IDENTITY, max_pairs=4 * count)
    np.testing.assert_array_equal(np.asarray(exact.color), np.asarray(big.color))


@pytest.mark.parametrize("devices", [2, 3])
def test_tiles_split_over_devices_equal_one_device(devices):
    # conftest.py makes 4 CPU devices; 3 does not divide the 20 tiles (padding tiles walk nothing).
    assert jax.local_device_count() >= devices
    g = random_scene(5, 120)
    intr = rg.Intrinsics(30.0, 34.0, 20.3, 15.1, 40, 30)
    pose = IDENTITY
    out = rg.render.render(g, intr, pose, devices=devices, tile_size=8)
    assert_matches_dense(out, dense(g, intr, pose))
    wc, wd, ws = _weights(30, 40, seed=4)

    def loss(g, d):
        o = rg.render.render(g, intr, pose, devices=d, tile_size=8)
        return jnp.sum(o.color * wc) + jnp.sum(o.depth * wd) + jnp.sum(o.silhouette * ws)

    one, split = jax.grad(loss)(g, 1), jax.grad(loss)(g, devices)
    for name in ("means", "colors", "log_radii", "logit_opacities"):
        a, b = np.asarray(getattr(one, name)), np.asarray(getattr(split, name))
        assert np.abs(a).max() > 0
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5 * np.abs(a).max(), err_msg=name)
    with pytest.raises(ValueError, match="devices"):
        rg.render.render(g, intr, pose, devices=0)
    with pytest.raises(ValueError, match="local devices"):
        rg.render.render(g, intr, pose, devices=jax.local_device_count() + 1)


@pytest.mark.parametrize("max_pairs", [16, 1 << 12])
def test_sorts_made_outside_the_program_give_the_same_render_and_gradients(max_pairs):
    """``render(..., sorted_pairs=sorted_pairs(...))``: the image, counts and gradients of the
    render that sorts in its program, bit for bit (a buffer too small for the map included),
    with a NaN Gaussian and a ring of equal depths (ties); the program holds no host callback."""
    from rtguide_jax.render.renderer import sorted_pairs

    g = random_scene(4, 80)
    ring = np.stack([np.cos(np.linspace(0, 6, 12)), np.sin(np.linspace(0, 6, 12)), np.full(12, 3.0)], 1)
    g = dataclasses.replace(g, means=g.means.at[:12].set(jnp.asarray(ring, jnp.float32)).at[20, 0].set(jnp.nan))
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    pose = IDENTITY
    sp = sorted_pairs(g, intr, pose, max_pairs=max_pairs)
    fused = rg.render.render(g, intr, pose, max_pairs=max_pairs)
    staged = rg.render.render(g, intr, pose, sorted_pairs=sp)
    for a, b in zip(fused, staged):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert (int(staged.candidates_unexamined) > 0) == (max_pairs == 16)
    w = jnp.asarray(np.random.default_rng(2).normal(size=(30, 40)), jnp.float32)

    def scalar(g, sp):
        out = rg.render.render(g, intr, pose, max_pairs=max_pairs, sorted_pairs=sp)
        return jnp.sum(out.color.sum(-1) * w) + jnp.sum(out.depth * w)

    for a, b in zip(jax.tree_util.tree_leaves(jax.grad(scalar)(g, None)), jax.tree_util.tree_leaves(jax.grad(scalar)(g, sp))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    text = jax.jit(scalar).lower(g, sp).as_text()
    assert "callback" not in text and "callback" in jax.jit(scalar).lower(g, None).as_text()
