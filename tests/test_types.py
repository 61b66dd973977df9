import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rtguide_jax as rg


def test_create_roundtrips_activated_values():
    rng = np.random.default_rng(0)
    means, radii = rng.normal(size=(5, 3)), rng.uniform(0.01, 1, 5)
    colors, opac = rng.uniform(0, 1, (5, 3)), rng.uniform(0.01, 0.99, 5)
    g = rg.Gaussians.create(means, radii, colors, opac)
    np.testing.assert_allclose(g.radii, radii, rtol=1e-5)
    np.testing.assert_allclose(g.opacities, opac, rtol=1e-5)
    assert g.means.dtype == jnp.float32 and int(g.num_active()) == 5


@given(st.integers(0, 5000))
def test_capacity_bucket_is_smallest_power_of_two(n):
    c = rg.capacity_bucket(n, minimum=1)
    assert c >= max(n, 1) and c & (c - 1) == 0 and (c == 1 or c // 2 < max(n, 1))


def test_append_grows_in_powers_of_two_and_keeps_slots():
    g = rg.Gaussians.create(np.zeros((3, 3)), np.ones(3), np.zeros((3, 3)), np.full(3, 0.5), capacity=4)
    extra = rg.Gaussians.create(np.ones((300, 3)), np.ones(300), np.ones((300, 3)), np.full(300, 0.5))
    g2 = g.append(extra)
    assert g2.capacity == 512 and int(g2.num_active()) == 303
    np.testing.assert_array_equal(g2.means[:3], g.means[:3])
    with pytest.raises(ValueError):
        g2.with_capacity(8)


@settings(deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-np.pi, np.pi), st.floats(0.1, 2.0))
def test_camera_pose_is_a_rotation_looking_along_theta(x, y, theta, h):
    p = rg.camera_pose(x, y, theta, h)
    R = np.asarray(p.R)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(R[:, 2], [np.cos(theta), np.sin(theta), 0], atol=1e-5)  # forward
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-6)  # image down is world down
    np.testing.assert_allclose(p.t, [x, y, h], atol=1e-5)


def test_look_at_puts_target_on_the_optical_axis():
    pose = rg.look_at([1.0, 2.0, 0.5], [4.0, -1.0, 1.5])
    p_cam = np.asarray(pose.to_camera(jnp.array([4.0, -1.0, 1.5])))
    np.testing.assert_allclose(p_cam[:2], 0.0, atol=1e-5)
    assert p_cam[2] > 0
    back = pose.to_world(pose.to_camera(jnp.array([0.3, 0.2, 0.1])))
    np.testing.assert_allclose(back, [0.3, 0.2, 0.1], atol=1e-5)
    ident = pose.compose(pose.inverse())
    np.testing.assert_allclose(ident.R, np.eye(3), atol=1e-5)


@pytest.mark.parametrize("lead", [(), (7,), (2, 5)])
def test_pose_transforms_equal_the_matrix_products(lead):
    """to_camera / to_world (written-out multiply-adds) against NumPy's (p - t) R and p R^T + t,
    for any leading dimensions, under vmap over poses, and with batched rotations."""
    import jax

    rng = np.random.default_rng(3)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0].astype(np.float32)
    t = rng.normal(size=3).astype(np.float32)
    p = rng.normal(size=lead + (3,)).astype(np.float32)
    pose = rg.Pose(R, t)
    np.testing.assert_allclose(pose.to_camera(jnp.asarray(p)), (p - t) @ R, atol=1e-5)
    np.testing.assert_allclose(pose.to_world(jnp.asarray(p)), p @ R.T + t, atol=1e-5)
    Rs = np.linalg.qr(rng.normal(size=(4, 3, 3)))[0].astype(np.float32)
    ts = rng.normal(size=(4, 3)).astype(np.float32)
    pts = rng.normal(size=(6, 3)).astype(np.float32)
    got = jax.vmap(lambda R, t: rg.Pose(R, t).to_camera(jnp.asarray(pts)))(jnp.asarray(Rs), jnp.asarray(ts))
    np.testing.assert_allclose(got, np.stack([(pts - ts[i]) @ Rs[i] for i in range(4)]), atol=1e-5)
    # Batched rotations (R (4, 3, 3), points (4, 6, 3)) keep the matrix product.
    batched = rg.Pose(jnp.asarray(Rs), jnp.asarray(ts[:, None, :])).to_camera(jnp.asarray(np.stack([pts] * 4)))
    np.testing.assert_allclose(batched, np.stack([(pts - ts[i]) @ Rs[i] for i in range(4)]), atol=1e-5)
