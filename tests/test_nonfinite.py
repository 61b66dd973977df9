"""NaN and inf inputs of every kernel: what each docstring states, against NumPy brute force.

The rule: a Gaussian with a NaN or inf parameter is left out (draws nothing, no gradient, no
obstacle, no utility, no information) and the mapper prunes it; a NaN or inf query point of a
collision check collides (the safe answer); NaN colours and depths are no measurement; a pose the
mapper cannot use is a ValueError that names the problem.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rtguide_jax as rg
from rtguide_jax import info, mapping
from rtguide_jax.plan import collision
from rtguide_jax.render.reference import depth_order, render_dense, render_dense_jax
from reference import brute_utility

FIELDS = ("means", "colors", "log_radii", "logit_opacities")
IDENTITY = rg.Pose(np.eye(3), np.zeros(3))


def spoil(g: rg.Gaussians, slots, field, value):
    """``g`` with ``value`` written into one entry of ``field`` at each of ``slots``."""
    arr = np.array(getattr(g, field))
    for k in slots:
        if arr.ndim == 2:
            arr[k, k % 3] = value
        else:
            arr[k] = value
    return dataclasses.replace(g, **{field: jnp.asarray(arr)})


def without(g: rg.Gaussians, slots) -> rg.Gaussians:
    """``g`` with ``slots`` made inactive (what "left out" must equal)."""
    return dataclasses.replace(g, active=g.active.at[np.asarray(slots)].set(0.0))


BAD = [(f, v) for f in FIELDS for v in (np.nan, np.inf, -np.inf)]


# ------------------------------------------------------------------ renderer

def scene(seed=8, n=40):
    rng = np.random.default_rng(seed)
    means = rng.uniform([-2.0, -1.5, 0.5], [2.0, 1.5, 6.0], (n, 3))
    return rg.Gaussians.create(means, rng.uniform(0.05, 0.5, n), rng.uniform(0, 1, (n, 3)), rng.uniform(0.05, 0.99, n))


@pytest.mark.parametrize("field, value", BAD)
def test_render_leaves_a_nonfinite_gaussian_out_with_a_zero_gradient(field, value):
    """Every parameter, NaN, +inf and -inf (a logit of -inf, opacity 0, included): the image is bit
    for bit that of the map with those slots inactive, equals the NumPy reference of the finite
    Gaussians alone, and the spoiled slots get an exactly zero gradient, the others finite ones."""
    g = scene()
    bad_slots = [3, 17, 29]
    bad = spoil(g, bad_slots, field, value)
    intr = rg.Intrinsics.from_fov(32, 24, 80)
    out = rg.render.render(bad, intr, IDENTITY)
    ref = rg.render.render(without(g, bad_slots), intr, IDENTITY)
    for a, b in zip(out[:3], ref[:3]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    keep = np.setdiff1d(np.arange(g.capacity), bad_slots)
    c, d, s = render_dense(*(np.asarray(getattr(g, f))[keep] for f in FIELDS + ("active",)), intr, np.eye(3),
                           np.zeros(3))
    np.testing.assert_allclose(np.asarray(out.color), c, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.depth), d, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.silhouette), s, atol=1e-5)

    def loss(g):
        o = rg.render.render(g, intr, IDENTITY)
        return jnp.sum(o.color) + jnp.sum(o.depth) + jnp.sum(o.silhouette)

    grads = jax.grad(loss)(bad)
    for f in FIELDS:
        x = np.asarray(getattr(grads, f))
        assert np.all(np.isfinite(x)), f
        assert np.all(x[bad_slots] == 0.0), f
    assert np.abs(np.asarray(grads.means)[keep]).max() > 0


@pytest.mark.parametrize("where, value", [("R", np.nan), ("t", np.nan), ("t", np.inf), ("R", np.inf)])
def test_render_from_a_nonfinite_pose_sees_nothing(where, value):
    g = scene()
    R, t = np.eye(3, dtype=np.float32), np.zeros(3, np.float32)
    (R if where == "R" else t)[1 if where == "t" else (0, 2)] = value
    out = rg.render.render(g, rg.Intrinsics.from_fov(32, 24, 80), rg.Pose(R, t))
    for x in (out.color, out.depth, out.silhouette):
        assert np.all(np.asarray(x) == 0.0)


# ----------------------------------------------------------------- collision

def obstacle_map(seed, n=300):
    rng = np.random.default_rng(seed)
    means = rng.uniform([0, 0, 0], [4, 4, 1.5], (n, 3))
    return rg.Gaussians.create(means, rng.uniform(0.005, 0.15, n), np.zeros((n, 3)), np.full(n, 0.5))


def brute_counts(points, g, robot_radius, column=0.0, scale=3.0, band=0.1):
    """Hits per point (or per vertical segment up by ``column``) over the *finite* active
    Gaussians above the band, in float64: the stated rule, not the kernels' arithmetic."""
    m = np.asarray(g.means, np.float64)
    r = np.exp(np.asarray(g.log_radii, np.float64))
    finite = np.isfinite(m).all(1) & np.isfinite(np.asarray(g.colors)).all(1)
    finite &= np.isfinite(np.asarray(g.log_radii)) & np.isfinite(np.asarray(g.logit_opacities))
    with np.errstate(invalid="ignore"):
        keep = (np.asarray(g.active) > 0.5) & finite & (m[:, 2] > band)
    m, r = m[keep], r[keep]
    a = np.asarray(points, np.float64)
    dxy = np.sum((a[:, None, :2] - m[None, :, :2]) ** 2, -1)
    z = m[None, :, 2] - a[:, None, 2]
    dz = np.maximum(0.0, np.maximum(-z, z - column)) if column else z
    return np.sum(np.sqrt(dxy + dz * dz) < robot_radius + scale * r, axis=1)


@pytest.mark.parametrize("field, value", [("means", np.nan), ("means", np.inf), ("log_radii", np.inf),
                                          ("log_radii", np.nan), ("colors", np.nan), ("logit_opacities", -np.inf)])
def test_collision_leaves_nonfinite_gaussians_out(field, value):
    """Dense, 3-D grid, slab and column kernels: a Gaussian with a NaN or inf parameter (an inf
    log radius included) is no obstacle, against brute force over the rest."""
    g = obstacle_map(1)
    bad_slots = list(range(0, 300, 7))
    # Spoil Gaussians that do hit the test points, so leaving them out changes the counts.
    bad = spoil(g, bad_slots, field, value)
    rng = np.random.default_rng(2)
    pts = rng.uniform([0, 0, 0.2], [4, 4, 1.2], (200, 3)).astype(np.float32)
    expected = brute_counts(pts, bad, 0.2)
    assert np.any(expected != brute_counts(pts, g, 0.2))  # the spoiled ones did hit something
    np.testing.assert_array_equal(np.asarray(collision.hit_counts(pts, bad, 0.2)), expected)
    np.testing.assert_array_equal(np.asarray(collision.check(pts, bad, 0.2)), expected > 0)
    grid = collision.CollisionIndex.build(bad, 0.2)
    np.testing.assert_array_equal(np.asarray(grid.hit_counts(pts)), expected)
    np.testing.assert_array_equal(np.asarray(grid.check(pts)), expected > 0)
    flat = pts.copy()
    flat[:, 2] = 0.3
    slab = collision.CollisionIndex.build(bad, 0.2, heights=(0.3,), tolerance=1)
    np.testing.assert_array_equal(np.asarray(slab.hit_counts(flat)), brute_counts(flat, bad, 0.2))
    np.testing.assert_array_equal(np.asarray(slab.check(flat)), brute_counts(flat, bad, 0.2) > 1)
    col = collision.CollisionIndex.build(bad, 0.2, heights=(0.3,), column=0.7)
    np.testing.assert_array_equal(np.asarray(col.hit_counts(flat)), brute_counts(flat, bad, 0.2, column=0.7))
    np.testing.assert_array_equal(np.asarray(collision.hit_counts(flat, bad, 0.2, column=0.7)),
                                  brute_counts(flat, bad, 0.2, column=0.7))


NONFINITE_POINTS = np.array([[np.nan, 1.0, 0.3], [1.0, np.inf, 0.3], [1.0, 1.0, np.nan], [-np.inf, 2.0, 0.3],
                             [1.0, 1.0, np.inf]], np.float32)


@pytest.mark.parametrize("kernel", ["dense", "grid", "slab", "column", "dense_column"])
def test_a_nonfinite_query_point_collides(kernel):
    """A point that cannot be placed is answered with the safe answer: it collides, whatever the
    tolerance, in every kernel, jitted or not, even in a map with no obstacle at all; its hit count
    is the map's capacity; the finite points beside it get the brute-force answers; a slab index
    answers it whatever its height instead of refusing it."""
    rng = np.random.default_rng(4)
    finite = rng.uniform([0, 0, 0.3], [4, 4, 0.3], (40, 3)).astype(np.float32)
    pts = np.concatenate([finite[:20], NONFINITE_POINTS, finite[20:]])
    nonfinite = ~np.isfinite(pts).all(1)
    column = 0.7 if "column" in kernel else 0.0
    for g in (obstacle_map(3), rg.Gaussians.empty(16), without(obstacle_map(3), np.arange(300))):
        expected = brute_counts(pts[~nonfinite], g, 0.2, column)
        for tolerance in (0, 7):
            if kernel.startswith("dense"):
                counts = lambda p, g=g: collision.hit_counts(p, g, 0.2, column=column)  # noqa: E731
                check = lambda p, g=g, tol=tolerance: collision.check(p, g, 0.2, tolerance=tol,  # noqa: E731
                                                                      column=column)
            else:
                heights = None if kernel == "grid" else (0.3,)
                idx = collision.CollisionIndex.build(g, 0.2, tolerance=tolerance, heights=heights, column=column)
                counts, check = idx.hit_counts, idx.check
            for fn in (check, jax.jit(check)) if tolerance == 0 else (check,):
                hit = np.asarray(fn(jnp.asarray(pts)))
                assert np.all(hit[nonfinite])
                np.testing.assert_array_equal(hit[~nonfinite], expected > tolerance)
            c = np.asarray(counts(pts))
            assert np.all(c[nonfinite] == g.capacity)
            np.testing.assert_array_equal(c[~nonfinite], expected)


# --------------------------------------------------------------------- utility

def utility_map(n=300, seed=0):
    rng = np.random.default_rng(seed)
    means = rng.uniform([-4, -4, 0], [4, 4, 2.5], (n, 3))
    g = rg.Gaussians.create(means, np.full(n, 0.05), np.zeros((n, 3)), np.full(n, 0.5))
    return g, jnp.asarray(rng.exponential(1.0, n), jnp.float32)


@pytest.mark.parametrize("mode", ["count", "sum"])
def test_view_utility_leaves_nonfinite_gaussians_and_uncertainties_out(mode):
    """NaN means, inf radii, NaN and inf u: those Gaussians are in no class, not in the mean and
    std and count for no pose; a pose with a NaN entry gets 0.  Against a NumPy loop over the rest."""
    g, u = utility_map()
    bad = spoil(spoil(g, range(0, 300, 11), "means", np.nan), range(5, 300, 13), "log_radii", np.inf)
    u_bad = np.array(u)
    u_bad[3::17] = np.nan
    u_bad[8::19] = np.inf
    means = np.asarray(g.means, np.float64)
    keep = np.asarray(bad.valid_mask()) & (means[:, 2] > 0.1) & np.isfinite(u_bad)
    intr = rg.Intrinsics.from_fov(40, 30, 90)
    rng = np.random.default_rng(1)
    poses = rg.camera_pose(rng.uniform(-2, 2, 12), rng.uniform(-2, 2, 12), rng.uniform(-np.pi, np.pi, 12), 0.5)
    got = np.asarray(info.view_utility(bad, jnp.asarray(u_bad), intr, poses, mode=mode))
    assert np.all(np.isfinite(got))
    for p in range(12):
        expected = brute_utility(means, u_bad, keep, intr, np.asarray(poses.R[p]), np.asarray(poses.t[p]), mode)
        assert got[p] == pytest.approx(expected, rel=1e-4, abs=1e-3)
    assert np.abs(got).max() > 0
    cls = np.asarray(info.classify(jnp.asarray(u_bad), info.planning_mask(bad)))
    assert np.all(cls[~keep] == info.EXCLUDED) and np.all(cls[keep] != info.EXCLUDED)
    # Occlusion-aware: the spoiled Gaussians hide nothing and count for nothing either.
    occ = info.Occlusion()
    np.testing.assert_array_equal(
        np.asarray(info.view_utility(bad, jnp.asarray(u_bad), intr, poses, mode=mode, occlusion=occ)),
        np.asarray(info.view_utility(without(g, np.flatnonzero(~keep & (means[:, 2] > 0.1))), jnp.asarray(
            np.where(keep, u_bad, 0.0), jnp.float32), intr, poses, mode=mode, occlusion=occ)))
    nan_pose = rg.Pose(poses.R[:2].at[0, 0, 0].set(jnp.nan), poses.t[:2].at[1, 2].set(jnp.nan))
    np.testing.assert_array_equal(np.asarray(info.view_utility(g, u, intr, nan_pose, mode=mode)), [0.0, 0.0])


def test_visible_reads_a_nan_depth_as_no_measurement():
    g, _ = utility_map()
    intr = rg.Intrinsics.from_fov(40, 30, 90)
    pose = rg.camera_pose(0.0, 0.0, 0.3, 0.5)
    free = np.asarray(info.visible(g, intr, pose))
    for blank in (0.0, np.nan):
        np.testing.assert_array_equal(
            np.asarray(info.visible(g, intr, pose, depth_image=jnp.full((30, 40), blank, jnp.float32))), free)
    assert free.sum() > 5


# ----------------------------------------------------------------- information

INTR = rg.Intrinsics(20.0, 22.0, 12.3, 9.1, 24, 18)


def tiny_map(seed=0, n=9):
    rng = np.random.default_rng(seed)
    means = rng.uniform([-0.8, -0.6, 1.0], [0.8, 0.6, 3.0], (n, 3))
    return rg.Gaussians.create(means, rng.uniform(0.08, 0.3, n), rng.uniform(0, 1, (n, 3)), rng.uniform(0.3, 0.95, n))


def brute_sq_norms(g, keep):
    """diag(J^T J) by jacfwd of the dense JAX blend over the Gaussians ``keep`` only; zero elsewhere."""
    params = {f: jnp.asarray(np.asarray(getattr(g, f))[keep]) for f in FIELDS}
    order = depth_order(np.asarray(params["means"]), np.eye(3), np.zeros(3))
    jac = jax.jacfwd(lambda p: render_dense_jax(p, order, INTR, jnp.eye(3), jnp.zeros(3)))(params)
    out = {}
    for f in FIELDS:
        full = np.zeros(np.shape(getattr(g, f)))
        full[keep] = np.sum(np.asarray(jac[f]) ** 2, axis=(0, 1, 2))
        out[f] = full
    return out


def test_information_leaves_nonfinite_gaussians_and_variances_out():
    """diag(J^T J) is exactly 0 for a spoiled Gaussian and the brute force of the rest elsewhere;
    the trace leaves out NaN and inf variances (and the spoiled Gaussians); FisherRF's score leaves
    out the spoiled Gaussians and NaN entries of H_train; every answer finite."""
    g = tiny_map()
    bad = spoil(spoil(g, [1], "means", np.nan), [4], "log_radii", np.inf)
    bad = spoil(bad, [6], "logit_opacities", np.nan)
    keep = np.ones(9, bool)
    keep[[1, 4, 6]] = False
    brute = brute_sq_norms(g, keep)
    h = info.jacobian_sq_norms(bad, INTR, IDENTITY)
    for f in FIELDS:
        x = np.asarray(getattr(h, f))
        assert np.all(x[~keep] == 0.0), f
        np.testing.assert_allclose(x, brute[f], rtol=1e-4, atol=1e-6 * brute[f].max(), err_msg=f)
    rng = np.random.default_rng(0)
    var = {f: rng.uniform(0, 1, np.shape(getattr(g, f))).astype(np.float32) for f in FIELDS}
    var["means"][1] = np.nan  # a spoiled Gaussian's variance: NaN times its zero column
    var["means"][2, 0] = np.nan  # a visible Gaussian's NaN variance
    var["log_radii"][3] = np.inf  # and an inf one
    expected = sum(np.sum(np.where(np.isfinite(var[f]), var[f], 0.0) * brute[f]) for f in FIELDS)
    var_t = rg.Gaussians(**{f: jnp.asarray(v) for f, v in var.items()}, active=jnp.zeros(9))
    trace = float(info.exact_trace(bad, var_t, INTR, IDENTITY))
    assert np.isfinite(trace) and trace == pytest.approx(expected, rel=1e-4)
    est, se = info.hutchinson_trace(jax.random.PRNGKey(0), bad, var_t, INTR, IDENTITY, samples=64)
    assert np.isfinite(float(est)) and abs(float(est) - expected) <= 4 * float(se) + 1e-6

    view = rg.look_at([0.3, 0.1, -0.5], [0.0, 0.0, 2.0])
    h_train = info.add_views(None, bad, INTR, view)
    spoilt_train = dataclasses.replace(h_train, means=h_train.means.at[2, 1].set(jnp.nan))
    for ht in (h_train, spoilt_train):
        hn = {f: np.asarray(getattr(h, f), np.float64) for f in FIELDS}
        tn = {f: np.asarray(getattr(ht, f), np.float64) for f in FIELDS}
        with np.errstate(invalid="ignore"):
            terms = [hn[f] / (tn[f] + 1e-6) for f in FIELDS]
        expected = sum(np.sum(np.where(np.isfinite(r) & keep.reshape((-1,) + (1,) * (r.ndim - 1)), r, 0.0))
                       for r in terms)
        score = float(info.fisher_score(bad, ht, INTR, IDENTITY))
        assert np.isfinite(score) and score == pytest.approx(expected, rel=1e-4)


def test_information_from_a_nonfinite_pose_is_zero():
    g = tiny_map()
    var = info.variance_from_uncertainty(g, jnp.ones(9))
    pose = rg.Pose(np.eye(3), np.array([0.0, np.nan, 0.0]))
    h = info.jacobian_sq_norms(g, INTR, pose)
    for f in FIELDS:
        assert np.all(np.asarray(getattr(h, f)) == 0.0)
    assert float(info.exact_trace(g, var, INTR, pose)) == 0.0


# -------------------------------------------------------------------- mapping

def test_prune_removes_every_nonfinite_gaussian_and_no_inactive_slot():
    """Each parameter NaN, +inf or -inf: pruned (a NaN opacity or radius passes neither threshold
    test, so the finiteness rule is what catches it); an inactive slot holding the same is not."""
    g = tiny_map(n=len(BAD) + 2)
    for k, (f, v) in enumerate(BAD):
        g = spoil(g, [k], f, v)
    kill = np.asarray(mapping.prune_mask(g, mapping.MapperConfig()))
    np.testing.assert_array_equal(kill, [True] * len(BAD) + [False, False])
    kill = np.asarray(mapping.prune_mask(without(g, np.arange(len(BAD))), mapping.MapperConfig()))
    assert not kill.any()


@pytest.fixture(scope="module")
def view():
    from rtguide_jax import sim

    scene = sim.make_scene("box_room")
    intr = rg.Intrinsics.from_fov(40, 30, 90.0)
    lo, hi = scene.bounds
    pose = rg.camera_pose((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.4, 0.5)
    rgb, depth = scene.render(intr, pose)
    return intr, np.asarray(rgb, np.float32), np.asarray(depth, np.float32), pose


def test_nan_colours_are_no_measurement(view):
    """Pixels with a NaN or inf channel seed no Gaussian (the others each seed one, as SplaTAM's
    rule on an empty map says), the map stays finite, and the keyframe window's later rounds too."""
    intr, rgb, depth, pose = view
    bad = rgb.copy()
    bad[:6, :, 1] = np.nan  # whole rows, one channel
    bad[10:14, 5:9] = np.inf
    bad[20, 30, 2] = -np.inf
    no_colour = ~np.isfinite(bad).all(-1)
    m = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=5, keyframe_window=2), capacity=256)
    upd = m.add_frame(bad, depth, pose)
    assert upd.added == int(np.sum((depth > 0) & ~no_colour)) and no_colour.sum() > 200
    again = m.add_frame(bad, depth, pose)
    for leaf in (m.gaussians.means, m.gaussians.colors, m.gaussians.log_radii, m.gaussians.logit_opacities):
        assert np.all(np.isfinite(np.asarray(leaf)[np.asarray(m.gaussians.active) > 0.5]))
    assert np.isfinite(upd.loss_first) and np.isfinite(again.loss_last) and again.pruned == 0
    # Every new Gaussian sits on the back-projection of a pixel with a colour.
    cam = (upd.means_before[upd.active] - np.asarray(pose.t)) @ np.asarray(pose.R)
    j = np.floor(intr.fx * cam[:, 0] / cam[:, 2] + intr.cx).astype(int)
    i = np.floor(intr.fy * cam[:, 1] / cam[:, 2] + intr.cy).astype(int)
    assert not no_colour[np.clip(i, 0, 29), np.clip(j, 0, 39)].any()


def test_loss_fills_pixels_without_colour_with_the_render(view):
    """mapping_loss on a frame with NaN colours equals the loss, in NumPy and dm_pix's SSIM, whose
    target at those pixels is the render; a Gaussian drawn only where there is neither colour nor
    depth gets an exactly zero gradient, and a Gaussian elsewhere does not."""
    import dm_pix

    intr, rgb, depth, pose = view
    rng = np.random.default_rng(0)
    cam = np.stack([rng.uniform(-1, 1, 60), rng.uniform(-0.7, 0.7, 60), rng.uniform(1.5, 3, 60)], -1)
    cam[0] = [-0.95 * 2.0, -0.6 * 2.0, 2.0]  # a Gaussian seen in the top-left corner only
    means = np.asarray(pose.R) @ cam.T
    means = means.T + np.asarray(pose.t)
    radii = np.full(60, 0.08)
    radii[0] = 0.1  # 1 pixel at 2 m: its footprint (3.3 pixels) lies inside the blank corner
    g = rg.Gaussians.create(means, radii, rng.uniform(0, 1, (60, 3)), np.full(60, 0.8))
    bad, dep = rgb.copy(), depth.copy()
    bad[:9, :12] = np.nan
    dep[:9, :12] = 0.0
    frame = mapping.Frame(jnp.asarray(bad), jnp.asarray(dep), pose)
    cfg = mapping.MapperConfig()
    out = rg.render.render(g, intr, pose, tile_capacity=cfg.tile_capacity, chunk=cfg.chunk)
    col = np.asarray(out.color)
    assert col[:9, :12].max() > 0.05  # the render there is no black: filling it matters
    target = np.where(np.isnan(bad), col, bad)
    valid = dep > 0
    expected = (np.sum(np.abs(np.asarray(out.depth) - dep)[valid]) / valid.sum()
                + 0.4 * np.mean(np.abs(col - target)) + 0.1 * (1.0 - float(dm_pix.ssim(col, jnp.asarray(target)))))
    loss = float(mapping.mapping_loss(g, intr, frame, cfg))
    assert loss == pytest.approx(expected, rel=1e-5)
    grads = jax.grad(lambda g: mapping.mapping_loss(g, intr, frame, cfg))(g)
    for f in FIELDS:
        x = np.asarray(getattr(grads, f))
        assert np.all(np.isfinite(x)) and np.all(x[0] == 0.0), f
    assert np.abs(np.asarray(grads.means)[1:]).max() > 0 and np.abs(np.asarray(grads.colors)[1:]).max() > 0
    # With the colour measured there, the corner Gaussian does get a gradient.
    seen = jax.grad(lambda g: mapping.mapping_loss(g, intr, frame._replace(rgb=jnp.asarray(rgb)), cfg))(g)
    assert np.abs(np.asarray(seen.colors)[0]).max() > 0


def rotation(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


@pytest.mark.parametrize("R, t, message", [
    (np.full((3, 3), np.nan), np.zeros(3), "pose is not finite: R"),
    (np.eye(3), np.array([0.0, np.inf, 0.0]), "pose is not finite: t"),
    (np.eye(3), np.array([np.nan, 0.0, 0.0]), "pose is not finite: t"),
    (rotation(0.3) * (1 + 1.2e-4), np.zeros(3), "not orthonormal"),  # |R^T R - I| = 2.4e-4
    (rotation(0.3) @ np.array([[1, 0.001, 0], [0, 1, 0], [0, 0, 1]]), np.zeros(3), "not orthonormal"),
    (rotation(0.3) @ np.diag([1.0, 1.0, -1.0]), np.zeros(3), "det R"),
    (-np.eye(3), np.zeros(3), "det R"),
    (np.eye(3)[:2], np.zeros(3), "R \\(3, 3\\)"),
])
def test_add_frame_refuses_a_pose_it_cannot_use(view, R, t, message):
    intr, rgb, depth, pose = view
    m = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=1), capacity=256)
    with pytest.raises(ValueError, match=message):
        m.add_frame(rgb, depth, rg.Pose(np.asarray(R, np.float32), np.asarray(t, np.float32)))
    assert m.frames_seen == 0 and not m.keyframes and int(m.gaussians.num_active()) == 0


def test_add_frame_takes_a_rotation_within_the_tolerance(view):
    """|R^T R - I| = 4e-5 < 1e-4 (float32 poses are ~1e-7 off): accepted."""
    intr, rgb, depth, _ = view
    m = mapping.OnlineMapper(intr, mapping.MapperConfig(iterations=1), capacity=256)
    R = rotation(0.3) @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]) * (1 + 2e-5)
    assert 1e-5 < np.abs(R.T @ R - np.eye(3)).max() < mapping.ORTHONORMAL_TOLERANCE
    m.add_frame(rgb, depth, rg.Pose(np.asarray(R, np.float32), np.array([1.0, 1.0, 0.5], np.float32)))
    assert m.frames_seen == 1
