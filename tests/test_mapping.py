import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rtguide_jax as rg
from rtguide_jax import mapping, metrics, sim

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
    # 50 iterations per frame (the view-selection setting); 30 gave 29.6 dB on this view of the
    # apartment0 of session 7 (doorway clearance rule: other furniture, another test pose).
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
    assert a._step is b._step and a._step is not c._step and a._step is not d._step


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
