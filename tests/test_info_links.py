"""The chain from eq. 9 to eq. 10 (info.link_scores), each link against its own brute force.

Links 1-3 against jacfwd of the dense reference renderer (its Jacobian J, its 0/1 pattern B,
its nonzero columns); links 4-5 against NumPy loops over the Gaussians.  One tiny scene in the
world frame (z up, camera at 0.5 m), a few Gaussians below the ground band (left out of every
link), one off the image, one opaque enough to be clamped at a = 0.99 near its centre.
"""

import jax
import numpy as np
import pytest

import rtguide_jax as rg
from rtguide_jax import info
from rtguide_jax.render.reference import depth_order, render_dense_jax

INTR = rg.Intrinsics(20.0, 22.0, 12.3, 9.1, 24, 18)
# Small tile lists and chunks: the same answers, a quicker compile.
SETTINGS = info.LinkSettings(chunk=4, tile_capacity=16)
FIELDS = ("means", "colors", "log_radii", "logit_opacities")


def scene():
    rng = np.random.default_rng(7)
    n = 10
    means = np.stack([rng.uniform(1.0, 3.0, n), rng.uniform(-0.8, 0.8, n), rng.uniform(0.15, 1.0, n)], 1)
    means[1, 2] = means[2, 2] = 0.05  # in the ground band: no link counts them
    means[3] = [1.5, 3.0, 0.5]  # far off the image at every pose
    means[0] = [1.2, 0.0, 0.5]  # large and opaque: clamped near its centre
    radii = rng.uniform(0.08, 0.3, n)
    radii[0] = 0.3
    opacities = rng.uniform(0.3, 0.95, n)
    opacities[0] = 0.998
    g = rg.Gaussians.create(means, radii, rng.uniform(0.05, 1.0, (n, 3)), opacities)
    u = rng.uniform(0.1, 1.0, n).astype(np.float32)
    poses = rg.camera_pose(np.array([0.0, 0.2, -0.3]), np.array([0.0, 0.1, -0.2]), np.array([0.1, -0.3, 0.25]), 0.5)
    return g, u, poses


@pytest.fixture(scope="module")
def computed():
    g, u, poses = scene()
    both = info.link_scores(g, u, INTR, poses, settings=SETTINGS, kinds=("l2", "sq"))  # one pass, two Vars
    scores = {k: np.asarray(v) for k, v in both["l2"].items()}
    scores.update({f"{k}_sq": np.asarray(v) for k, v in both["sq"].items()})
    kw = dict(tile_size=8, tile_capacity=16, max_pairs=4096, chunk=4, near=0.01)

    @jax.jit
    def columns(R, t):  # per pose: diag(J^T J) of the means, used and unclamped pixels, J's entries
        pose = rg.Pose(R, t)
        used, unclamped, missing = info.footprint_counts_kernel(g, INTR, pose, **kw)
        sq, missing_j = info.jacobian_sq_norms_kernel(g, INTR, pose, **kw)
        return (jax.numpy.sum(sq.means, -1), used, unclamped, info.pattern_entries(used, unclamped, pose),
                missing + missing_j)

    cols = [np.asarray(c) for c in jax.vmap(columns)(poses.R, poses.t)]
    assert not cols[-1].any()
    jacs = []
    for p in range(poses.R.shape[0]):
        pose = rg.Pose(poses.R[p], poses.t[p])
        params = {f: getattr(g, f) for f in FIELDS}
        order = depth_order(g.means, pose.R, pose.t)
        jac = jax.jacfwd(lambda m: render_dense_jax(dict(params, means=m), order, INTR, pose.R, pose.t))(g.means)
        jacs.append(np.asarray(jac, np.float64))  # (H, W, 4, N, 3): d(r, g, b, D) / d mean
    return g, u, poses, scores, jacs, cols


def brute_var(g, u, kind="l2"):
    """Var of each mean coordinate in NumPy: u (or u^2) above the ground band, 0 below."""
    v = np.asarray(u, np.float64) ** (2 if kind == "sq" else 1)
    return np.where(np.asarray(g.means)[:, 2] > 0.1, v, 0.0)


def test_links_1_to_3_equal_the_dense_jacobian(computed):
    g, u, poses, scores, jacs, _ = computed
    var = brute_var(g, u)
    for p, J in enumerate(jacs):
        exact = np.sum(var[:, None] * np.sum(J**2, axis=(0, 1, 2)))  # Tr(J Var J^T), Var diagonal
        B = J != 0
        sparsity = np.sum(var[:, None] * np.sum(B, axis=(0, 1, 2)))  # Tr(B Var B^T)
        column = np.any(B, axis=(0, 1, 2, 4))
        assert scores["exact"][p] == pytest.approx(exact, rel=1e-4)
        var_sq = brute_var(g, u, "sq")
        assert scores["exact_sq"][p] == pytest.approx(np.sum(var_sq[:, None] * np.sum(J**2, axis=(0, 1, 2))), rel=1e-4)
        assert scores["sparsity_sq"][p] == pytest.approx(np.sum(var_sq[:, None] * np.sum(B, axis=(0, 1, 2))), rel=1e-6)
        assert scores["sparsity"][p] == pytest.approx(sparsity, rel=1e-6)
        assert scores["visible_sum"][p] == pytest.approx(3 * np.sum(var[column]), rel=1e-6)
        assert exact > 0 and column.sum() >= 4 and not column[3]


def test_the_clamped_gaussian_has_depth_rows_only_where_clamped(computed):
    # The sparsity count distinguishes clamped contributions: the opaque Gaussian 0 reaches
    # pixels where its colour rows vanish (a = 0.99 there); the brute-force B above agrees, so
    # the count is of J's entries, not of the footprint's pixels x 12.
    g, _, poses, _, jacs, (_, used, unclamped, _, _) = computed
    for p, J in enumerate(jacs):
        colour_zero = np.all(J[:, :, :3, 0, :] == 0, axis=(2, 3)) & np.any(J[:, :, 3, 0, :] != 0, axis=-1)
        assert used[p, 0] - unclamped[p, 0] == colour_zero.sum()
        np.testing.assert_array_equal(used[p], np.any(J != 0, axis=(2, 4)).sum((0, 1)))
    assert np.all(used[:, 0] - unclamped[:, 0] > 0)


def test_links_1_and_2_agree_where_j_is_its_own_pattern(computed):
    # The law between links 1 and 2: Tr(J Var J^T) = Tr(B Var' B^T) with Var' = Var diag(J^T J) /
    # diag(B^T B), column by column; so the two agree exactly where every nonzero entry of J is
    # +-1 (J = B up to sign) and differ by each column's mean squared entry elsewhere.  Checked
    # on the library's two kernels: their columns' supports must coincide for it to hold.
    g, u, poses, scores, _, cols = computed
    var = np.asarray(info.link_variance(g, u, SETTINGS), np.float64)
    for p in range(poses.R.shape[0]):
        s, nnz = cols[0][p].astype(np.float64), cols[3][p].astype(np.float64)
        np.testing.assert_array_equal(s > 0, nnz > 0)
        reweighted = np.where(nnz > 0, var * s / np.maximum(nnz, 1), 0.0)
        assert np.sum(reweighted * nnz) == pytest.approx(scores["exact"][p], rel=1e-5)
        assert np.sum(var * nnz) == pytest.approx(scores["sparsity"][p], rel=1e-6)
    # And on a J that is its own pattern, the two brute-force traces are one number.
    rng = np.random.default_rng(0)
    J = np.where(rng.uniform(size=(40, 6)) < 0.3, rng.choice([-1.0, 1.0], size=(40, 6)), 0.0)
    var = rng.uniform(size=6)
    assert np.trace(J @ np.diag(var) @ J.T) == pytest.approx(np.trace((J != 0) @ np.diag(var) @ (J != 0).T))


def numpy_visible(means, radii, alphas, intr, R, t, max_range=5.0):
    """Per Gaussian: (in the paper's v(x, g), its centre's pixel block of 8 or None, depth)."""
    rows = []
    for k in range(len(means)):
        pc = R.T @ (means[k] - t)
        if pc[2] <= 0.01 or pc[2] > max_range or alphas[k] <= 1 / 255:
            rows.append((False, None, pc[2]))
            continue
        uu, vv = intr.fx * pc[0] / pc[2] + intr.cx, intr.fy * pc[1] / pc[2] + intr.cy
        e = np.sqrt(2 * np.log(255 * alphas[k])) * radii[k] / pc[2]
        vis = (uu + e * intr.fx >= 0.5 and uu - e * intr.fx <= intr.width - 0.5 and vv + e * intr.fy >= 0.5
               and vv - e * intr.fy <= intr.height - 0.5)
        on = vis and 0 <= uu < intr.width and 0 <= vv < intr.height
        rows.append((vis, (int(vv // 8), int(uu // 8)) if on else None, pc[2]))
    return rows


def numpy_eq10(rows, u, keep, occluded, tol=0.2):
    m, s = u[keep].mean(), u[keep].std()
    zbuf = {}
    for k, (vis, block, d) in enumerate(rows):
        if keep[k] and block is not None:
            zbuf[block] = min(zbuf.get(block, np.inf), d)
    xi = 0.0
    for k, (vis, block, d) in enumerate(rows):
        if not vis or not keep[k] or (occluded and block is not None and d > zbuf[block] + tol):
            continue
        xi += float(u[k] > m + 0.5 * s) - float(u[k] < m - 0.5 * s)
    return xi


def test_links_4_and_5_equal_numpy_loops(computed):
    g, u, poses, scores, _, cols = computed
    means, radii = np.asarray(g.means, np.float64), np.asarray(g.radii, np.float64)
    alphas = np.asarray(jax.nn.sigmoid(g.logit_opacities), np.float64)
    keep = means[:, 2] > 0.1
    var = brute_var(g, u)
    for p in range(poses.R.shape[0]):
        rows = numpy_visible(means, radii, alphas, INTR, np.asarray(poses.R[p], np.float64), np.asarray(poses.t[p]))
        vis = np.array([r[0] for r in rows])
        assert scores["paper_visible_sum"][p] == pytest.approx(3 * np.sum(var[vis]), rel=1e-6)
        assert scores["eq10"][p] == numpy_eq10(rows, u.astype(np.float64), keep, False)
        assert scores["eq10_occluded"][p] == numpy_eq10(rows, u.astype(np.float64), keep, True)


def test_single_links_sq_variant_and_no_retrace(computed):
    g, u, poses, scores, _, cols = computed
    for link in ("paper_visible_sum", "eq10", "eq10_occluded"):
        np.testing.assert_allclose(np.asarray(info.single_link(g, u, INTR, poses, link, settings=SETTINGS)),
                                   scores[link], rtol=1e-6)
    sq = info.LinkSettings(kind="sq", chunk=4, tile_capacity=16)
    means = np.asarray(g.means, np.float64)
    alphas = np.asarray(jax.nn.sigmoid(g.logit_opacities), np.float64)
    got = np.asarray(info.single_link(g, u, INTR, poses, "eq10", settings=sq))
    for p in range(poses.R.shape[0]):
        rows = numpy_visible(means, np.asarray(g.radii, np.float64), alphas, INTR, np.asarray(poses.R[p], np.float64),
                             np.asarray(poses.t[p]))
        assert got[p] == numpy_eq10(rows, u.astype(np.float64) ** 2, means[:, 2] > 0.1, False) == scores["eq10_sq"][p]
    np.testing.assert_allclose(np.asarray(info.link_variance(g, u, sq)), brute_var(g, u, "sq"), rtol=1e-6)
    # Another u and other poses of the same shapes reuse the compiled kernel.
    before = info.links_kernel._cache_size()
    other = rg.camera_pose(np.array([0.1, 0.0, -0.1]), np.zeros(3), np.array([0.0, 0.2, -0.2]), 0.5)
    again = info.link_scores(g, u[::-1].copy(), INTR, other, settings=SETTINGS, kinds=("l2", "sq"))["l2"]
    assert info.links_kernel._cache_size() == before
    assert np.all(np.isfinite(np.asarray(again["exact"])))
    with pytest.raises(ValueError, match="link"):
        info.single_link(g, u, INTR, poses, "fisher", settings=SETTINGS)
