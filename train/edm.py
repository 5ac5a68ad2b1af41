"""EDM diffusion in torch (Karras et al. 2022, arXiv 2206.00364): preconditioning, loss, samplers.

Constants and conventions come from runtime/edm.py (the one definition); this module is
its torch port, held to it by tests:

* :class:`EDMDenoiser` computes (c_skip, c_out, c_in, c_noise) in float64 exactly as
  ``runtime.edm.precondition`` (EDM Table 1) and combines D = c_skip·x + c_out·F_θ in
  float64, as the runtime does around the ONNX graph; the network runs in float32.
* :func:`edm_loss` is EDM eq. 2 with the log-normal σ of Table 1 (P_MEAN/P_STD from the
  runtime) and weight λ(σ) = (σ² + σ_d²)/(σ·σ_d)².
* :func:`sample_euler` / :func:`sample_heun` are line-for-line ports of the numpy
  samplers with the same denoiser contract ``denoised = denoise(x, sigma)`` (x float32
  [B, F, C, h, w], sigma a Python float) and float64 sampler arithmetic.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from diffren.runtime.diffusion.edm import P_MEAN, P_STD, SIGMA_DATA

TorchDenoiser = Callable[[torch.Tensor, float], torch.Tensor]


def precondition(sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """EDM Table 1 preconditioning in float64: (c_skip, c_out, c_in, c_noise), each shaped like σ.

    Same arithmetic, in the same order, as ``runtime.edm.precondition``.
    """
    sigma = torch.as_tensor(sigma).to(torch.float64)
    if not torch.jit.is_tracing() and (not torch.all(torch.isfinite(sigma)) or torch.any(sigma <= 0)):
        raise ValueError(f"σ must be finite and > 0, got {sigma}")
    s2 = sigma**2 + SIGMA_DATA**2
    c_skip = SIGMA_DATA**2 / s2
    c_out = sigma * SIGMA_DATA / torch.sqrt(s2)
    c_in = 1.0 / torch.sqrt(s2)
    c_noise = 0.25 * torch.log(sigma)
    return c_skip, c_out, c_in, c_noise


def _per_sample(c: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """[B] → [B, 1, …, 1] broadcastable against x (k-diffusion's append_dims)."""
    return c.reshape(c.shape[0], *([1] * (x.dim() - 1)))


class EDMDenoiser(nn.Module):
    """D_θ(x; σ) = c_skip(σ)·x + c_out(σ)·F_θ(c_in(σ)·x; c_noise(σ), cond, …) (EDM eq. 7).

    ``sigma``: [B] tensor (one σ per clip) or a Python float (broadcast to the batch).
    Returns D in x's dtype.
    """

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x, sigma, cond, domain=None, env_feats=None):
        B = x.shape[0]
        if not torch.is_tensor(sigma) or sigma.dim() == 0:
            sigma = torch.full((B,), float(sigma), dtype=torch.float64, device=x.device)
        if sigma.shape != (B,):
            raise ValueError(f"sigma must be a float or [B] = [{B}], got shape {tuple(sigma.shape)}")
        c_skip, c_out, c_in, c_noise = precondition(sigma)
        x64 = x.to(torch.float64)
        x_in = (_per_sample(c_in, x) * x64).to(torch.float32)  # network input, float32
        F_x = self.net(x_in, c_noise.to(torch.float32), cond, domain, env_feats)
        D = _per_sample(c_skip, x) * x64 + _per_sample(c_out, x) * F_x.to(torch.float64)
        return D.to(x.dtype)


def edm_weight(sigma: torch.Tensor) -> torch.Tensor:
    """λ(σ) = (σ² + σ_d²)/(σ·σ_d)² (EDM Table 1), so that the effective F_θ target has unit weight."""
    return (sigma**2 + SIGMA_DATA**2) / (sigma * SIGMA_DATA) ** 2


def sample_training_sigma(n: int, generator: torch.Generator | None = None,
                          p_mean: float = P_MEAN, p_std: float = P_STD) -> torch.Tensor:
    """ln σ ~ N(P_mean, P_std²) (EDM Table 1, runtime constants): [n] float64."""
    return torch.exp(p_mean + p_std * torch.randn(n, generator=generator, dtype=torch.float64))


def edm_loss(denoiser: EDMDenoiser, x0: torch.Tensor, cond: torch.Tensor, domain=None, env_feats=None,
             generator: torch.Generator | None = None, sigma: torch.Tensor | float | None = None,
             reduce: bool = True):
    """EDM training loss (EDM eq. 2 with Table 1's λ and p(σ)).

    x0: clean target latents [B, F, C, h, w] (scaled). σ: one per clip, log-normal unless
    given (a float: fixed σ, e.g. SIGMA_DET for the deterministic one-step model). Noise and
    σ are drawn from ``generator``. Returns the mean weighted loss (or per-clip [B] if not ``reduce``).
    """
    B = x0.shape[0]
    if sigma is None:
        sigma = sample_training_sigma(B, generator)
    elif not torch.is_tensor(sigma) or sigma.dim() == 0:
        sigma = torch.full((B,), float(sigma), dtype=torch.float64)
    sigma = sigma.to(device=x0.device, dtype=torch.float64)
    noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device=x0.device)
    x_noisy = x0 + _per_sample(sigma, x0).to(x0.dtype) * noise
    D = denoiser(x_noisy, sigma, cond, domain, env_feats)
    err = ((D - x0) ** 2).flatten(1).mean(dim=1)  # [B]
    per_clip = edm_weight(sigma).to(err.dtype) * err
    return per_clip.mean() if reduce else per_clip


# --------------------------------------------------------------------------- samplers
# Line-for-line ports of runtime/edm.py: float64 state, float32 at the denoiser.


def to_d(x: torch.Tensor, sigma: float, denoised: torch.Tensor) -> torch.Tensor:
    """ODE derivative dx/dσ = (x − D(x; σ))/σ (EDM eq. 3 with σ(t) = t)."""
    return (x - denoised) / sigma


def _call(denoise: TorchDenoiser, x: torch.Tensor, sigma: float) -> torch.Tensor:
    out = denoise(x.to(torch.float32), float(sigma))
    return torch.as_tensor(out).to(torch.float64)


@torch.no_grad()
def sample_euler(denoise: TorchDenoiser, x: torch.Tensor, sigmas, callback=None) -> torch.Tensor:
    """Euler (first-order) ODE sampler over ``sigmas`` (EDM Algorithm 1 without the 2nd order)."""
    x = torch.as_tensor(x).to(torch.float64)
    for i in range(len(sigmas) - 1):
        s, s_next = float(sigmas[i]), float(sigmas[i + 1])
        denoised = _call(denoise, x, s)
        if callback is not None:
            callback(i, s, denoised)
        x = x + to_d(x, s, denoised) * (s_next - s)
    return x.to(torch.float32)


@torch.no_grad()
def sample_heun(denoise: TorchDenoiser, x: torch.Tensor, sigmas, callback=None) -> torch.Tensor:
    """Heun's 2nd-order ODE sampler (EDM Algorithm 1); Euler on the final step to σ = 0."""
    x = torch.as_tensor(x).to(torch.float64)
    for i in range(len(sigmas) - 1):
        s, s_next = float(sigmas[i]), float(sigmas[i + 1])
        denoised = _call(denoise, x, s)
        if callback is not None:
            callback(i, s, denoised)
        d = to_d(x, s, denoised)
        x_next = x + d * (s_next - s)
        if s_next > 0:
            d2 = to_d(x_next, s_next, _call(denoise, x_next, s_next))
            x_next = x + 0.5 * (d + d2) * (s_next - s)
        x = x_next
    return x.to(torch.float32)


SAMPLERS = {"euler": sample_euler, "heun": sample_heun}
