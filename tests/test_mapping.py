import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rtguide_jax as rg
from rtguide_jax import info, mapping, metrics, sim

INTR = rg.Intrinsics.from_fov(64, 48, 90.0)


def box_room_views(intr, thetas):
    """(rgb, depth, pose) of box_room from its centre, one per heading."""
    scene = sim.make_scene("box_room")
    lo, hi = scene.bounds
    cx, cy = (lo[:2] + hi[:2]) / 2
    for theta in thetas:
        pose = rg.camera_pose(cx, cy, theta, 0.5)
        yield (*scene.render(intr, pose), pose)


@pytest.fixture(scope="module")
def frame():
    scene = sim.make_scene("apartment0")
    poses = scene.test_poses(1, seed=3)
    pose = rg.Pose(poses.R[0], poses.t[0])
    rgb, depth = scene.render(INTR, pose)
    return rgb, depth, pose


def test_mapping_lowers_the_loss_and_rerenders_the_view(frame):
    rgb, depth, pose = frame
    # 50 iterations per frame (the view-selection setting).
    m = mapping.OnlineMapper(INTR, mapping.MapperConfig(iterations=50), capacity=256)
    first = m.add_frame(rgb, depth, pose)
    second = m.add_frame(rgb, depth, pose)
    assert first.added == int(np.sum(np.asarray(depth) > 0))  # an empty map explains nothing
    assert second.added < first.added // 10
    assert first.loss_last < 0.8 * first.loss_first and second.loss_last <= second.loss_first
    assert metrics.psnr(m.render(pose).color, rgb) > 30.0
    assert m.gaussians.capacity & (m.gaussians.capacity - 1) == 0  # grown in powers of two


def test_densify_follows_the_rules():
    depth = jnp.full((4, 5), 2.0).at[0, 0].set(0.0)
    out = rg.render.RenderOutput(
        color=jnp.zeros((4, 5, 3)), depth=jnp.full((4, 5), 2.0).at[1, 1].set(3.0).at[2, 2].set(1.0),
        silhouette=jnp.ones((4, 5)).at[3, 4].set(0.2).at[0, 0].set(0.1),
        overflowed_tiles=0, pairs=0, pairs_dropped=0, candidates_unexamined=0,
    )
    mask = np.asarray(mapping.densify_mask(out, depth, mapping.MapperConfig()))
    expected = np.zeros((4, 5), bool)
    expected[3, 4] = True  # silhouette below 0.5
    expected[1, 1] = True  # rendered depth behind the measurement by far more than 50x the median error (0)
    # (0, 0) has no measurement; (2, 2) is in front of the measurement: neither densifies.
    np.testing.assert_array_equal(mask, expected)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 40), st.integers(0, 30), st.integers(0, 2**31 - 1))
def test_sparse_mask_equals_brute_force(n, p, seed):
    rng = np.random.default_rng(seed)
    means = rng.uniform(-1, 1, (n, 3))
    points = rng.uniform(-1, 1, (p, 3))
    thresholds = rng.uniform(0.0, 0.8, p)
    dist = np.sqrt(((points[:, None] - means[None]) ** 2).sum(-1)).min(1) if n else np.full(p, np.inf)
    np.testing.assert_array_equal(mapping.sparse_mask(means, points, thresholds), dist >= thresholds)


def test_spacing_rule_fills_a_surface_the_map_holds_too_sparsely():
    """A wall 1 m ahead held by opaque Gaussians 12 cm apart: full silhouette, right depth, so
    SplaTAM's rules add nothing; the spacing rule adds a Gaussian at exactly the seeding pixels
    whose wall point has no centre within max(min_spacing, factor x stride x depth / f)."""
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    pose = rg.Pose(np.eye(3, dtype=np.float32), np.zeros(3, np.float32))  # camera looks along +z
    gx, gy = np.meshgrid(np.arange(-1.2, 1.21, 0.12), np.arange(-1.0, 1.01, 0.12))
    centres = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], -1)
    wall = rg.Gaussians.create(centres, np.full(len(centres), 0.1), np.full((len(centres), 3), 0.5),
                               np.full(len(centres), 0.99))
    depth = np.ones((30, 40), np.float32)
    rgb = np.full((30, 40, 3), 0.5, np.float32)
    counts = []
    for min_spacing, factor in ((0.0, 1.5), (0.03, 1.5), (0.05, 0.5), (0.03, 0.1), (0.01, 4.0)):
        cfg = mapping.MapperConfig(iterations=0, densify_stride=2, min_spacing=min_spacing, spacing_factor=factor)
        m = mapping.OnlineMapper(intr, cfg)
        m.gaussians = m.gaussians.append(wall)
        m.opt_state = m.optimizer.init(m.gaussians)
        frame = mapping.Frame(jnp.asarray(rgb), jnp.asarray(depth), pose)
        out = m.render(pose)
        assert not np.asarray(mapping.densify_mask(out, frame.depth, cfg)).any()  # SplaTAM: nothing
        added = m._densify(frame)
        jj, ii = np.meshgrid(np.arange(0, 40, 2) + 0.5, np.arange(0, 30, 2) + 0.5)
        pts = np.stack([(jj - intr.cx) / intr.fx, (ii - intr.cy) / intr.fy, np.ones_like(jj)], -1).reshape(-1, 3)
        near = np.sqrt(((pts[:, None] - centres[None]) ** 2).sum(-1)).min(1)
        f = 0.5 * (intr.fx + intr.fy)
        expected = pts[near >= max(min_spacing, factor * 2 * 1.0 / f)] if min_spacing > 0 else pts[:0]
        assert added == len(expected)
        counts.append(added)
        act = np.asarray(m.gaussians.active) > 0.5
        new = np.asarray(m.gaussians.means)[act][len(centres):]
        np.testing.assert_allclose(np.sort(new, 0), np.sort(expected, 0), atol=1e-5)
    # Off, and a threshold beyond the widest gap (8.5 cm) add nothing; smaller ones fill gaps.
    assert counts[0] == counts[1] == counts[4] == 0 and 0 < counts[2] < counts[3]
    # Depth noise of variance 0.1 (the paper's ablation) lifts the threshold to 3x the noise:
    # without that, nearly every noisy point is farther than 3 cm from every centre.
    cfg = mapping.MapperConfig(iterations=0, densify_stride=2, min_spacing=0.03, spacing_factor=0.1)
    noisy = np.maximum(1.0 + np.sqrt(0.1) * np.random.default_rng(0).normal(size=(30, 40)), 0.05).astype(np.float32)
    m = mapping.OnlineMapper(intr, cfg)
    m.gaussians = m.gaussians.append(wall)
    m.opt_state = m.optimizer.init(m.gaussians)
    frame = mapping.Frame(jnp.asarray(rgb), jnp.asarray(noisy), pose)
    splatam = int(np.asarray(mapping.densify_mask(m.render(pose), frame.depth, cfg))[::2, ::2].sum())
    assert m._densify(frame) - splatam <= 0.05 * 300  # of the 20 x 15 seeding pixels


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 30), st.integers(0, 30), st.floats(1.0, 4.0), st.integers(0, 2**31 - 1))
def test_coarse_mask_equals_brute_force(n, p, factor, seed):
    rng = np.random.default_rng(seed)
    means, radii = rng.uniform(-1, 1, (n, 3)), rng.uniform(0.01, 0.8, n)
    seeds, seed_radii = rng.uniform(-1, 1, (p, 3)), rng.uniform(0.01, 0.3, p)
    d = np.sqrt(((means[:, None] - seeds[None]) ** 2).sum(-1)) if n and p else np.zeros((n, p))
    expected = ((d <= radii[:, None]) & (factor * seed_radii[None] < radii[:, None])).any(1) if p else np.zeros(n, bool)
    np.testing.assert_array_equal(mapping.coarse_mask(means, radii, seeds, seed_radii, factor), expected)


def test_retire_coarse_replaces_a_far_views_gaussians_by_the_near_views():
    """A wall seen from 4 m, then from 1 m: with retire_coarse the wall's Gaussians in the near
    view are the near view's resolution (radius stride x depth / f) and the far view's remain only
    outside it; off, the far view's stay everywhere (SplaTAM).  The near view renders the wall as
    fully either way."""
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    f = 0.5 * (intr.fx + intr.fy)
    wall_z = 4.0
    rgb = np.full((30, 40, 3), 0.5, np.float32)
    far, near = rg.Pose(np.eye(3, dtype=np.float32), np.zeros(3, np.float32)), \
        rg.Pose(np.eye(3, dtype=np.float32), np.array([0.0, 0.0, wall_z - 1.0], np.float32))
    out = {}
    for factor in (0.0, 2.0):
        m = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=0, densify_stride=2, retire_coarse=factor))
        for pose, d in ((far, wall_z), (near, 1.0)):
            m._densify(mapping.Frame(jnp.asarray(rgb), jnp.full((30, 40), d, jnp.float32), pose))
        act = np.asarray(m.gaussians.active) > 0.5
        means, radii = np.asarray(m.gaussians.means)[act], np.asarray(m.gaussians.radii)[act]
        in_near = np.all(np.abs(means[:, :2]) < 0.9, axis=1)  # well inside the near view's 2 x 1.5 m of wall
        out[factor] = radii[in_near], m.render(near).silhouette
    coarse_r, fine_r = 2 * wall_z / f, 2 * 1.0 / f
    off, on = out[0.0][0], out[2.0][0]
    assert np.isclose(off.max(), coarse_r, rtol=1e-3) and np.isclose(off.min(), fine_r, rtol=1e-3)
    np.testing.assert_allclose(on, fine_r, rtol=1e-3)  # only the near view's Gaussians in its middle
    assert float(jnp.mean(out[2.0][1] > 0.5)) >= 0.99 and float(jnp.mean(out[0.0][1] > 0.5)) >= 0.99


def test_depth_noise_estimate():
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:120, 0:160]
    # A tilted plane (depth = 1 / linear in pixels), a floor row-constant, and a depth edge.
    plane = 1.0 / (0.4 + 0.002 * xx + 0.001 * yy)
    plane[:, 80:] += 1.5
    plane[:10, :10] = 0.0  # no measurement
    assert mapping.depth_noise_std(plane) < 1e-4
    for sigma in (0.01, 0.1, np.sqrt(0.1)):
        est = mapping.depth_noise_std(plane + rng.normal(0, sigma, plane.shape) * (plane > 0))
        assert est == pytest.approx(sigma, rel=0.1)
    assert mapping.depth_noise_std(np.zeros((4, 4))) == 0.0


def test_prune_removes_faint_and_oversized():
    g = rg.Gaussians.create(np.zeros((4, 3)), np.array([0.01, 0.01, 2.0, 0.01]), np.zeros((4, 3)),
                            np.array([0.5, 0.001, 0.5, 0.5]))
    g = dataclasses.replace(g, active=g.active.at[3].set(0.0))
    np.testing.assert_array_equal(np.asarray(mapping.prune_mask(g, mapping.MapperConfig())), [False, True, True, False])


# ------------------------------------------------- densification and pruning at their edges

def _output(rendered_depth, silhouette):
    rendered_depth = jnp.asarray(rendered_depth, jnp.float32)
    return rg.render.RenderOutput(color=jnp.zeros(rendered_depth.shape + (3,)), depth=rendered_depth,
                                  silhouette=jnp.asarray(silhouette, jnp.float32), overflowed_tiles=0, pairs=0,
                                  pairs_dropped=0, candidates_unexamined=0)


@pytest.mark.parametrize("factor", [None, 10.0])
def test_densify_on_both_sides_of_the_depth_error_rule(factor):
    """A nonzero median depth error (1 cm, over the measured pixels only: the 50 without a
    measurement, whose |error| is 2 m, would lift the median to ~1.5 m if counted).  A pixel whose
    rendered depth lies behind the measurement by 1% more than factor x the median densifies, one
    by 1% less does not, nor one in front by twice the bound; the default factor is 50."""
    cfg = mapping.MapperConfig() if factor is None else mapping.MapperConfig(depth_error_factor=factor)
    factor = 50.0 if factor is None else factor
    median = float(np.float32(2.01) - np.float32(2.0))  # the float32 error of the ordinary pixels
    depth = np.zeros(100, np.float32)
    depth[:50] = 2.0  # measured; 50: .. 100 have no measurement
    rendered = np.full(100, 2.0, np.float32)
    rendered[:50] = 2.01
    bound = factor * median
    rendered[0] = 2.0 + 1.01 * bound  # just beyond the rule: densifies
    rendered[1] = 2.0 + 0.99 * bound  # just within it: not
    rendered[2] = 2.0 - 2.0 * bound  # in front, by far more: not (only "behind" counts)
    rendered[3] = 2.0 + 1.5 * bound  # well beyond: densifies
    err = np.abs(rendered - depth)[:50]
    assert np.median(err) == pytest.approx(median, rel=1e-6) and median > 0.009
    mask = np.asarray(mapping.densify_mask(_output(rendered.reshape(10, 10), np.ones((10, 10))),
                                           jnp.asarray(depth.reshape(10, 10)), cfg)).reshape(-1)
    expected = np.zeros(100, bool)
    expected[[0, 3]] = True
    np.testing.assert_array_equal(mask, expected)
    if factor == 50.0:  # 10x the median is not "far" under the default rule
        rendered[4] = 2.0 + 1.01 * 10.0 * median
        mask = mapping.densify_mask(_output(rendered.reshape(10, 10), np.ones((10, 10))),
                                    jnp.asarray(depth.reshape(10, 10)), cfg)
        assert not bool(np.asarray(mask).reshape(-1)[4])


@pytest.mark.parametrize("threshold", [None, 0.8])
def test_densify_on_both_sides_of_the_silhouette_rule(threshold):
    """Silhouette just below the threshold (0.5 by default): densifies; at it or just above: not
    (the rule is strict); a pixel without a measurement never, however empty its silhouette."""
    cfg = mapping.MapperConfig() if threshold is None else mapping.MapperConfig(silhouette_threshold=threshold)
    s = cfg.silhouette_threshold
    assert s == (0.5 if threshold is None else threshold)
    sil = np.array([[s * 0.99, s, s * 1.01, 0.0]], np.float32)
    depth = np.array([[2.0, 2.0, 2.0, 0.0]], np.float32)
    mask = np.asarray(mapping.densify_mask(_output(depth, sil), jnp.asarray(depth), cfg))
    np.testing.assert_array_equal(mask, [[True, False, False, False]])


@pytest.mark.parametrize("prune_opacity, max_radius", [(None, None), (0.1, 0.05)])
def test_prune_on_both_sides_of_each_threshold(prune_opacity, max_radius):
    """Opacity 1% below the threshold (0.005 by default): pruned; 1% above: kept.  Radius 1% above
    the bound (0.5 m by default): pruned; 1% below: kept.  Inactive slots with the same values:
    never in the mask, and the mapper's prune leaves them inactive."""
    cfg = mapping.MapperConfig() if prune_opacity is None else mapping.MapperConfig(prune_opacity=prune_opacity,
                                                                                    max_radius=max_radius)
    if prune_opacity is None:
        assert (cfg.prune_opacity, cfg.max_radius) == (0.005, 0.5)
    op, rad = cfg.prune_opacity, cfg.max_radius
    opac = np.array([0.99 * op, 1.01 * op, 0.5, 0.5, 0.99 * op, 0.5])
    radii = np.array([0.5 * rad, 0.5 * rad, 1.01 * rad, 0.99 * rad, 2.0 * rad, 0.5 * rad])
    expected = np.array([True, False, True, False, True, False])
    g = rg.Gaussians.create(np.zeros((6, 3)), radii, np.zeros((6, 3)), opac)
    np.testing.assert_array_equal(np.asarray(mapping.prune_mask(g, cfg)), expected)
    # The same six, inactive, beside them: never pruned, never made active.
    both = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), g,
                                  dataclasses.replace(g, active=jnp.zeros(6, jnp.float32)))
    np.testing.assert_array_equal(np.asarray(mapping.prune_mask(both, cfg)), np.r_[expected, np.zeros(6, bool)])
    m = mapping.OnlineMapper(INTR, cfg)
    m.gaussians = both
    assert m._prune() == expected.sum()
    np.testing.assert_array_equal(np.asarray(m.gaussians.active) > 0.5, np.r_[~expected, np.zeros(6, bool)])


def test_prune_thresholds_are_strict():
    """A Gaussian exactly at a threshold stays (logit 0 is opacity 0.5 exactly, log radius 0 is
    1 m exactly): the rules are "below" and "above"."""
    g = rg.Gaussians(means=jnp.zeros((2, 3)), colors=jnp.zeros((2, 3)), log_radii=jnp.array([0.0, -1.0]),
                     logit_opacities=jnp.array([1.0, 0.0]), active=jnp.ones(2))
    cfg = mapping.MapperConfig(prune_opacity=0.5, max_radius=1.0)
    assert not np.asarray(mapping.prune_mask(g, cfg)).any()
    cfg = mapping.MapperConfig(prune_opacity=0.5 + 1e-6, max_radius=1.0 - 1e-6)
    np.testing.assert_array_equal(np.asarray(mapping.prune_mask(g, cfg)), [True, True])


def test_densify_fills_only_free_slots_with_the_masked_pixels():
    """Free slots holding anything (NaN, huge, opaque) are never drawn nor revived: the new
    Gaussians go into free slots with exactly the back-projected values of the measured pixels
    (radius depth / f, opacity 0.5, the pixel's colour), and the active ones are untouched."""
    intr = rg.Intrinsics.from_fov(16, 12, 90.0)
    cfg = mapping.MapperConfig(iterations=0, min_spacing=0.0)
    m = mapping.OnlineMapper(intr, cfg, capacity=256)
    rng = np.random.default_rng(0)
    behind = rg.Gaussians.create(rng.uniform(-1, 1, (5, 3)) - [0, 0, 3], np.full(5, 0.1), np.zeros((5, 3)),
                                 np.full(5, 0.9))  # behind the camera: the view is empty
    junk = rg.Gaussians(means=jnp.full((256, 3), 0.0).at[:, 2].set(1.0), colors=jnp.full((256, 3), jnp.nan),
                        log_radii=jnp.full(256, 3.0), logit_opacities=jnp.full(256, 9.0), active=jnp.zeros(256))
    m.gaussians = junk.append(behind)
    before = jax.tree_util.tree_map(np.asarray, m.gaussians)
    m.opt_state = m.optimizer.init(m.gaussians)
    depth = rng.uniform(1.0, 3.0, (12, 16)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.3] = 0.0
    rgb = rng.uniform(0, 1, (12, 16, 3)).astype(np.float32)
    pose = rg.Pose(np.eye(3, dtype=np.float32), np.zeros(3, np.float32))
    added = m._densify(mapping.Frame(jnp.asarray(rgb), jnp.asarray(depth), pose))
    ii, jj = np.nonzero(depth > 0)
    assert added == len(ii)
    act = np.asarray(m.gaussians.active) > 0.5
    was = before.active > 0.5
    assert act.sum() == was.sum() + added and np.all(act[was])
    for f in ("means", "colors", "log_radii", "logit_opacities"):
        np.testing.assert_array_equal(np.asarray(getattr(m.gaussians, f))[was], getattr(before, f)[was])
    new = act & ~was
    z = depth[ii, jj]
    pts = np.stack([(jj + 0.5 - intr.cx) / intr.fx * z, (ii + 0.5 - intr.cy) / intr.fy * z, z], -1)
    np.testing.assert_allclose(np.asarray(m.gaussians.means)[new], pts, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(m.gaussians.radii)[new], z / intr.fx, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(m.gaussians.opacities)[new], 0.5, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(m.gaussians.colors)[new], rgb[ii, jj])
    # The remaining free slots hold what they held.
    np.testing.assert_array_equal(np.asarray(m.gaussians.log_radii)[~act], before.log_radii[~act & ~new])


# ------------------------------------------------------------- the footprint at several opacities

OPACITIES = [0.01, 0.1, 0.5, 0.99]


def _at_pixel(u, v, z, r2d, intr):
    """World point and radius (identity camera) of a Gaussian at pixel (u, v), depth z, 2-D radius r2d."""
    return np.array([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z]), r2d * z / intr.fx


@pytest.mark.parametrize("tile_size", [1, 8])
@pytest.mark.parametrize("alpha", OPACITIES)
def test_the_rendered_footprint_is_the_disc_where_a_reaches_1_over_255(alpha, tile_size):
    """One Gaussian spanning several tiles: the renderer draws exactly the pixels where
    alpha exp(-|p - mu|^2 / (2 r^2)) >= 1/255 (the disc of radius r sqrt(2 ln(255 alpha))),
    with a = min(0.99, that) there, in NumPy float64.  With one-pixel tiles the binning alone
    decides which pixels a Gaussian reaches, so a footprint narrower than the disc loses pixels."""
    intr = rg.Intrinsics.from_fov(40, 32, 90.0)
    u0, v0, r2d, z = 17.3, 14.6, 3.7, 2.0
    mean, radius = _at_pixel(u0, v0, z, r2d, intr)
    g = rg.Gaussians.create(mean[None], np.array([radius]), np.ones((1, 3)), np.array([alpha]))
    out = rg.render.render(g, intr, rg.Pose(np.eye(3), np.zeros(3)), tile_size=tile_size)
    jj, ii = np.meshgrid(np.arange(40) + 0.5, np.arange(32) + 0.5)
    q = ((jj - u0) ** 2 + (ii - v0) ** 2) / (2 * r2d**2)
    a = alpha * np.exp(-q)
    assert np.min(np.abs(np.log(255 * a))) > 1e-4  # no pixel centre on the edge of the disc (float32 safe)
    disc = a >= 1 / 255
    ext = r2d * np.sqrt(2 * np.log(255 * alpha))
    assert disc.sum() == np.sum((jj - u0) ** 2 + (ii - v0) ** 2 <= ext**2) > 4
    sil = np.asarray(out.silhouette, np.float64)
    np.testing.assert_array_equal(sil > 0, disc)
    np.testing.assert_allclose(sil, np.where(disc, np.minimum(0.99, a), 0.0), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("alpha", OPACITIES)
def test_visibility_is_the_footprint_touching_the_image(alpha):
    """info.visible: a Gaussian off each side of the image, in line with a row or column of pixel
    centres, is visible exactly when its footprint disc (a >= 1/255) holds a pixel centre of the
    image (brute force over every pixel centre): 1% nearer than the footprint radius, visible; 1%
    farther, not.  mapping.view_mask is the same disc grown by ``margin`` pixels against the
    image's border, at margins 0 and 3.  Off a corner, visible is at least the brute-force disc."""
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    W, H, r2d, z = intr.width, intr.height, 1.6, 2.0
    ext = r2d * np.sqrt(2 * np.log(255 * alpha))  # footprint radius in pixels
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    centres = []
    for s in (0.99, 1.01):
        d = s * ext
        centres += [(0.5 - d, 12.5), (W - 0.5 + d, 7.5), (20.5, 0.5 - d), (9.5, H - 0.5 + d)]  # sides
        centres += [(0.5 - 0.75 * d, 0.5 - 0.75 * d), (W - 0.5 + 0.6 * d, H - 0.5 + 0.6 * d)]  # corners
    centres += [(20.0, 15.0)]
    uv = np.array(centres)
    means, radii = zip(*(_at_pixel(u, v, z, r2d, intr) for u, v in uv))
    g = rg.Gaussians.create(np.array(means), np.array(radii), np.zeros((len(uv), 3)), np.full(len(uv), alpha))
    pose = rg.Pose(np.eye(3), np.zeros(3))
    vis = np.asarray(info.visible(g, intr, pose))
    q = ((jj[None] - uv[:, 0, None, None]) ** 2 + (ii[None] - uv[:, 1, None, None]) ** 2) / (2 * r2d**2)
    a = alpha * np.exp(-q)
    brute = (a >= 1 / 255).any(axis=(1, 2))
    side = np.r_[[True] * 4 + [False] * 2, [True] * 4 + [False] * 2, True]
    np.testing.assert_array_equal(vis[side], brute[side])
    np.testing.assert_array_equal(brute[side], [True] * 4 + [False] * 4 + [True])
    assert np.all(vis[brute])  # corners: visible holds at least every Gaussian that draws a pixel
    for margin in (0.0, 3.0):
        for s, expected in ((0.99, True), (1.01, False)):
            d = s * (ext + margin)
            uv = np.array([(-d, 12.5), (W + d, 7.5), (20.5, -d), (9.5, H + d)])
            means, radii = zip(*(_at_pixel(u, v, z, r2d, intr) for u, v in uv))
            g = rg.Gaussians.create(np.array(means), np.array(radii), np.zeros((4, 3)), np.full(4, alpha))
            np.testing.assert_array_equal(np.asarray(mapping.view_mask(g, intr, pose, margin=margin)),
                                          [expected] * 4, err_msg=f"margin {margin}, {s}")


def test_bad_depth_is_no_measurement(frame):
    rgb, depth, pose = frame
    bad = np.asarray(depth).copy()
    bad[:5] = np.nan
    bad[5:10] = -1.0
    bad[10:12] = np.inf
    m = mapping.OnlineMapper(INTR, mapping.MapperConfig(iterations=3), capacity=256)
    upd = m.add_frame(rgb, bad, pose)
    assert upd.added == int(np.sum(np.isfinite(bad) & (bad > 0)))
    for leaf in (m.gaussians.means, m.gaussians.colors, m.gaussians.log_radii, m.gaussians.logit_opacities):
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_mismatched_shapes_fail_clearly(frame):
    rgb, depth, pose = frame
    m = mapping.OnlineMapper(INTR)
    with pytest.raises(ValueError, match="rgb has shape"):
        m.add_frame(rgb[:10], depth, pose)
    with pytest.raises(ValueError, match="depth has shape"):
        m.add_frame(rgb, depth[:, :10], pose)


def test_fast_ssim_equals_dm_pix():
    import dm_pix
    import jax

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.uniform(0, 1, (30, 41, 3)), jnp.float32)
    b = jnp.clip(a + 0.2 * jnp.asarray(rng.normal(size=a.shape), jnp.float32), 0, 1)
    assert float(mapping.ssim(a, b)) == pytest.approx(float(dm_pix.ssim(a, b)), abs=1e-5)
    ga = jax.grad(lambda x: mapping.ssim(x, b))(a)
    gb = jax.grad(lambda x: dm_pix.ssim(x, b))(a)
    np.testing.assert_allclose(ga, gb, atol=1e-6)


def test_culled_iterations_equal_full_ones():
    """Rendering only the Gaussians in view (MapperConfig.cull) changes no update: the rest draw
    nothing and get zero gradients.  Three views of a room, the later ones seeing part of the map."""
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    cfg = mapping.MapperConfig(iterations=3, densify_stride=2, keyframe_window=3)
    full = mapping.OnlineMapper(intr, cfg)
    culled = mapping.OnlineMapper(intr, dataclasses.replace(cfg, cull=True))
    for rgb, depth, pose in box_room_views(intr, (0.0, 1.6, 3.2)):
        a, b = full.add_frame(rgb, depth, pose), culled.add_frame(rgb, depth, pose)
        assert a.loss_last == pytest.approx(b.loss_last, rel=1e-6)
    kept = np.asarray(mapping.view_mask(culled.gaussians, intr, pose)).sum()
    assert 0 < kept < int(np.asarray(culled.gaussians.num_active()))  # the last view really culls
    np.testing.assert_allclose(np.asarray(full.gaussians.means), np.asarray(culled.gaussians.means), atol=1e-6)
    np.testing.assert_allclose(np.asarray(full.gaussians.colors), np.asarray(culled.gaussians.colors), atol=1e-6)


def test_round_pair_buffer_covers_every_window_view(monkeypatch):
    """The iterations' buffer is sized for the most crowded window view (MapperConfig.pair_headroom):
    nothing is left unexamined, and the map is the one a buffer large enough for anything gives."""
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    cfg = mapping.MapperConfig(iterations=4, densify_stride=2, keyframe_window=3)
    sized = mapping.OnlineMapper(intr, cfg)
    large = mapping.OnlineMapper(intr, cfg)
    monkeypatch.setattr(large, "_pair_budgets", lambda window: [1 << 16] * len(window))
    budgets, counts = [], []
    orig = sized._pair_budgets

    def spy(window):
        R, t = jnp.stack([f.pose.R for f in window]), jnp.stack([f.pose.t for f in window])
        counts.append(int(np.max(np.asarray(sized._count(sized.gaussians, R, t)))))
        budgets.append(orig(window)[0])
        return [budgets[-1]] * len(window)

    monkeypatch.setattr(sized, "_pair_budgets", spy)
    for rgb, depth, pose in box_room_views(intr, (0.0, 1.6, 3.2, 4.8)):
        a, b = sized.add_frame(rgb, depth, pose), large.add_frame(rgb, depth, pose)
        assert a.pairs_unexamined == 0 and a.loss_last == b.loss_last
    assert all(cfg.pair_headroom * c <= b < 1 << 16 for c, b in zip(counts, budgets))
    assert budgets == sorted(budgets)  # never shrinks: few compiled shapes
    for name in ("means", "colors", "log_radii", "logit_opacities"):
        np.testing.assert_array_equal(np.asarray(getattr(sized.gaussians, name)), np.asarray(getattr(large.gaussians, name)))


def test_touched_counts_the_iterations_that_reached_a_gaussian():
    """MapUpdate.touched: the Gaussians behind the camera get no gradient (0) though Adam's
    momentum still drifts them; the ones in view count up to the iterations."""
    scene = sim.make_scene("box_room")
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    cfg = mapping.MapperConfig(iterations=5, densify_stride=2, keyframe_window=1)
    m = mapping.OnlineMapper(intr, cfg)
    lo, hi = scene.bounds
    cx, cy = (lo[:2] + hi[:2]) / 2
    first = m.add_frame(*scene.render(intr, rg.camera_pose(cx, cy, 0.0, 0.5)), rg.camera_pose(cx, cy, 0.0, 0.5))
    assert np.all(first.touched[first.active] > 0) and first.touched.max() <= 5
    old = first.active.copy()
    pose = rg.camera_pose(cx, cy, np.pi, 0.5)
    upd = m.add_frame(*scene.render(intr, pose), pose)
    old = np.concatenate([old, np.zeros(len(upd.touched) - len(old), bool)])
    behind = old & ~np.asarray(mapping.view_mask(m.gaussians, intr, pose))
    assert behind.sum() > 10 and np.all(upd.touched[behind] == 0)
    drift = np.linalg.norm(upd.means_after - upd.means_before, axis=1)
    assert np.max(drift[behind]) > 0  # momentum moved them: displacement alone would call this a move
    seen = np.asarray(mapping.view_mask(m.gaussians, intr, pose)) & upd.active
    assert np.all(upd.touched[~seen] == 0) and np.mean(upd.touched[seen] > 0) > 0.9


def test_per_view_pair_buffers_equal_one_large_buffer(monkeypatch):
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    cfg = mapping.MapperConfig(iterations=3, densify_stride=2, keyframe_window=3, per_view_pairs=True)
    sized, large = mapping.OnlineMapper(intr, cfg), mapping.OnlineMapper(intr, cfg)
    monkeypatch.setattr(large, "_pair_budgets", lambda window: [1 << 16] * len(window))
    for rgb, depth, pose in box_room_views(intr, (0.0, 2.0, 4.0)):
        a, b = sized.add_frame(rgb, depth, pose), large.add_frame(rgb, depth, pose)
        assert a.pairs_unexamined == 0 and a.loss_last == b.loss_last
    np.testing.assert_array_equal(np.asarray(sized.gaussians.means), np.asarray(large.gaussians.means))


def test_mappers_share_kernels_only_when_the_step_is_the_same():
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    a = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=50, densify_stride=2, keyframe_window=3))
    b = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=10, per_view_pairs=True))
    c = mapping.OnlineMapper(intr, mapping.MapperConfig(lr_means=1e-3))
    d = mapping.OnlineMapper(rg.Intrinsics.from_fov(48, 36, 90.0), mapping.MapperConfig())
    assert a._step_jit is b._step_jit and a._step_jit is not c._step_jit and a._step_jit is not d._step_jit


def test_iterations_over_two_devices_equal_one_device():
    """MapperConfig.devices: the tiles split over two devices (conftest.py makes four) give the
    one-device updates to float rounding, and the map comes back uncommitted on the default
    device (a later program over every device, e.g. parallel's, still takes it)."""
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    cfg = mapping.MapperConfig(iterations=3, densify_stride=2, keyframe_window=3)
    one = mapping.OnlineMapper(intr, cfg)
    two = mapping.OnlineMapper(intr, dataclasses.replace(cfg, devices=2))
    for rgb, depth, pose in box_room_views(intr, (0.0, 1.6, 3.2)):
        a, b = one.add_frame(rgb, depth, pose), two.add_frame(rgb, depth, pose)
        assert a.added == b.added and a.loss_last == pytest.approx(b.loss_last, rel=1e-5)
    for name in ("means", "colors", "log_radii", "logit_opacities"):
        np.testing.assert_allclose(np.asarray(getattr(two.gaussians, name)), np.asarray(getattr(one.gaussians, name)),
                                   atol=1e-5, err_msg=name)
    for x in jax.tree_util.tree_leaves((two.gaussians, two.opt_state, two.render(pose))):
        assert not x._committed and x.sharding.device_set == {jax.devices()[0]}


def test_refine_optimises_over_the_keyframes_without_a_new_frame():
    """``refine``: a round over up to keyframe_window distinct keyframes (no densification, no new
    keyframe), which lowers the mapping loss summed over the keyframes it can draw."""
    intr = rg.Intrinsics.from_fov(48, 36, 90.0)
    cfg = mapping.MapperConfig(iterations=5, keyframe_window=2)
    m = mapping.OnlineMapper(intr, cfg, capacity=4096)
    assert m.refine() == 0 and m.frames_seen == 0  # nothing to refine yet
    for rgb, depth, pose in box_room_views(intr, (0.0, 1.2, 2.4)):
        m.add_frame(rgb, depth, pose)

    def loss():
        return sum(float(mapping.mapping_loss(m.gaussians, intr, kf, cfg)) for kf in m.keyframes)

    before, means, n = loss(), np.asarray(m.gaussians.means), int(np.asarray(m.gaussians.num_active()))
    draws = []
    real = m._rounds
    m._rounds = lambda g, o, window, *a: draws.append([id(f) for f in window]) or real(g, o, window, *a)
    for _ in range(6):
        m.refine()
    assert m.frames_seen == 3 and len(m.keyframes) == 3
    assert int(np.asarray(m.gaussians.num_active())) <= n  # pruned at most, never densified
    assert not np.array_equal(np.asarray(m.gaussians.means), means)
    assert all(len(w) == 2 and len(set(w)) == 2 for w in draws)
    assert {i for w in draws for i in w} <= {id(f) for f in m.keyframes}
    assert loss() < before


def test_sorts_staged_on_the_host_map_as_the_sorts_in_the_program():
    """``staged_sorts``: the mapper whose renders get their sorts from outside the program
    (``render.renderer.sorted_pairs``) makes the same map, frame by frame, as the one sorting in
    the program; the default stages them on a CPU (so test_culled_iterations_equal_full_ones
    covers the staged path with culled slots)."""
    cull = False
    intr = rg.Intrinsics.from_fov(48, 36, 90.0)
    maps = []
    for staged in (False, True):
        m = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=4, cull=cull, staged_sorts=staged), capacity=2048)
        assert m.staged is staged
        ups = [m.add_frame(rgb, depth, pose) for rgb, depth, pose in box_room_views(intr, (0.0, 0.9, 1.8))]
        maps.append((m, ups))
    (a, ua), (b, ub) = maps
    for x, y in zip(jax.tree_util.tree_leaves((a.gaussians, a.opt_state)), jax.tree_util.tree_leaves((b.gaussians, b.opt_state))):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert [(u.added, u.loss_last, u.pairs_unexamined) for u in ua] == [(u.added, u.loss_last, u.pairs_unexamined) for u in ub]
    np.testing.assert_array_equal(ua[-1].touched, ub[-1].touched)
    assert mapping.OnlineMapper(intr).staged == (jax.default_backend() == "cpu")
    # The staged mapper's programs call nothing back on the host (so the persistent cache keeps them).
    frame, mp = b.keyframes[-1], b.max_pairs
    sp = b._sorted_pairs(b.gaussians, frame.pose, mp)
    for lowered in (b._step_jit.lower(b.gaussians, b.opt_state, frame, None, sp, max_pairs=mp),
                    b._render_jit.lower(b.gaussians, frame.pose, max_pairs=mp, sorted_pairs=sp)):
        assert "callback" not in lowered.as_text()
    assert "callback" in a._step_jit.lower(a.gaussians, a.opt_state, frame, None, None, max_pairs=mp).as_text()
