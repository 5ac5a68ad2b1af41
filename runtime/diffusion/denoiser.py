"""Denoising with one UNet graph of a bundle: EDM preconditioning, temporal windows, sampling.

Denoiser (EDM, Karras et al. 2022, Table 1), in float64 around the raw graph F_θ:

    D(x; σ) = c_skip(σ)·x + c_out(σ)·F_θ(c_in(σ)·x, c_noise(σ), cond, …)

:class:`Denoiser` is D for one graph and fixed condition feeds (the G-buffer / RGB latent
condition, the domain embedding, env features, …): a new model input is one more feed, not
new code here.

Long videos (DESIGN §5; the windows: :mod:`runtime.windows`): the sampler integrates the
whole clip's latent ``[1, F, 4, h, w]`` (small: 1/48 of the RGB frames' float32 bytes); at
*every* network evaluation each window's F_θ is computed on its frames and the windows'
outputs are blended frame by frame with linear ramps over the shared frames (weights summing
to 1), so a shared frame follows one ODE trajectory that both neighbouring windows agree on:
no seam, network memory bounded by one window, time linear in F (MultiDiffusion, Bar-Tal
et al. 2023, arXiv 2302.08113, applied along time). Because D = c_skip·x + c_out·F_θ is
affine in F_θ at fixed x, blending F_θ is blending the denoised latents.

Deterministic one-step inverse model ("det."): D evaluated once at σ = σ_det from the
zero latent, x_σ = 0 (as in Garcia et al. 2024, "Fine-tuning image-conditional diffusion
models is easier than you think", arXiv 2409.11355: the single step sees no noise), so
the result is D = c_out(σ_det)·F_det(0, c_noise(σ_det), cond, domain). A model trained on
x_σ = σ_det·ε instead (train's ``det_input="noise"``, recorded in the manifest) is fed
seeded noise (:func:`det_input`, :meth:`Sampling.one_step`).

Seeds: one seed S drives a run; buffer k of a decomposition samples from stream
SeedSequence([S, 0, k]) and the forward render from SeedSequence([S, 1])
(:func:`stream_seed`), so the same S gives identical bytes, and a buffer's result does not
depend on which other buffers were asked for. Heun with churn (``Renderer(churn=S)``)
draws its per-step noise for an item from SeedSequence([its stream seed, 2]), one
generator per batch item.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from diffren.runtime.models.bundle import Bundle
from diffren.runtime.checks import finite
from diffren.runtime.diffusion.edm import StackedRNG, get_sampler, initial_noise, karras_sigmas, precondition
from diffren.runtime.errors import DiffrenError
from diffren.runtime.diffusion.windows import temporal_windows, window_weights


def stream_seed(seed: int, *tag: int) -> int:
    """A 64-bit seed for the noise stream ``tag`` of run seed ``seed`` (numpy SeedSequence)."""
    if int(seed) < 0:
        raise DiffrenError(f"seed must be ≥ 0, got {seed}")
    return int(np.random.SeedSequence([int(seed), *map(int, tag)]).generate_state(1, np.uint64)[0])


def det_input(bundle: Bundle) -> str:
    """What the one-step model sees at σ_det: "zeros" (default) or "noise" (σ_det·ε, seeded),
    as recorded by training (manifest training.inverse_det.det_input)."""
    info = (bundle.manifest.get("training") or {}).get("inverse_det") or {}
    mode = info.get("det_input", "zeros") if isinstance(info, dict) else "zeros"
    if mode not in ("zeros", "noise"):
        raise DiffrenError(f"{bundle.path}: unknown det_input '{mode}' in the manifest")
    return mode


def check_churn(churn: float) -> float:
    """EDM's S_churn as a float, refused (DiffrenError) unless finite and ≥ 0."""
    churn = float(churn)
    if not np.isfinite(churn) or churn < 0:
        raise DiffrenError(f"churn must be a finite number ≥ 0, got {churn}")
    return churn


class Denoiser:
    """k-diffusion style ``denoise(x, σ)`` around the raw graph F_θ (EDM preconditioning, float64).

    ``graph``: a UNet of the bundle with inputs ``x``, ``c_noise`` and ``feeds``; F_θ runs on
    temporal windows of ``frames`` (module docstring): feeds of rank 5 (``[B, F, C, h, w]``:
    cond, env features) are sliced with ``x``; the windows' F_θ are blended with
    :func:`runtime.windows.window_weights`. ``label`` names the stage in errors.
    """

    def __init__(self, bundle: Bundle, graph: str, feeds: dict[str, np.ndarray], frames: int,
                 window: int, overlap: int, label: str | None = None):
        self.bundle, self.graph, self.feeds, self.frames = bundle, graph, feeds, int(frames)
        self.label = label if label is not None else graph
        self.windows = temporal_windows(self.frames, window, overlap)
        self.weights = window_weights(self.windows)

    def raw(self, x_in: np.ndarray, c_noise: float, s: int, e: int) -> np.ndarray:
        """F_θ(x_in, c_noise, feeds) on frames ``s:e`` (float64)."""
        run = {k: (v[:, s:e] if np.ndim(v) == 5 else v) for k, v in self.feeds.items()}
        run["x"] = np.ascontiguousarray(x_in[:, s:e])
        run["c_noise"] = np.full((x_in.shape[0],), c_noise, np.float32)
        F_x = np.asarray(self.bundle.run(self.graph, run)["F_x"], np.float64)
        if F_x.shape != run["x"].shape:
            raise DiffrenError(f"{self.bundle.graph_file(self.graph)}: F_x of shape {F_x.shape}, "
                               f"expected {run['x'].shape}")
        return F_x

    def __call__(self, x: np.ndarray, sigma: float) -> np.ndarray:
        c_skip, c_out, c_in, c_noise = precondition(sigma)
        x64 = np.asarray(x, np.float64)
        x_in = (c_in * x64).astype(np.float32)
        if len(self.windows) == 1:
            F_x = self.raw(x_in, c_noise, 0, self.frames)
        else:
            F_x = np.zeros_like(x64)  # Σ_windows w·F_θ (weights sum to 1 per frame)
            for (s, e), w in zip(self.windows, self.weights):
                F_x[:, s:e] += w[None, :, None, None, None] * self.raw(x_in, c_noise, s, e)
        return finite(f"{self.label} (σ = {sigma:.4g})", c_skip * x64 + c_out * F_x)


class Sampling:
    """How the pipeline's denoisers run on one bundle: temporal ``window`` / ``overlap``,
    the bundle's σ schedule and the Heun sampler's ``churn`` (EDM S_churn; 0: deterministic).

    :meth:`denoiser` builds a :class:`Denoiser`; :meth:`sample` integrates one from seeded
    noise; :meth:`one_step` is the det. model's single evaluation.
    """

    def __init__(self, bundle: Bundle, window: int, overlap: int, churn: float = 0.0):
        self.bundle = bundle
        self.window, self.overlap = int(window), int(overlap)
        self.churn = check_churn(churn)
        temporal_windows(self.window + 1, self.window, self.overlap)  # validate now, not mid-run

    def denoiser(self, graph: str, feeds: dict[str, np.ndarray], frames: int, label: str | None = None) -> Denoiser:
        return Denoiser(self.bundle, graph, feeds, frames, self.window, self.overlap, label)

    def sigmas(self, steps: int) -> np.ndarray:
        """The Karras schedule of ``steps`` steps over the bundle's [σ_min, σ_max] (ρ), ending at 0."""
        b = self.bundle
        return karras_sigmas(int(steps), b.sigma_min, b.sigma_max, b.rho)

    def sample(self, denoise, shape, steps: int, sampler: str, seed: int | Sequence[int]) -> np.ndarray:
        """Sample a latent of ``shape`` (``[1, F, 4, h, w]``) from seeded noise; with a list of
        seeds, one such latent per seed, stacked on the batch axis and integrated together."""
        sample = get_sampler(sampler)
        if int(steps) < 1:
            raise DiffrenError(f"steps must be ≥ 1, got {steps}")
        sigmas = self.sigmas(steps)
        seeds = [seed] if np.ndim(seed) == 0 else list(seed)
        x = np.concatenate([initial_noise(shape, sigmas[0], s) for s in seeds], axis=0)
        if self.churn > 0:
            if sampler != "heun":
                raise DiffrenError(f"churn applies to the heun sampler only (sampler '{sampler}' is deterministic)")
            # churn noise: its own stream per item (SeedSequence([item seed, 2])), never the x_T stream
            rng = StackedRNG([np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(s), 2]))) for s in seeds])
            return sample(denoise, x, sigmas, s_churn=self.churn, rng=rng)
        return sample(denoise, x, sigmas)

    def one_step(self, denoise, shape, seeds: Sequence[int], mode: str = "zeros") -> np.ndarray:
        """The det. model's result for ``len(seeds)`` items of ``shape`` (``[1, F, 4, h, w]``):
        D(x_det; σ_det) with x_det = 0, or seeded σ_det·ε where ``mode`` is "noise"
        (:func:`det_input`); float32."""
        sigma = self.bundle.sigma_det
        x_det = (np.concatenate([initial_noise(shape, sigma, s) for s in seeds])
                 if mode == "noise" else np.zeros((len(seeds),) + tuple(shape[1:])))
        return denoise(x_det.astype(np.float32), sigma).astype(np.float32)


__all__ = ("Denoiser", "Sampling", "stream_seed", "det_input", "check_churn")
