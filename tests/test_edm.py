"""EDM schedule and samplers (runtime/edm.py) on denoisers with known answers."""
import numpy as np
import pytest

from diffren.runtime.diffusion.edm import (SIGMA_DATA, get_sampler, initial_noise, karras_sigmas, precondition, sample_dpmpp_2m, sample_euler, sample_heun)


def test_karras_schedule():
    s = karras_sigmas(20, 0.002, 80.0)
    assert s.shape == (21,) and s[0] == pytest.approx(80.0) and s[-2] == pytest.approx(0.002) and s[-1] == 0
    assert np.all(np.diff(s) < 0)
    assert karras_sigmas(1).tolist() == [80.0, 0.0]


def test_precondition_limits():
    c_skip, c_out, c_in, c_noise = precondition(np.array([1e-3, 0.5, 700.0]))
    assert c_skip[0] == pytest.approx(1.0, abs=1e-5) and c_skip[2] < 1e-5
    assert c_out[1] == pytest.approx(0.5 / np.sqrt(2))
    assert c_in[1] == pytest.approx(1 / np.sqrt(0.5))
    assert c_noise[1] == pytest.approx(np.log(0.5) / 4)
    # c_skip² σ_data² + c_out² … : D has unit-variance target scaling (EDM eq. 7)
    sig = np.geomspace(0.002, 700, 50)
    c_skip, c_out, c_in, _ = precondition(sig)
    np.testing.assert_allclose(c_in**2 * (sig**2 + SIGMA_DATA**2), 1.0)
    with pytest.raises(ValueError):
        precondition(0.0)


def _gaussian_denoiser(mu, s0):
    """Exact D(x; σ) for data ~ N(mu, s0²): E[x0 | x] = mu + s0²/(s0²+σ²)(x − mu)."""
    return lambda x, sigma: mu + s0**2 / (s0**2 + sigma**2) * (x - mu)


@pytest.mark.parametrize("name,steps,tol", [("euler", 200, 0.05), ("heun", 100, 0.01), ("dpmpp_2m", 100, 0.01)])
def test_samplers_transport_noise_to_data(name, steps, tol):
    """The probability-flow ODE of a Gaussian maps x_T ~ N(mu, s0²+σ_max²) onto N(mu, s0²)."""
    mu, s0 = 0.3, 0.5
    x = initial_noise((20000,), 80.0, seed=1)
    # exact ODE solution: x(σ) − mu ∝ √(s0² + σ²); so x(0) = mu + (x_T − mu)·s0/√(s0²+σ²)
    exact = mu + (x - mu) * s0 / np.sqrt(s0**2 + 80.0**2)
    out = get_sampler(name)(_gaussian_denoiser(mu, s0), x, karras_sigmas(steps, 0.002, 80.0))
    assert np.abs(out - exact).max() < tol  # measured: euler 0.028, heun 0.0029, dpmpp_2m 0.0029
    assert abs(out.std() - s0) < 2 * tol


def test_second_order_beats_euler():
    mu, s0 = 0.3, 0.5
    x = initial_noise((4000,), 80.0, seed=2)
    exact = mu + (x - mu) * s0 / np.sqrt(s0**2 + 80.0**2)
    err = {n: np.abs(get_sampler(n)(_gaussian_denoiser(mu, s0), x, karras_sigmas(100)) - exact).max()
           for n in ("euler", "heun", "dpmpp_2m")}
    assert err["heun"] < err["euler"] / 5 and err["dpmpp_2m"] < err["euler"] / 5


def test_extreme_sigmas_and_steps_stay_finite():
    den = _gaussian_denoiser(0.0, 0.5)
    x = initial_noise((64,), 700.0, seed=0)
    for steps in (1, 1000):
        for f in (sample_euler, sample_heun, sample_dpmpp_2m):
            out = f(den, x, karras_sigmas(steps, 0.002, 700.0))
            assert np.isfinite(out).all()


def test_churn_needs_seed_and_is_reproducible():
    den = _gaussian_denoiser(0.0, 0.5)
    x = initial_noise((16,), 80.0, seed=0)
    sig = karras_sigmas(10)
    with pytest.raises(ValueError):
        sample_heun(den, x, sig, s_churn=10)
    a = sample_heun(den, x, sig, s_churn=10, rng=np.random.default_rng(3))
    b = sample_heun(den, x, sig, s_churn=10, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert np.isfinite(a).all()


def test_seeded_noise():
    np.testing.assert_array_equal(initial_noise((3, 4), 80, 7), initial_noise((3, 4), 80, 7))
    assert not np.array_equal(initial_noise((3, 4), 80, 7), initial_noise((3, 4), 80, 8))
