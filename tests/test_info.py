"""Information metrics against brute force: jacfwd of a dense renderer, NumPy loops."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rtguide_jax as rg
from rtguide_jax import info
from reference import brute_sq_norms, brute_utility

FIELDS = ("means", "colors", "log_radii", "logit_opacities")


def tiny_map(seed=0, n=7):
    rng = np.random.default_rng(seed)
    means = rng.uniform([-0.8, -0.6, 1.0], [0.8, 0.6, 3.0], (n, 3))
    return rg.Gaussians.create(means, rng.uniform(0.08, 0.3, n), rng.uniform(0, 1, (n, 3)), rng.uniform(0.3, 0.95, n))


INTR = rg.Intrinsics(20.0, 22.0, 12.3, 9.1, 24, 18)
IDENT = rg.Pose(np.eye(3), np.zeros(3))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobian_sq_norms_equal_brute_force(seed):
    g = tiny_map(seed)
    exact = info.jacobian_sq_norms(g, INTR, IDENT)
    brute = brute_sq_norms(g, INTR, IDENT)
    for f in FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(exact, f)), brute[f], rtol=1e-4, atol=1e-6 * brute[f].max(), err_msg=f)
    assert brute["means"].max() > 0


def test_exact_trace_and_fisher_equal_brute_force():
    g = tiny_map(3)
    rng = np.random.default_rng(0)
    var = rg.Gaussians(**{f: jnp.asarray(rng.uniform(0, 1, np.shape(getattr(g, f))), jnp.float32) for f in FIELDS},
                       active=jnp.zeros(7))
    brute = brute_sq_norms(g, INTR, IDENT)
    expected = sum(np.sum(np.asarray(getattr(var, f)) * brute[f]) for f in FIELDS)
    assert float(info.exact_trace(g, var, INTR, IDENT)) == pytest.approx(expected, rel=1e-4)
    # FisherRF: H_train from two other views.
    views = [rg.look_at([0.3, 0.1, -0.5], [0.0, 0.0, 2.0]), rg.look_at([-0.4, 0.2, -0.2], [0.1, 0.0, 2.0])]
    h_train = None
    for p in views:
        h_train = info.add_views(h_train, g, INTR, p)
    train = {f: sum(brute_sq_norms(g, INTR, p)[f] for p in views) for f in FIELDS}
    expected = sum(np.sum(brute[f] / (train[f] + 1e-6)) for f in FIELDS)
    assert float(info.fisher_score(g, h_train, INTR, IDENT)) == pytest.approx(expected, rel=1e-3)


def test_hutchinson_is_unbiased_and_converges():
    g = tiny_map(4)
    var = info.variance_from_uncertainty(g, jnp.linspace(0.1, 1.0, 7))
    exact = float(info.exact_trace(g, var, INTR, IDENT))
    errs = []
    for s, key in zip([8, 128, 2048], jax.random.split(jax.random.PRNGKey(0), 3)):
        est, se = info.hutchinson_trace(key, g, var, INTR, IDENT, samples=s)
        assert abs(float(est) - exact) <= 3 * float(se) + 1e-6
        errs.append(float(se))
    assert errs[0] > errs[1] > errs[2]


def test_nonzero_jacobian_columns_are_visible():
    g = tiny_map(5, n=30)
    g = dataclasses.replace(g, means=g.means * jnp.array([3.0, 3.0, 1.0]))  # some off screen
    sq = info.jacobian_sq_norms(g, INTR, IDENT)
    col = np.sum(np.asarray(sq.means), 1) + np.asarray(sq.logit_opacities)
    vis = np.asarray(info.visible(g, INTR, IDENT))
    assert np.all(vis[col > 0]) and (col > 0).sum() > 3 and (~vis).sum() > 3


def test_view_utility_equals_numpy_loop():
    rng = np.random.default_rng(0)
    n = 400
    means = rng.uniform([-4, -4, 0], [4, 4, 2.5], (n, 3))
    g = rg.Gaussians.create(means, np.full(n, 0.05), np.zeros((n, 3)), np.full(n, 0.5))
    u = jnp.asarray(rng.exponential(1.0, n), jnp.float32)
    intr = rg.Intrinsics.from_fov(40, 30, 90)
    xs, ys, th = rng.uniform(-2, 2, 25), rng.uniform(-2, 2, 25), rng.uniform(-np.pi, np.pi, 25)
    poses = rg.camera_pose(xs, ys, th, 0.5)
    got = np.asarray(info.view_utility(g, u, intr, poses))
    got_sum = np.asarray(info.view_utility(g, u, intr, poses, mode="sum"))
    un = np.asarray(u)
    keep = means[:, 2] > 0.1
    for p in range(25):
        R, t = np.asarray(poses.R[p]), np.asarray(poses.t[p])
        assert got[p] == pytest.approx(brute_utility(means, un, keep, intr, R, t, "count"), abs=1e-3)
        assert got_sum[p] == pytest.approx(brute_utility(means, un, keep, intr, R, t, "sum"), rel=1e-4, abs=1e-4)


def test_classes_follow_their_definition():
    u = jnp.array([0.0, 1.0, 2.0, 3.0, 4.0, 100.0])
    mask = jnp.array([True, True, True, True, True, False])
    cls = np.asarray(info.classify(u, mask))
    # mean 2, std sqrt(2) over the first five: H above 2.707, L below 1.293.
    np.testing.assert_array_equal(cls, [info.LOW, info.LOW, info.OTHER, info.HIGH, info.HIGH, info.EXCLUDED])


def test_uncertainty_bookkeeping():
    st = info.init_uncertainty(4)
    before = np.zeros((6, 3))
    after = before.copy()
    after[0, 0] = 0.3
    after[1, 1] = 0.1
    active = np.array([1, 1, 1, 0, 1, 1], np.float32)
    st = info.update_uncertainty(st, before, after, active)  # grows to 6 slots
    v = np.asarray(st.value)
    assert v[0] == pytest.approx(0.3) and v[1] == pytest.approx(0.1)
    assert v[2] == pytest.approx(0.2) and v[3] == 0.0  # new and still: mean of the movers; free: 0
    st = info.update_uncertainty(st, after, after, active)  # nothing moves: everyone keeps its value
    np.testing.assert_allclose(np.asarray(st.value), v, atol=1e-7)
    sq = info.update_uncertainty(info.init_uncertainty(6), before, after, active, kind="sq")
    assert float(sq.value[0]) == pytest.approx(0.09)
    with pytest.raises(ValueError):
        info.update_uncertainty(st, before, after, active, kind="cube")
    with pytest.raises(ValueError):
        info.update_uncertainty(st, before, after, active, fresh="max")


def test_birth_round_not_recorded_with_fresh_mean():
    # Round 1: slots 0-2 are born; slot 0 moves 0.3, slot 1 0.1, slot 2 stays.  With nothing older,
    # every newborn starts at the movers' mean (0.2).
    before = np.zeros((5, 3))
    after = before.copy()
    after[0, 0], after[1, 1] = 0.3, 0.1
    active = np.array([1, 1, 1, 0, 0], bool)
    st = info.update_uncertainty(info.init_uncertainty(5), before, after, active, fresh="mean")
    np.testing.assert_allclose(np.asarray(st.value), [0.2, 0.2, 0.2, 0, 0], atol=1e-7)
    # Round 2: slots 3, 4 are born and move 0.9 and 0.5; old slot 0 moves 0.4, slot 1 0.2, slot 2
    # stays (keeps 0.2).  The newborns get the mean of the old movers (0.3), not their own.
    after2 = after.copy()
    after2[0, 0] += 0.4
    after2[1, 1] += 0.2
    after2[3, 2], after2[4, 2] = 0.9, 0.5
    active = np.ones(5, bool)
    st = info.update_uncertainty(st, after, after2, active, fresh="mean")
    np.testing.assert_allclose(np.asarray(st.value), [0.4, 0.2, 0.2, 0.3, 0.3], atol=1e-6)
    # The default records the birth round like any other.
    d = info.update_uncertainty(info.init_uncertainty(5), before, after, np.array([1, 1, 1, 0, 0], bool))
    d = info.update_uncertainty(d, after, after2, active)
    np.testing.assert_allclose(np.asarray(d.value), [0.4, 0.2, 0.2, 0.9, 0.5], atol=1e-6)


def test_touched_rule_keeps_drifted_values_and_per_step_divides():
    # Round 1 (all born): slot 0 moves 0.4 over 4 touched iterations, slot 1 0.3 over 1, slot 2
    # drifts 0.05 without a gradient (momentum), slot 3 is untouched and still.
    before = np.zeros((4, 3))
    r1 = before.copy()
    r1[0, 0], r1[1, 1], r1[2, 2] = 0.4, 0.3, 0.05
    active = np.ones(4, bool)
    touched = np.array([4, 1, 0, 0])
    plain = info.update_uncertainty(info.init_uncertainty(4), before, r1, active)
    np.testing.assert_allclose(np.asarray(plain.value), [0.4, 0.3, 0.05, 0.25], atol=1e-6)  # born still: mean
    st = info.update_uncertainty(info.init_uncertainty(4), before, r1, active, touched=touched)
    np.testing.assert_allclose(np.asarray(st.value), [0.4, 0.3, 0.35, 0.35], atol=1e-6)  # drift is not a move
    per = info.update_uncertainty(info.init_uncertainty(4), before, r1, active, touched=touched, per_step=True)
    np.testing.assert_allclose(np.asarray(per.value), [0.1, 0.3, 0.2, 0.2], atol=1e-6)
    # Round 2: slot 0 is untouched but drifts 0.02: it keeps 0.1; slot 1 moves 0.6 in 3 iterations.
    r2 = r1.copy()
    r2[0, 0] += 0.02
    r2[1, 1] += 0.6
    per = info.update_uncertainty(per, r1, r2, active, touched=np.array([0, 3, 0, 0]), per_step=True)
    np.testing.assert_allclose(np.asarray(per.value), [0.1, 0.2, 0.2, 0.2], atol=1e-6)
    sq = info.update_uncertainty(info.init_uncertainty(4), before, r1, active, kind="sq", touched=touched,
                                 per_step=True)
    np.testing.assert_allclose(np.asarray(sq.value)[:2], [0.01, 0.09], atol=1e-6)
    with pytest.raises(ValueError, match="touched"):
        info.update_uncertainty(info.init_uncertainty(4), before, r1, active, per_step=True)


def numpy_occluded_utility(means, radii, un, keep, intr, R, t, cell, tol, lam=1.0):
    """A loop over Gaussians: footprint visibility, then the centres' z-buffer test."""
    m, s = un[keep].mean(), un[keep].std()
    rows = []
    for k in range(len(means)):
        pc = R.T @ (means[k] - t)
        if pc[2] <= 0.01 or pc[2] > 5.0:
            continue
        uu, vv = intr.fx * pc[0] / pc[2] + intr.cx, intr.fy * pc[1] / pc[2] + intr.cy
        e = np.sqrt(2 * np.log(255 * 0.5)) * radii[k] / pc[2]
        if not (uu + e * intr.fx >= 0.5 and uu - e * intr.fx <= intr.width - 0.5 and vv + e * intr.fy >= 0.5
                and vv - e * intr.fy <= intr.height - 0.5):
            continue
        on = 0 <= uu < intr.width and 0 <= vv < intr.height
        rows.append((k, pc[2], on, (int(vv // cell), int(uu // cell)) if on else None))
    zbuf = {}
    for k, d, on, b in rows:
        if on and keep[k]:
            zbuf[b] = min(zbuf.get(b, np.inf), d)
    xi = 0.0
    for k, d, on, b in rows:
        if not keep[k] or (on and d > zbuf.get(b, np.inf) + tol):
            continue
        xi += (un[k] > m + 0.5 * s) - lam * (un[k] < m - 0.5 * s)
    return xi


def test_occlusion_aware_utility_equals_numpy_loop_and_hides_what_is_behind():
    rng = np.random.default_rng(3)
    n = 500
    means = rng.uniform([-4, -4, 0], [4, 4, 2.5], (n, 3))
    radii = rng.uniform(0.02, 0.1, n)
    g = rg.Gaussians.create(means, radii, np.zeros((n, 3)), np.full(n, 0.5))
    u = rng.exponential(1.0, n).astype(np.float32)
    intr = rg.Intrinsics.from_fov(40, 30, 90)
    poses = rg.camera_pose(rng.uniform(-2, 2, 12), rng.uniform(-2, 2, 12), rng.uniform(-np.pi, np.pi, 12), 0.5)
    occ = info.Occlusion(cell=8, tolerance=0.2)
    got = np.asarray(info.view_utility(g, u, intr, poses, occlusion=occ))
    keep = means[:, 2] > 0.1
    for p in range(12):
        ref = numpy_occluded_utility(means, radii, u, keep, intr, np.asarray(poses.R[p]), np.asarray(poses.t[p]), 8, 0.2)
        assert got[p] == pytest.approx(ref, abs=1e-3)
    # A wall of low-uncertainty Gaussians 1 m ahead hides a cluster of high ones 3 m ahead.
    ys, zs = np.meshgrid(np.linspace(-1.5, 1.5, 40), np.linspace(-0.5, 1.5, 30))
    wall = np.stack([np.full(ys.size, 1.0), ys.ravel(), 0.5 + zs.ravel()], 1)
    behind = np.stack([np.full(50, 3.0), rng.uniform(-0.5, 0.5, 50), rng.uniform(0.3, 0.7, 50)], 1)
    pts = np.concatenate([wall, behind])
    g2 = rg.Gaussians.create(pts, np.full(len(pts), 0.03), np.zeros((len(pts), 3)), np.full(len(pts), 0.5))
    u2 = np.concatenate([np.full(len(wall), 0.1), np.full(50, 5.0)]).astype(np.float32)
    pose = rg.camera_pose(0.0, 0.0, 0.0, 0.5)
    plain = float(info.view_utility(g2, u2, intr, pose)[0])
    hidden = float(info.view_utility(g2, u2, intr, pose, occlusion=occ)[0])
    assert plain >= 40 and hidden <= 0  # the high ones count only when occlusion is ignored
