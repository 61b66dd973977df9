import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from rtguide_jax import metrics


def _pair(seed=0):
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 1, (40, 50, 3)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1).astype(np.float32)
    return a, b


def test_psnr_matches_scikit_image():
    a, b = _pair()
    assert metrics.psnr(b, a) == pytest.approx(peak_signal_noise_ratio(a, b, data_range=1.0), abs=1e-3)


def test_ssim_matches_scikit_image():
    a, b = _pair(1)
    ref = structural_similarity(a, b, channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                use_sample_covariance=False)
    assert metrics.ssim(b, a) == pytest.approx(ref, abs=2e-3)


def test_identical_images_are_perfect():
    a, _ = _pair()
    assert metrics.ssim(a, a) == pytest.approx(1.0, abs=1e-5)
    assert metrics.psnr(a, a) > 100


def test_depth_rmse_ignores_invalid_pixels():
    t = np.array([[1.0, 0.0], [np.nan, 2.0]])
    p = np.array([[1.5, 9.0], [7.0, 2.0]])
    assert metrics.depth_rmse(p, t) == pytest.approx(np.sqrt(0.25 / 2))


def test_coverage_against_brute_force():
    rng = np.random.default_rng(0)
    surf = rng.uniform(0, 1, (300, 3))
    mp = surf[:200] + rng.normal(0, 0.02, (200, 3))
    out = metrics.coverage(mp, surf)
    d = np.linalg.norm(surf[:, None] - mp[None], axis=-1).min(1)
    assert out["coverage"] == pytest.approx(np.mean(d < 0.05))
    assert out["completion_cm"] == pytest.approx(d.mean() * 100, rel=1e-4)
    back = np.linalg.norm(mp[:, None] - surf[None], axis=-1).min(1)
    assert out["accuracy_cm"] == pytest.approx(back.mean() * 100, rel=1e-4)
    dense = rng.uniform(0, 1, (500, 3))
    back = np.linalg.norm(mp[:, None] - dense[None], axis=-1).min(1)
    assert metrics.coverage(mp, surf, accuracy_points=dense)["accuracy_cm"] == pytest.approx(back.mean() * 100, rel=1e-4)


def test_accuracy_of_a_perfect_map_is_near_zero_against_the_dense_sample():
    """Points on the true surfaces are ~0 cm from them; the sparse 20k sample overstates it."""
    from rtguide_jax import sim

    scene = sim.make_scene("box_room")
    perfect = scene.surface_samples(5000, seed=5)
    sparse = metrics.coverage(perfect, scene.surface_samples(20000, seed=0))["accuracy_cm"]
    dense = metrics.coverage(perfect, scene.surface_samples(20000, seed=0),
                             accuracy_points=scene.surface_samples(metrics.ACCURACY_SAMPLES, seed=1))["accuracy_cm"]
    assert dense < 0.8 < 2.0 < sparse


def test_mismatched_shapes_fail_clearly():
    a, _ = _pair()
    with pytest.raises(ValueError, match="shapes differ"):
        metrics.psnr(a, a[:10])
    with pytest.raises(ValueError, match="shapes differ"):
        metrics.depth_rmse(np.zeros((2, 2)), np.zeros((3, 2)))


def test_lpips_is_zero_for_identical_and_grows_with_noise():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (64, 64, 3)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1).astype(np.float32)
    c = np.clip(a + rng.normal(0, 0.3, a.shape), 0, 1).astype(np.float32)
    assert metrics.lpips(a, a) == pytest.approx(0.0, abs=1e-6)
    assert 0.0 < metrics.lpips(b, a) < metrics.lpips(c, a)
