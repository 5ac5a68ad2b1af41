"""EDM diffusion conventions and samplers in numpy (Karras et al. 2022, arXiv 2206.00364).

The one definition of the σ schedule and preconditioning; train/ imports the constants
and tests its torch preconditioning against :func:`precondition`.

Denoiser contract (as k-diffusion): ``denoised = denoise(x, sigma)`` with ``x`` float32
``[B, F, C, h, w]`` and ``sigma`` a Python float. Sampler arithmetic runs in float64; the
network runs in its graph's precision; dtypes are converted where they meet.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

SIGMA_DATA = 0.5  # σ_data (EDM Table 1)
#: Sampling range [σ_min, σ_max] of the official renderer (nv-tlabs/cosmos1-diffusion-renderer:
#: 0.02 … 80). EDM's σ_min = 0.002 needs many more steps for the same error at low step counts
#: (measured on an exact Gaussian denoiser: the last steps below 0.02 change nothing visible).
SIGMA_MIN = 0.02
SIGMA_MAX = 80.0
RHO = 7.0  # Karras schedule exponent ρ (EDM eq. 5)
#: Log-normal training distribution of σ: ln σ ~ N(P_MEAN, P_STD²) (EDM Table 1, shifted up
#: as SVD does, since strongly conditioned models must be accurate at large σ too).
P_MEAN = -0.4
P_STD = 1.4
#: σ at which the deterministic one-step model is trained and run (the "det." variant).
SIGMA_DET = 80.0

Denoiser = Callable[[np.ndarray, float], np.ndarray]


def precondition(sigma) -> tuple:
    """EDM preconditioning (EDM Table 1): returns (c_skip, c_out, c_in, c_noise) in float64.

    c_skip = σd²/(σ²+σd²), c_out = σ·σd/√(σ²+σd²), c_in = 1/√(σ²+σd²), c_noise = ¼ ln σ.
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    if np.any(~np.isfinite(sigma)) or np.any(sigma <= 0):
        raise ValueError(f"σ must be finite and > 0, got {sigma}")
    s2 = sigma**2 + SIGMA_DATA**2
    c_skip = SIGMA_DATA**2 / s2
    c_out = sigma * SIGMA_DATA / np.sqrt(s2)
    c_in = 1.0 / np.sqrt(s2)
    c_noise = 0.25 * np.log(sigma)
    return c_skip, c_out, c_in, c_noise


def karras_sigmas(n: int, sigma_min: float = SIGMA_MIN, sigma_max: float = SIGMA_MAX, rho: float = RHO) -> np.ndarray:
    """Karras σ schedule (EDM eq. 5): n values from σ_max down to σ_min, then a final 0."""
    if n < 1:
        raise ValueError(f"steps must be ≥ 1, got {n}")
    if not (0 < sigma_min <= sigma_max):
        raise ValueError(f"need 0 < sigma_min ≤ sigma_max, got {sigma_min}, {sigma_max}")
    if n == 1:
        return np.array([sigma_max, 0.0])
    ramp = np.linspace(0.0, 1.0, n)
    lo, hi = sigma_min ** (1.0 / rho), sigma_max ** (1.0 / rho)
    sig = (hi + ramp * (lo - hi)) ** rho
    return np.append(sig, 0.0)


def to_d(x: np.ndarray, sigma: float, denoised: np.ndarray) -> np.ndarray:
    """ODE derivative dx/dσ = (x − D(x; σ))/σ (EDM eq. 3 with σ(t) = t)."""
    return (x - denoised) / sigma


def _call(denoise: Denoiser, x: np.ndarray, sigma: float) -> np.ndarray:
    out = denoise(x.astype(np.float32), float(sigma))
    return np.asarray(out, dtype=np.float64)


def sample_euler(denoise: Denoiser, x: np.ndarray, sigmas: np.ndarray, callback=None) -> np.ndarray:
    """Euler (first-order) ODE sampler over ``sigmas`` (EDM Algorithm 1 without the 2nd order)."""
    x = np.asarray(x, dtype=np.float64)
    for i in range(len(sigmas) - 1):
        s, s_next = float(sigmas[i]), float(sigmas[i + 1])
        denoised = _call(denoise, x, s)
        if callback is not None:
            callback(i, s, denoised)
        x = x + to_d(x, s, denoised) * (s_next - s)
    return x.astype(np.float32)


def sample_heun(
    denoise: Denoiser,
    x: np.ndarray,
    sigmas: np.ndarray,
    callback=None,
    s_churn: float = 0.0,
    s_tmin: float = 0.0,
    s_tmax: float = float("inf"),
    s_noise: float = 1.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Heun's 2nd-order sampler, EDM Algorithm 2 (stochastic when ``s_churn`` > 0).

    γ = min(S_churn/N, √2 − 1) for σ in [S_tmin, S_tmax]; σ̂ = σ(1 + γ);
    x̂ = x + √(σ̂² − σ²)·S_noise·ε. Euler on the final step to σ = 0.
    """
    x = np.asarray(x, dtype=np.float64)
    n = len(sigmas) - 1
    if s_churn > 0 and rng is None:
        raise ValueError("s_churn > 0 needs a seeded rng")
    for i in range(n):
        s, s_next = float(sigmas[i]), float(sigmas[i + 1])
        gamma = min(s_churn / n, np.sqrt(2.0) - 1.0) if s_tmin <= s <= s_tmax else 0.0
        s_hat = s * (1.0 + gamma)
        if gamma > 0:
            x = x + np.sqrt(s_hat**2 - s**2) * s_noise * rng.standard_normal(x.shape)
        denoised = _call(denoise, x, s_hat)
        if callback is not None:
            callback(i, s_hat, denoised)
        d = to_d(x, s_hat, denoised)
        x_next = x + d * (s_next - s_hat)
        if s_next > 0:
            d2 = to_d(x_next, s_next, _call(denoise, x_next, s_next))
            x_next = x + 0.5 * (d + d2) * (s_next - s_hat)
        x = x_next
    return x.astype(np.float32)


def sample_dpmpp_2m(denoise: Denoiser, x: np.ndarray, sigmas: np.ndarray, callback=None) -> np.ndarray:
    """DPM-Solver++(2M) (Lu et al. 2022, arXiv 2211.01095, Alg. 2; k-diffusion's form).

    Multistep in t = −ln σ: one network call per step, second order from the previous
    step's denoised estimate; first order on the first step and on the final step to 0.
    """
    x = np.asarray(x, dtype=np.float64)
    old_denoised = None
    for i in range(len(sigmas) - 1):
        s, s_next = float(sigmas[i]), float(sigmas[i + 1])
        denoised = _call(denoise, x, s)
        if callback is not None:
            callback(i, s, denoised)
        if s_next == 0.0:
            x = denoised
        else:
            h = np.log(s) - np.log(s_next)  # t_next − t with t = −ln σ
            if old_denoised is None:
                d = denoised
            else:
                r = (np.log(float(sigmas[i - 1])) - np.log(s)) / h  # h_last / h
                d = (1.0 + 1.0 / (2.0 * r)) * denoised - (1.0 / (2.0 * r)) * old_denoised
            x = (s_next / s) * x - np.expm1(-h) * d
        old_denoised = denoised
    return x.astype(np.float32)


SAMPLERS = {"euler": sample_euler, "heun": sample_heun, "dpmpp_2m": sample_dpmpp_2m}
#: Network evaluations per step (Heun: 2 except the last step).
NFE_PER_STEP = {"euler": 1, "heun": 2, "dpmpp_2m": 1}


class StackedRNG:
    """One seeded generator per batch item: ``standard_normal(shape)`` draws item ``i``'s slice
    ``[1, *shape[1:]]`` from generator ``i``, so a stochastic sampler's noise for an item does
    not depend on which items share its batch."""

    def __init__(self, generators: Sequence[np.random.Generator]):
        self.generators = list(generators)

    def standard_normal(self, shape) -> np.ndarray:
        shape = tuple(shape)
        if shape[0] != len(self.generators):
            raise ValueError(f"StackedRNG of {len(self.generators)} generators asked for batch {shape[0]}")
        return np.concatenate([g.standard_normal((1,) + shape[1:]) for g in self.generators], axis=0)


def get_sampler(name: str):
    try:
        return SAMPLERS[name]
    except KeyError:
        from diffren.runtime.errors import DiffrenError

        raise DiffrenError(f"unknown sampler '{name}'; choose one of {', '.join(sorted(SAMPLERS))}") from None


def initial_noise(shape: tuple[int, ...], sigma_max: float, seed: int) -> np.ndarray:
    """Seeded starting noise x_T = σ_max·ε, ε ~ N(0, I), float64 (PCG64 from ``seed``)."""
    rng = np.random.Generator(np.random.PCG64(int(seed)))
    return rng.standard_normal(shape) * float(sigma_max)
