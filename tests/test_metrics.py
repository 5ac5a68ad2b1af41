"""Metrics (runtime/metrics.py) against reference implementations and identities."""
import numpy as np
import pytest

from diffren.runtime.eval.metrics import angular_error_deg, psnr, rmse, si_psnr, ssim, temporal_flicker


def test_ssim_matches_scikit_image():
    skm = pytest.importorskip("skimage.metrics")
    rng = np.random.default_rng(0)
    a = rng.random((48, 40, 3))
    b = np.clip(a + 0.1 * rng.normal(size=a.shape), 0, 1)
    ref = skm.structural_similarity(a, b, channel_axis=-1, data_range=1.0, gaussian_weights=True,
                                    sigma=1.5, use_sample_covariance=False)
    assert abs(ssim(a, b) - ref) < 2e-3
    assert ssim(a, a) == pytest.approx(1.0)


def test_psnr_rmse_identities():
    a = np.zeros((4, 4, 3))
    b = np.full((4, 4, 3), 0.1)
    assert psnr(a, b) == pytest.approx(20.0)
    assert rmse(a[..., :1], b[..., :1]) == pytest.approx(0.1)
    m = np.zeros((4, 4), bool)
    m[0, 0] = True
    c = b.copy()
    c[1:, :] = 0.9
    assert psnr(a, c, m) == pytest.approx(20.0)  # only the masked pixel counts


def test_si_psnr_ignores_scale():
    rng = np.random.default_rng(1)
    t = rng.random((16, 16, 3)) * 0.5
    assert si_psnr(t * 0.5, t) > 90
    assert psnr(t * 0.5, t) < 30


def test_angular_error():
    n = np.zeros((2, 2, 3))
    n[..., 2] = 1
    m = np.zeros((2, 2, 3))
    m[..., 0] = 1
    assert angular_error_deg(n, n) == pytest.approx(0.0, abs=1e-6)
    assert angular_error_deg(m, n) == pytest.approx(90.0)


def test_flicker():
    t = np.zeros((3, 4, 4, 3))
    p = t.copy()
    p[1] = 0.2
    assert temporal_flicker(t, t) == 0.0
    assert temporal_flicker(p, t) == pytest.approx(0.2 * 2 / 2)
