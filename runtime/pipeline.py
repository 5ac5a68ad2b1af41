"""The Python API on arrays: decompose (inverse rendering), render (forward), relight.

Everything here is numpy + onnxruntime (through :class:`runtime.bundle.Bundle`). Arrays
follow the clip convention of :mod:`runtime.formats`: ``[F, H, W, C]`` float32, HDR
radiance for RGB, G-buffers as in DESIGN §3.2. Latents are ``[B, F, 4, h, w]`` with
h×w = H/8 × W/8 and are always *scaled* (× manifest ``latent_scale``) outside the VAE.

Encode once, reuse (DESIGN §5): the RGB latent of a clip is computed once and serves
every step of every buffer's sampling; G-buffer latents and env-encoder features are
computed once per clip (env encodings once per distinct camera rotation / env rotation)
and serve every step of the forward sampling.

Denoiser (EDM, Karras et al. 2022, Table 1), in float64 around the raw graph F_θ:

    D(x; σ) = c_skip(σ)·x + c_out(σ)·F_θ(c_in(σ)·x, c_noise(σ), cond, …)

Deterministic one-step inverse model ("det."): D evaluated once at σ = σ_det from the
zero latent, x_σ = 0 (as in Garcia et al. 2024, "Fine-tuning image-conditional diffusion
models is easier than you think", arXiv 2409.11355: the single step sees no noise), so
the result is D = c_out(σ_det)·F_det(0, c_noise(σ_det), cond, domain). A model trained on
x_σ = σ_det·ε instead (train's ``det_input="noise"``, recorded in the manifest) is fed
seeded noise.

Seeds: one seed S drives a run; buffer k of a decomposition samples from stream
SeedSequence([S, 0, k]) and the forward render from SeedSequence([S, 1]), so the same S
gives identical bytes, and a buffer's result does not depend on which other buffers
were asked for. Heun with churn (``Renderer(churn=S)``) draws its per-step noise for an
item from SeedSequence([its stream seed, 2]), one generator per batch item.

Buffers sampled together: the requested buffers of a decomposition share the RGB
latent and differ only in their domain embedding and noise, so they are integrated as
one batch ``[n, F, 4, h, w]`` (``Renderer(buffer_batch=…)`` buffers per denoiser call,
default all five): one network call per step instead of n, with the GEMMs n times
taller. Every sampler here is deterministic and acts on each batch item alone, so a
buffer's trajectory is the one it has sampled alone up to the graph's float rounding
across batch sizes (tested: ≤ 1e-5 of the output range).

Long videos (DESIGN §5, "chunk long videos into overlapping windows"): the denoisers see
at most ``window`` frames at a time (manifest ``train_frames``, the clip length the UNets
were trained on). A clip of F > window frames is covered by windows of exactly ``window``
frames, consecutive windows sharing ``overlap`` frames (the last window is aligned to the
clip's end, so it may share more). The sampler integrates the whole clip's latent
``[1, F, 4, h, w]`` (small: 1/48 of the RGB frames' float32 bytes); at *every* network
evaluation each window's F_θ is computed on its frames and the windows' outputs are
blended frame by frame with linear ramps over the shared frames (weights summing to 1),
so a shared frame follows one ODE trajectory that both neighbouring windows agree on:
no seam, network memory bounded by one window, time linear in F (MultiDiffusion,
Bar-Tal et al. 2023, arXiv 2302.08113, applied along time). Because D = c_skip·x +
c_out·F_θ is affine in F_θ at fixed x, blending F_θ is blending the denoised latents.
VAE and env-encoder runs are per image / per frame in batches of ``batch``; inputs are
encoded in streamed chunks, so the only O(F) arrays are the clip itself, its latents
and the outputs.

Constant buffers: ``decompose(..., constants={"metallic": 0.0})`` declares a buffer known
(e.g. a scene without metals); it is written as that value (coverage applied) and its
sampling pass is skipped entirely. When every requested buffer is constant the RGB
latent is not even computed.

Depth from :meth:`Renderer.decompose` is *relative*: the model predicts per-clip
normalised depth, decoded with ``gbuffer_decode('depth', …, (1.0, 2.0))`` to Z ∈ [1, 2]
on surfaces (0 where the coverage A is 0).
"""
from __future__ import annotations

import os
import time
from contextlib import contextmanager
from typing import Iterable, Sequence

import numpy as np

from . import contract
from .bundle import Bundle
from .edm import StackedRNG, get_sampler, initial_noise, karras_sigmas, precondition
from .encodings import (
    ENV_ENCODINGS, depth_range, env_encodings, gbuffer_decode, gbuffer_encode, pack_gbuffer_latents, rgb_decode, rgb_encode,
)
from .errors import DiffrenError
from .formats import BUFFER_CHANNELS, GBUFFERS, Camera

#: Quality presets → (sampler, steps); ``None`` = the classic renderer (zero steps).
#: Euler 15 is the official code's default (σ ∈ [0.02, 80], 15 Euler steps).
QUALITY_PRESETS: dict[str, tuple[str, int] | None] = {
    "preview": None,
    "fast": ("euler", 4),
    "balanced": ("euler", 15),
    "best": ("heun", 20),
}
DEFAULT_QUALITY = "balanced"
#: Relative depth range of decomposed depth (see module docstring).
RELATIVE_DEPTH = (1.0, 2.0)
#: Frames per denoiser window when the manifest has no ``train_frames`` (DESIGN §4: clips of 8).
DEFAULT_WINDOW = 8
#: Largest frame accepted (pixels): 2048 × 2048. Larger frames are refused before any work.
MAX_FRAME_PIXELS = 2048 * 2048
#: VAE choices → (encoder graph, decoder graph). "tiny": the distilled tiny VAE
#: (train/tiny_vae.py, same latent space, a fraction of the cost); "tiny-decoder": the full
#: encoder with the tiny decoder (decoding is the larger cost). Measured (README, results/):
#: on the shipped bundle the tiny VAE is within 0.6 dB of the full one on forward rendering
#: and better on normals, with 5.6× / 11× cheaper encode / decode, so it is the default
#: (:data:`DEFAULT_VAE`) wherever a bundle has it.
VAE_CHOICES: dict[str, tuple[str, str]] = {
    "full": ("vae_encoder", "vae_decoder"),
    "tiny-decoder": ("vae_encoder", "vae_decoder_tiny"),
    "tiny": ("vae_encoder_tiny", "vae_decoder_tiny"),
}
#: The VAE used when none is asked for: the first of these the bundle has.
DEFAULT_VAE = ("tiny", "full")
#: How decompose decodes the G-buffer latents: "joint" — the bundle's optional
#: ``gbuffer_decoder`` graph (train/tiny_vae.py GBufferDecoder) decodes every sampled buffer
#: in one pass, at about the cost of one tiny decode instead of one decode per buffer; a
#: buffer's pixels then depend slightly on which other buffers were decoded with it.
#: "per-buffer" — the VAE's decoder once per buffer (each buffer independent of the others).
#: Default: joint where the bundle has the graph and the VAE is not "full" (the full VAE is
#: the quality setting); measured in results/BENCH.md.
GBUFFER_DECODERS = ("joint", "per-buffer")
#: Buffers that may be declared constant, with their number of values (DESIGN §3.2 ranges [0, 1]).
CONSTANT_BUFFERS = {"albedo": 3, "roughness": 1, "metallic": 1}


def quality_preset(name: str) -> tuple[str, int] | None:
    try:
        return QUALITY_PRESETS[name]
    except KeyError:
        raise DiffrenError(f"unknown quality '{name}'; choose one of {', '.join(QUALITY_PRESETS)}") from None


def stream_seed(seed: int, *tag: int) -> int:
    """A 64-bit seed for the noise stream ``tag`` of run seed ``seed`` (numpy SeedSequence)."""
    if int(seed) < 0:
        raise DiffrenError(f"seed must be ≥ 0, got {seed}")
    return int(np.random.SeedSequence([int(seed), *map(int, tag)]).generate_state(1, np.uint64)[0])


# --------------------------------------------------------------------------- padding


def pad_amounts(size: int, multiple: int) -> tuple[int, int]:
    """(before, after) padding that brings ``size`` to the next multiple, split evenly."""
    total = (-size) % multiple
    return total // 2, total - total // 2


def pad_frames(x: np.ndarray, multiple: int) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Reflect-pad ``[N, H, W, C]`` so H and W are multiples of ``multiple``.

    Returns the padded array and (top, bottom, left, right). Reflection keeps image
    statistics at the border (no black frame for the VAE to encode); an axis of size 1
    is edge-padded.
    """
    N, H, W, C = x.shape
    (t, b), (l, r) = pad_amounts(H, multiple), pad_amounts(W, multiple)
    if t == b == l == r == 0:
        return x, (0, 0, 0, 0)
    for axis, (p0, p1) in ((1, (t, b)), (2, (l, r))):
        if p0 or p1:
            widths = [(0, 0)] * 4
            widths[axis] = (p0, p1)
            x = np.pad(x, widths, mode="reflect" if x.shape[axis] > 1 else "edge")
    return x, (t, b, l, r)


def crop_frames(x: np.ndarray, pads: tuple[int, int, int, int]) -> np.ndarray:
    t, b, l, r = pads
    H, W = x.shape[1], x.shape[2]
    return x[:, t:H - b, l:W - r]


# --------------------------------------------------------------------------- temporal windows


def temporal_windows(frames: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """Frame ranges ``[(start, end), …]`` covering ``frames`` with windows of ``window`` frames.

    Consecutive windows share ``overlap`` frames (stride window − overlap); the last one is
    aligned to the end so every window is full (the UNets were trained on ``window``
    frames). A clip no longer than a window is one window.
    """
    window, overlap = int(window), int(overlap)
    if window < 1:
        raise DiffrenError(f"window must be ≥ 1 frame, got {window}")
    if not 0 <= overlap < window:
        raise DiffrenError(f"overlap must be in [0, window − 1] = [0, {window - 1}], got {overlap}")
    if frames <= window:
        return [(0, frames)]
    starts = list(range(0, frames - window + 1, window - overlap))
    if starts[-1] + window < frames:
        starts.append(frames - window)
    return [(s, s + window) for s in starts]


def window_weights(windows: list[tuple[int, int]]) -> list[np.ndarray]:
    """Per window, blend weights of its frames, summing to 1 over the windows holding a frame.

    Linear ramps over the frames shared with the previous / next window: frame j of an
    L-frame overlap gets (j+1)/(L+1) in the later window and (L−j)/(L+1) in the earlier
    (they sum to 1, and a window's edge frame — the one with the least temporal context —
    weighs least), 1 elsewhere; then normalised per frame (which matters only when an
    overlap ≥ window/2 puts a frame in three windows).
    """
    raw = []
    for i, (s, e) in enumerate(windows):
        w = np.ones(e - s)
        if i > 0 and (L := windows[i - 1][1] - s) > 0:
            w[:L] = np.minimum(w[:L], (np.arange(L) + 1.0) / (L + 1.0))
        if i + 1 < len(windows) and (L := e - windows[i + 1][0]) > 0:
            w[-L:] = np.minimum(w[-L:], (L - np.arange(L)) / (L + 1.0))
        raw.append(w)
    total = np.zeros(windows[-1][1])
    for (s, e), w in zip(windows, raw):
        total[s:e] += w
    return [w / total[s:e] for (s, e), w in zip(windows, raw)]


# --------------------------------------------------------------------------- constants


def parse_constants(constants) -> dict[str, np.ndarray]:
    """``{"metallic": 0, "albedo": (0.8, 0.2, 0.1), …}`` → buffer → float32 values of its channels.

    Only material buffers may be constant (a constant normal or depth is geometry, not a
    scene property); values must lie in [0, 1]; a scalar albedo is grey.
    """
    out: dict[str, np.ndarray] = {}
    for name, value in dict(constants or {}).items():
        shown = "/".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
        if name not in CONSTANT_BUFFERS:
            raise DiffrenError(f"buffer '{name}' cannot be declared constant; only {', '.join(CONSTANT_BUFFERS)} can")
        try:
            v = np.asarray(value, np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise DiffrenError(f"constant {name}={shown}: not a number") from None
        n = CONSTANT_BUFFERS[name]
        if v.size == 1:
            v = np.repeat(v, n)
        if v.size != n or not np.all(np.isfinite(v)) or np.any(v < 0) or np.any(v > 1):
            raise DiffrenError(f"constant {name}={shown}: needs {'1 or 3 values' if n == 3 else 'one value'} in [0, 1]")
        out[name] = v.astype(np.float32)
    return out


# --------------------------------------------------------------------------- helpers


def _check_frames(name: str, a: np.ndarray, channels: int | None = None) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 4 or (channels is not None and a.shape[-1] != channels):
        want = f"[F, H, W, {channels}]" if channels else "[F, H, W, C]"
        raise DiffrenError(f"{name}: expected an array {want}, got shape {a.shape}")
    if a.shape[0] < 1 or a.shape[1] < 1 or a.shape[2] < 1:
        raise DiffrenError(f"{name}: empty array of shape {a.shape}")
    a = a.astype(np.float32, copy=False)
    if not np.all(np.isfinite(a)):
        raise DiffrenError(f"{name}: holds NaN/Inf values")
    return a


def _camera_matrices(cameras, F: int) -> np.ndarray:
    """Cameras (list of :class:`Camera` or ``[F, 4, 4]`` / one ``[4, 4]``) → ``[F, 4, 4]``."""
    if cameras is None:
        return np.repeat(np.eye(4)[None], F, axis=0)
    if isinstance(cameras, np.ndarray):
        m = cameras.astype(np.float64)
    else:
        m = np.stack([np.asarray(c.cam_to_world if isinstance(c, Camera) else c, np.float64) for c in cameras])
    if m.shape == (4, 4):
        m = np.repeat(m[None], F, axis=0)
    if m.shape != (F, 4, 4):
        raise DiffrenError(f"cameras: need {F} 4x4 cam_to_world matrices, got shape {m.shape}")
    return m


def _env_rotations(env_to_world, F: int) -> np.ndarray:
    if env_to_world is None:
        return np.repeat(np.eye(3)[None], F, axis=0)
    r = np.asarray(env_to_world, np.float64)
    if r.shape == (3, 3):
        r = np.repeat(r[None], F, axis=0)
    if r.shape != (F, 3, 3):
        raise DiffrenError(f"env_to_world: need {F} 3x3 rotations, got shape {r.shape}")
    return r


def _finite(stage: str, a: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise DiffrenError(f"{stage}: the model produced NaN/Inf values (bundle or input out of range)")
    return a


# --------------------------------------------------------------------------- renderer


class Renderer:
    """Inverse and forward rendering with one bundle. Stateless between calls except ``timings``.

    ``batch``: images per VAE run (memory stays flat as clips grow).
    ``window`` / ``overlap``: frames per denoiser window and frames shared by consecutive
    windows (module docstring); default the manifest's ``train_frames`` (else 8) and a
    half of it (the seam measured on the tiny bundle, tests/test_runtime_windows.py).
    ``max_pixels`` / ``memory_budget``: frames larger than ``max_pixels`` or whose estimated
    working set (:meth:`working_set_bytes`) exceeds ``memory_budget`` bytes (default 80 %
    of physical memory) are refused before any work.
    ``timings``: (stage, seconds) of the calls so far, in order; :meth:`reset_timings`.
    ``vae``: one of :data:`VAE_CHOICES` (the bundle must hold its graphs); None: the first of
    :data:`DEFAULT_VAE` the bundle has.
    ``buffer_batch``: G-buffers :meth:`decompose` samples together in one denoiser batch
    (1: one at a time, the smallest memory).
    ``churn``: EDM's S_churn for the Heun sampler (stochastic sampling, Karras et al. 2022,
    Alg. 2; γ = min(S_churn/N, √2 − 1) at every step); 0 keeps it deterministic. Other
    samplers refuse a non-zero churn.
    ``gbuffer_decoder``: one of :data:`GBUFFER_DECODERS`; None: joint where the bundle has
    the graph and ``vae`` is not "full", else per-buffer.
    """

    def __init__(self, bundle: Bundle, batch: int = 8, window: int | None = None, overlap: int | None = None,
                 max_pixels: int = MAX_FRAME_PIXELS, memory_budget: int | None = None, vae: str | None = None,
                 buffer_batch: int = len(GBUFFERS), churn: float = 0.0, gbuffer_decoder: str | None = None):
        self.bundle = bundle
        churn = float(churn)
        if not np.isfinite(churn) or churn < 0:
            raise DiffrenError(f"churn must be a finite number ≥ 0, got {churn}")
        #: EDM S_churn of the Heun sampler (0: deterministic); module docstring "Seeds"
        self.churn = churn
        #: G-buffers sampled together in one denoiser batch by :meth:`decompose` (module docstring)
        self.buffer_batch = max(1, int(buffer_batch))
        if vae is None:
            vae = next(v for v in DEFAULT_VAE if all(bundle.has_graph(g) for g in VAE_CHOICES[v]))
        if vae not in VAE_CHOICES:
            raise DiffrenError(f"vae must be one of {', '.join(VAE_CHOICES)}, got '{vae}'")
        missing = [g for g in VAE_CHOICES[vae] if not bundle.has_graph(g)]
        if missing:
            raise DiffrenError(f"{bundle.path}: bundle has no {' / '.join(missing)} graph for --vae {vae} "
                               f"(export one from a `diffren train vae-tiny` checkpoint)")
        self.vae = vae
        #: the graphs this renderer encodes and decodes with (per ``vae``)
        self.vae_encoder_graph, self.vae_decoder_graph = VAE_CHOICES[vae]
        has_joint = bundle.has_graph("gbuffer_decoder")
        if gbuffer_decoder is None:
            gbuffer_decoder = "joint" if has_joint and vae != "full" else "per-buffer"
        if gbuffer_decoder not in GBUFFER_DECODERS:
            raise DiffrenError(f"gbuffer_decoder must be one of {', '.join(GBUFFER_DECODERS)}, got '{gbuffer_decoder}'")
        if gbuffer_decoder == "joint" and not has_joint:
            raise DiffrenError(f"{bundle.path}: bundle has no gbuffer_decoder graph for --gbuffer-decoder joint "
                               f"(export one from a `diffren train gbuffer-decoder` checkpoint)")
        #: how decompose decodes G-buffer latents (:data:`GBUFFER_DECODERS`)
        self.gbuffer_decoder = gbuffer_decoder
        self.batch = max(1, int(batch))
        self.window = int(window) if window is not None else _manifest_int(bundle, "train_frames", DEFAULT_WINDOW)
        self.overlap = int(overlap) if overlap is not None else self.window // 2
        temporal_windows(self.window + 1, self.window, self.overlap)  # validate now, not mid-run
        self.max_pixels = int(max_pixels)
        self.memory_budget = int(memory_budget) if memory_budget is not None else _default_memory_budget()
        self.timings: list[tuple[str, float]] = []

    # ---------------------------------------------------------------- size guard

    def working_set_bytes(self, frames: int, height: int, width: int) -> int:
        """Estimated peak bytes of decomposing / rendering ``frames`` frames of ``height × width``.

        An estimate, deliberately on the high side: the clip's float32 arrays (input RGB,
        the five decoded buffers and coverage, their temporaries: ~24 values a pixel); one
        VAE batch at full resolution (~6 live feature maps of the VAE's first width); one
        denoiser window on latents for ``buffer_batch`` buffers (~24 live feature maps of the
        UNet's first width each). The
        widths come from the manifest's training configs (SD-like 128 / 320 if absent).
        """
        m = self.bundle.pad_multiple
        Hp, Wp = -(-int(height) // m) * m, -(-int(width) // m) * m
        vae_w, unet_w = _model_widths(self.bundle)
        clip = int(frames) * int(height) * int(width) * 4 * 24
        vae = min(self.batch, int(frames) * 3) * Hp * Wp * 4 * vae_w * 6
        unet = self.buffer_batch * min(self.window, int(frames)) * (Hp // 8) * (Wp // 8) * 4 * unet_w * 24
        return clip + vae + unet

    def check_size(self, frames: int, height: int, width: int, what: str = "frames") -> None:
        """Refuse (DiffrenError) frames above ``max_pixels`` or an estimated working set above the budget."""
        px = int(height) * int(width)
        if px > self.max_pixels:
            side = int(round(self.max_pixels ** 0.5))
            raise DiffrenError(f"{what} of {width}x{height} ({px / 1e6:.1f} Mpixel) exceed the runtime's limit of "
                               f"{self.max_pixels / 1e6:.1f} Mpixel ({side}x{side}); downscale the clip")
        need = self.working_set_bytes(frames, height, width)
        if need > self.memory_budget:
            raise DiffrenError(f"{what}: {frames} frames of {width}x{height} need an estimated "
                               f"{need / 2**30:.1f} GiB, over the memory budget of {self.memory_budget / 2**30:.1f} GiB; "
                               f"use fewer frames or a smaller resolution")

    @property
    def det_input(self) -> str:
        """What the one-step model sees at σ_det: "zeros" (default) or "noise" (σ_det·ε, seeded),
        as recorded by training (manifest training.inverse_det.det_input)."""
        info = (self.bundle.manifest.get("training") or {}).get("inverse_det") or {}
        mode = info.get("det_input", "zeros") if isinstance(info, dict) else "zeros"
        if mode not in ("zeros", "noise"):
            raise DiffrenError(f"{self.bundle.path}: unknown det_input '{mode}' in the manifest")
        return mode

    # ---------------------------------------------------------------- bookkeeping

    @contextmanager
    def _stage(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings.append((name, time.perf_counter() - t0))

    def reset_timings(self) -> None:
        self.timings.clear()

    # ---------------------------------------------------------------- VAE

    def encode_images(self, imgs: np.ndarray) -> np.ndarray:
        """Images ``[N, H, W, 3]`` in [−1, 1] (H, W multiples of 8) → scaled latents ``[N, 4, h, w]``."""
        imgs = np.asarray(imgs, np.float32)
        N, H, W, C = imgs.shape
        d = contract.VAE_DOWNSAMPLE
        if C != 3 or H % d or W % d:
            raise DiffrenError(f"encode_images: need [N, H, W, 3] with H, W multiples of {d}, got {imgs.shape}")
        out = []
        for i in range(0, N, self.batch):
            x = np.ascontiguousarray(imgs[i:i + self.batch].transpose(0, 3, 1, 2))  # [n, 3, H, W]
            out.append(self.bundle.run(self.vae_encoder_graph, {"image": x})["latent"].astype(np.float32))
        lat = np.concatenate(out, axis=0) * np.float32(self.bundle.latent_scale)  # [N, 4, h, w]
        return _finite(self.vae_encoder_graph, lat)

    def _encode_stream(self, chunks: Iterable[np.ndarray]) -> np.ndarray:
        """Scaled latents ``[N, 4, h, w]`` of images arriving as chunks ``[n, H, W, 3]`` (as
        :meth:`encode_images`), run in VAE batches of ``batch`` across chunk boundaries: the
        same batches as one call on the concatenation, without holding it."""
        out, pending = [], []
        for c in chunks:
            pending.append(np.asarray(c, np.float32))
            n = sum(len(p) for p in pending)
            while n >= self.batch:
                cat = np.concatenate(pending) if len(pending) > 1 else pending[0]
                out.append(self.encode_images(cat[:self.batch]))
                pending = [cat[self.batch:]] if n > self.batch else []
                n -= self.batch
        if pending:
            out.append(self.encode_images(np.concatenate(pending)))
        return np.concatenate(out, axis=0)

    def decode_latents(self, lat: np.ndarray) -> np.ndarray:
        """Scaled latents ``[N, 4, h, w]`` → images ``[N, 8h, 8w, 3]`` (nominally in [−1, 1])."""
        lat = np.asarray(lat, np.float32) / np.float32(self.bundle.latent_scale)
        out = []
        for i in range(0, lat.shape[0], self.batch):
            img = self.bundle.run(self.vae_decoder_graph, {"latent": np.ascontiguousarray(lat[i:i + self.batch])})["image"]
            out.append(np.asarray(img, np.float32).transpose(0, 2, 3, 1))  # [n, H, W, 3]
        return _finite(self.vae_decoder_graph, np.concatenate(out, axis=0))

    def _decode_into(self, lat: np.ndarray, pads: tuple, out: np.ndarray, fn) -> np.ndarray:
        """Decode scaled latents ``[F, 4, h, w]`` in VAE batches of ``batch`` frames, crop each
        batch to the frame size and store ``fn(images [n, H, W, 3], i)`` into ``out[i:i + n]``:
        no full-clip intermediate image is held."""
        for i in range(0, lat.shape[0], self.batch):
            img = crop_frames(self.decode_latents(lat[i:i + self.batch]), pads)
            out[i:i + len(img)] = fn(img, i)
        return out

    # ---------------------------------------------------------------- denoisers

    def _denoiser(self, graph: str, feeds: dict[str, np.ndarray], label: str, frames: int):
        """k-diffusion style ``denoise(x, σ)`` around the raw graph F_θ (EDM preconditioning, float64).

        F_θ runs on temporal windows of ``frames`` (module docstring): feeds of rank 5
        (``[B, F, C, h, w]``: cond, env features) are sliced with ``x``; the windows' F_θ
        are blended with :func:`window_weights`.
        """
        windows = temporal_windows(frames, self.window, self.overlap)
        weights = window_weights(windows)

        def run_graph(x_in: np.ndarray, c_noise: float, s: int, e: int) -> np.ndarray:
            run = {k: (v[:, s:e] if np.ndim(v) == 5 else v) for k, v in feeds.items()}
            run["x"] = np.ascontiguousarray(x_in[:, s:e])
            run["c_noise"] = np.full((x_in.shape[0],), c_noise, np.float32)
            F_x = np.asarray(self.bundle.run(graph, run)["F_x"], np.float64)
            if F_x.shape != run["x"].shape:
                raise DiffrenError(f"{self.bundle.graph_file(graph)}: F_x of shape {F_x.shape}, expected {run['x'].shape}")
            return F_x

        def denoise(x: np.ndarray, sigma: float) -> np.ndarray:
            c_skip, c_out, c_in, c_noise = precondition(sigma)
            x64 = np.asarray(x, np.float64)
            x_in = (c_in * x64).astype(np.float32)
            if len(windows) == 1:
                F_x = run_graph(x_in, c_noise, 0, frames)
            else:
                F_x = np.zeros_like(x64)  # Σ_windows w·F_θ (weights sum to 1 per frame)
                for (s, e), w in zip(windows, weights):
                    F_x[:, s:e] += w[None, :, None, None, None] * run_graph(x_in, c_noise, s, e)
            return _finite(f"{label} (σ = {sigma:.4g})", c_skip * x64 + c_out * F_x)

        return denoise

    def _sample(self, denoise, shape, steps: int, sampler: str, seed: int | Sequence[int]) -> np.ndarray:
        """Sample a latent of ``shape`` (``[1, F, 4, h, w]``) from seeded noise; with a list of
        seeds, one such latent per seed, stacked on the batch axis and integrated together."""
        sample = get_sampler(sampler)
        if int(steps) < 1:
            raise DiffrenError(f"steps must be ≥ 1, got {steps}")
        b = self.bundle
        sigmas = karras_sigmas(int(steps), b.sigma_min, b.sigma_max, b.rho)
        seeds = [seed] if np.ndim(seed) == 0 else list(seed)
        x = np.concatenate([initial_noise(shape, sigmas[0], s) for s in seeds], axis=0)
        if self.churn > 0:
            if sampler != "heun":
                raise DiffrenError(f"churn applies to the heun sampler only (sampler '{sampler}' is deterministic)")
            # churn noise: its own stream per item (SeedSequence([item seed, 2])), never the x_T stream
            rng = StackedRNG([np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(s), 2]))) for s in seeds])
            return sample(denoise, x, sigmas, s_churn=self.churn, rng=rng)
        return sample(denoise, x, sigmas)

    # ---------------------------------------------------------------- inverse rendering

    def encode_rgb(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """HDR frames ``[F, H, W, 3]`` → (the scaled RGB latent ``[1, F, 4, h, w]``, padding).

        Encoded in streamed chunks of ``batch`` frames (tone map + pad per chunk)."""
        rgb = _check_frames("rgb", rgb, 3)
        F, H, W, _ = rgb.shape
        m = self.bundle.pad_multiple
        pads = pad_amounts(H, m) + pad_amounts(W, m)
        with self._stage("encode rgb"):
            lat = self._encode_stream(pad_frames(rgb_encode(rgb[i:i + self.batch]), m)[0]
                                      for i in range(0, F, self.batch))
        return lat[None], pads

    def decompose(
        self,
        rgb: np.ndarray,
        buffers: Iterable[str] = GBUFFERS,
        steps: int = 15,
        sampler: str = "euler",
        seed: int = 0,
        det: bool = False,
        alpha: np.ndarray | None = None,
        rgb_latent: tuple[np.ndarray, tuple] | None = None,
        constants: dict | None = None,
    ) -> dict[str, np.ndarray]:
        """Estimate G-buffers of HDR frames ``rgb [F, H, W, 3]``; only ``buffers`` are computed.

        Returns buffer → ``[F, H, W, C]`` in the clip convention, plus ``alpha`` (coverage):
        the given ``alpha [F, H, W, 1]`` if any, else estimated from the decoded normal's
        length when the normal was asked for (absent otherwise). Depth is relative,
        Z ∈ [1, 2] (module docstring). ``det``: the one-step deterministic model (needs
        ``inverse_unet_det`` in the bundle; ``steps``/``sampler``/``seed`` unused).
        ``rgb_latent``: the result of :meth:`encode_rgb` for these frames, to reuse it.
        ``constants``: buffer → known value (:func:`parse_constants`); such a buffer is
        returned as that value (coverage applied) without a sampling pass, whether or not
        it is in ``buffers``.
        """
        consts = parse_constants(constants)
        buffers = list(dict.fromkeys(buffers))
        bad = [b for b in buffers if b not in GBUFFERS]
        if bad or not (buffers or consts):
            raise DiffrenError(f"unknown G-buffer '{bad[0] if bad else ''}'; choose from {', '.join(GBUFFERS)}")
        # fixed order: results do not depend on the order asked
        sampled = [b for b in GBUFFERS if b in buffers and b not in consts]
        get_sampler(sampler)  # fail before any work
        if not det and int(steps) < 1:
            raise DiffrenError(f"steps must be ≥ 1, got {steps}")
        shape = np.shape(rgb)
        if len(shape) == 4:
            self.check_size(shape[0], shape[1], shape[2], "rgb")
        rgb = _check_frames("rgb", rgb, 3)
        if alpha is not None:
            alpha = _check_frames("alpha", alpha, 1)
            if alpha.shape[:3] != rgb.shape[:3]:
                raise DiffrenError(f"alpha: shape {alpha.shape} does not match rgb {rgb.shape}")
        graph = "inverse_unet_det" if det else "inverse_unet"
        if det and sampled and not self.bundle.has_graph(graph):
            raise DiffrenError(f"{self.bundle.path}: bundle has no deterministic model (inverse_unet_det)")

        F, H, W = rgb.shape[:3]
        out: dict[str, np.ndarray] = {}
        if sampled:
            cond, pads = rgb_latent if rgb_latent is not None else self.encode_rgb(rgb)  # [1, F, 4, h, w], once
        estimate_alpha = alpha is None and "normal" in sampled
        if estimate_alpha:
            alpha = np.empty((F, H, W, 1), np.float32)
        joint = self.gbuffer_decoder == "joint"
        lats: dict[str, np.ndarray] = {}  # joint decoding: every sampled latent first
        for g in range(0, len(sampled), self.buffer_batch):
            group = sampled[g:g + self.buffer_batch]
            ks = [GBUFFERS.index(b) for b in group]
            n = len(group)
            feeds = {"cond": np.repeat(cond, n, axis=0) if n > 1 else cond, "domain": np.asarray(ks, np.int64)}
            names = "+".join(group)
            denoise = self._denoiser(graph, feeds, f"decompose {names}", F)
            seeds = [stream_seed(seed, 0, k) for k in ks]
            with self._stage(f"{names}: sampling"):
                if det:
                    x_det = (np.concatenate([initial_noise(cond.shape, self.bundle.sigma_det, s) for s in seeds])
                             if self.det_input == "noise" else np.zeros((n,) + cond.shape[1:]))
                    lat = denoise(x_det.astype(np.float32), self.bundle.sigma_det).astype(np.float32)
                else:
                    lat = self._sample(denoise, cond.shape, steps, sampler, seeds)
            for j, b in enumerate(group):
                if joint:
                    lats[b] = lat[j]
                else:
                    out[b] = self._decode_buffer(b, lat[j], pads, (F, H, W), alpha if estimate_alpha else None)
        if lats:
            out.update(self._decode_joint(lats, pads, (F, H, W), alpha if estimate_alpha else None))
        for b, v in consts.items():  # known buffers: no pass
            out[b] = np.broadcast_to(v, (F, H, W, len(BUFFER_CHANNELS[b]))).astype(np.float32)
        out = {b: out[b] for b in GBUFFERS if b in out}
        if alpha is not None:
            for b, v in out.items():
                _apply_coverage(b, v, alpha)
            out["alpha"] = alpha
        for b, v in out.items():
            _finite(f"decompose {b}", v)
        return out

    @staticmethod
    def _buffer_from_image(b: str, img: np.ndarray, i: int, alpha_out: np.ndarray | None) -> np.ndarray:
        """Decoded image(s) ``[n, H, W, C]`` of buffer ``b`` (frames ``i …``) → the clip
        convention; for the normal, unit vectors, and the coverage estimated from the decoded
        length into ``alpha_out[i:i + n]`` when given."""
        if b == "normal":  # coverage is known or estimated here: unit normals where covered
            img = np.clip(img, -1.0, 1.0)  # [n, H, W, 3] in [−1, 1]
            length = np.linalg.norm(img, axis=-1, keepdims=True)
            if alpha_out is not None:
                alpha_out[i:i + len(img)] = length > 0.5  # gbuffer_decode's background threshold
            return img / np.maximum(length, 1e-6)
        return gbuffer_decode(b, img, RELATIVE_DEPTH)

    def _decode_buffer(self, b: str, lat: np.ndarray, pads: tuple, size: tuple[int, int, int],
                       alpha_out: np.ndarray | None) -> np.ndarray:
        """Decode buffer ``b``'s scaled latent ``[F, 4, h, w]`` to ``[F, H, W, C]`` with the
        VAE's decoder (:meth:`_buffer_from_image`)."""
        buf = np.empty(size + (len(BUFFER_CHANNELS[b]),), np.float32)
        with self._stage(f"{b}: vae decode"):
            return self._decode_into(lat, pads, buf, lambda img, i: self._buffer_from_image(b, img, i, alpha_out))

    def _decode_joint(self, lats: dict[str, np.ndarray], pads: tuple, size: tuple[int, int, int],
                      alpha_out: np.ndarray | None) -> dict[str, np.ndarray]:
        """Decode the scaled latents ``{buffer: [F, 4, h, w]}`` together with the bundle's
        gbuffer_decoder (runtime/contract.py), ``batch`` frames per run; buffers not given are
        masked out. Returns buffer → ``[F, H, W, C]`` (:meth:`_buffer_from_image`)."""
        F = size[0]
        names = [b for b in GBUFFERS if b in lats]
        out = {b: np.empty(size + (len(BUFFER_CHANNELS[b]),), np.float32) for b in names}
        with self._stage("+".join(names) + ": joint decode"):
            for i in range(0, F, self.batch):
                n = min(self.batch, F - i)
                packed = pack_gbuffer_latents({b: lats[b][i:i + n] for b in names})
                img = self.bundle.run("gbuffer_decoder", {"latents": packed})["gbuffers"]
                img = crop_frames(_finite("gbuffer_decoder", np.asarray(img, np.float32).transpose(0, 2, 3, 1)), pads)
                for b in names:
                    out[b][i:i + n] = self._buffer_from_image(b, img[..., contract.GBUFFER_DECODER_SLICES[b]], i, alpha_out)
        return out

    # ---------------------------------------------------------------- forward rendering

    def encode_gbuffers(self, gbuffers: dict[str, np.ndarray]) -> tuple[np.ndarray, tuple, tuple[int, int, int]]:
        """G-buffers (any subset of GBUFFERS, plus optional ``alpha``) → forward condition.

        Returns (cond ``[1, F, 5·(4+1), h, w]``: per buffer 4 latent channels then its mask,
        zeros + mask 0 for a missing buffer; the padding; (F, H, W)).
        """
        present = [b for b in GBUFFERS if b in gbuffers and gbuffers[b] is not None]
        unknown = [b for b in gbuffers if b not in GBUFFERS and b not in BUFFER_CHANNELS]
        if unknown:
            raise DiffrenError(f"unknown buffer '{unknown[0]}'; G-buffers are {', '.join(GBUFFERS)}")
        if not present:
            raise DiffrenError(f"render needs at least one G-buffer ({', '.join(GBUFFERS)})")
        shapes = {b: np.shape(gbuffers[b]) for b in present}
        for b, sh in shapes.items():
            if len(sh) == 4:
                self.check_size(sh[0], sh[1], sh[2], b)
        arrays = {b: _check_frames(b, gbuffers[b], len(BUFFER_CHANNELS[b])) for b in present}
        F, H, W = arrays[present[0]].shape[:3]
        for b, a in arrays.items():
            if a.shape[:3] != (F, H, W):
                raise DiffrenError(f"{b}: shape {a.shape} does not match {present[0]} {arrays[present[0]].shape}")
        alpha = gbuffers.get("alpha")
        if alpha is not None:
            alpha = _check_frames("alpha", alpha, 1)
        m = self.bundle.pad_multiple
        pads = pad_amounts(H, m) + pad_amounts(W, m)

        def chunks():  # buffer-major, ``batch`` frames at a time
            for b in present:
                nf = depth_range(arrays[b], alpha) if b == "depth" else None
                for i in range(0, F, self.batch):
                    yield pad_frames(gbuffer_encode(b, arrays[b][i:i + self.batch], nf), m)[0]

        with self._stage("render: encode g-buffers"):
            lat = self._encode_stream(chunks())  # [len(present)·F, 4, h, w]
        cond = pack_gbuffer_latents({b: lat[i * F:(i + 1) * F] for i, b in enumerate(present)})[None]
        return cond, pads, (F, H, W)

    def encode_env(self, env: np.ndarray, height: int, width: int, cameras=None, env_to_world=None,
                   frames: int | None = None) -> list[np.ndarray]:
        """Env map ``[He, We, 3]`` → env-encoder features (one array per UNet level).

        The three encodings (ldr, log, dir) are computed per frame at the (padded) frame
        size ``height × width`` — once per distinct (camera rotation, env rotation) —
        VAE-encoded as they are made (streamed), and fed to env_encoder in runs of
        ``window`` frames (the env encoder is per frame: train/env_encoder.py folds F into
        the batch), so one run for a clip no longer than a window.
        """
        env = np.asarray(env, np.float32)
        if env.ndim != 3 or env.shape[-1] != 3:
            raise DiffrenError(f"env: expected an equirect map [He, We, 3], got shape {env.shape}")
        if not np.all(np.isfinite(env)):
            raise DiffrenError("env: holds NaN/Inf values")
        F = frames if frames is not None else (len(cameras) if cameras is not None else 1)
        cams = _camera_matrices(cameras, F)
        rots = _env_rotations(env_to_world, F)
        keys, first = [], {}
        for f in range(F):
            key = np.round(np.concatenate([cams[f, :3, :3].ravel(), rots[f].ravel()]), 9).tobytes()
            keys.append(first.setdefault(key, len(first)))
        uniq = [keys.index(u) for u in range(len(first))]  # frame index of each distinct view
        with self._stage("render: env encodings + encode env"):  # streamed: 3 images per distinct view
            lat = self._encode_stream(
                np.stack([enc[n] for n in ENV_ENCODINGS])
                for enc in (env_encodings(env, height, width, cams[f], rots[f]) for f in uniq))  # [U·3, 4, h, w]
        h, w = lat.shape[-2:]
        lat = lat.reshape(len(uniq), contract.ENV_CHANNELS, h, w)[np.asarray(keys)]  # [F, 12, h, w]: ldr‖log‖dir
        names = contract.env_feat_names(self.bundle.env_levels)
        with self._stage("render: env encoder"):  # a per-frame network (train/env_encoder.py): window-sized runs
            parts = [self.bundle.run("env_encoder", {"env": lat[None, s:s + self.window]}) for s in range(0, F, self.window)]
            feats = {n: np.concatenate([np.asarray(p[n], np.float32) for p in parts], axis=1) for n in names}
        return [_finite("env_encoder", feats[n]) for n in names]

    def render(
        self,
        gbuffers: dict[str, np.ndarray],
        env: np.ndarray,
        cameras=None,
        env_to_world=None,
        steps: int = 15,
        sampler: str = "euler",
        seed: int = 0,
        gbuffer_cond: tuple | None = None,
        env_features: list[np.ndarray] | None = None,
    ) -> np.ndarray:
        """Forward-render G-buffers (any subset) under the HDR env map → radiance ``[F, H, W, 3]``.

        ``cameras``: per-frame cam_to_world (list of :class:`Camera` or ``[F, 4, 4]``;
        identity if None); ``env_to_world``: ``[F, 3, 3]`` or one 3×3 (identity if None).
        Reuse across calls: ``gbuffer_cond`` = :meth:`encode_gbuffers` of these G-buffers
        (e.g. one scene under several env maps), ``env_features`` = :meth:`encode_env` of
        this env at the padded size (e.g. several material edits under one light); each
        replaces that encoding (``gbuffers`` / ``env`` are then not re-encoded).
        """
        get_sampler(sampler)
        cond, pads, (F, H, W) = gbuffer_cond if gbuffer_cond is not None else self.encode_gbuffers(gbuffers)
        Hp, Wp = H + pads[0] + pads[1], W + pads[2] + pads[3]
        feats = env_features if env_features is not None else self.encode_env(env, Hp, Wp, cameras, env_to_world, frames=F)
        feeds = {"cond": cond}
        feeds.update(zip(contract.env_feat_names(self.bundle.env_levels), feats))
        denoise = self._denoiser("forward_unet", feeds, "render", F)
        shape = (1, F, contract.LATENT_CHANNELS) + cond.shape[-2:]
        with self._stage("render: sampling"):
            lat = self._sample(denoise, shape, steps, sampler, stream_seed(seed, 1))
        with self._stage("render: vae decode"):
            rgb = self._decode_into(lat[0], pads, np.empty((F, H, W, 3), np.float32), lambda img, i: rgb_decode(img))
        return _finite("render", rgb)

    def relight(
        self,
        rgb: np.ndarray,
        env: np.ndarray,
        cameras=None,
        env_to_world=None,
        steps: int = 15,
        sampler: str = "euler",
        seed: int = 0,
        alpha: np.ndarray | None = None,
        det: bool = False,
        constants: dict | None = None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Decompose ``rgb`` into all G-buffers (``constants`` skip their pass), then render them under ``env``.

        Returns (relit radiance ``[F, H, W, 3]``, the G-buffers used).
        """
        gb = self.decompose(rgb, GBUFFERS, steps, sampler, seed, det=det, alpha=alpha, constants=constants)
        return self.render(gb, env, cameras, env_to_world, steps, sampler, seed), gb


def _manifest_int(bundle: Bundle, key: str, default: int) -> int:
    try:
        v = int(bundle.manifest.get(key, default))
    except (TypeError, ValueError):
        raise DiffrenError(f"{bundle.path}: manifest '{key}' = {bundle.manifest.get(key)!r} is not an integer") from None
    if v < 1:
        raise DiffrenError(f"{bundle.path}: manifest '{key}' = {v} must be ≥ 1")
    return v


def _model_widths(bundle: Bundle) -> tuple[int, int]:
    """First feature width of the VAE and of the inverse UNet, from the manifest's training configs."""
    tr = bundle.manifest.get("training") or {}
    try:
        vc = tr["vae"]["config"]
        vae_w = int(vc["base_channels"]) * int(vc.get("channel_mult", [1])[0])
    except (KeyError, TypeError, ValueError, IndexError):
        vae_w = 128  # Stable Diffusion's VAE
    try:
        unet_w = int(tr["inverse"]["config"]["channels"][0])
    except (KeyError, TypeError, ValueError, IndexError):
        unet_w = 320  # Stable Diffusion's UNet
    return max(vae_w, 1), max(unet_w, 1)


def _default_memory_budget() -> int:
    """80 % of physical memory (POSIX sysconf), 8 GiB where unknown."""
    try:
        return int(0.8 * os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def _apply_coverage(name: str, buf: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Impose DESIGN §3.2 on a decoded buffer, in place: 0 where A = 0; normal = A × unit
    normal; depth = A × Z (buffers are premultiplied by coverage)."""
    if name in ("normal", "depth"):
        np.multiply(buf, alpha, out=buf)
    buf[np.broadcast_to(alpha <= 0, buf.shape)] = 0.0
    return buf


__all__: Sequence[str] = (
    "QUALITY_PRESETS", "DEFAULT_QUALITY", "RELATIVE_DEPTH", "Renderer", "quality_preset", "stream_seed",
    "pad_frames", "crop_frames", "pad_amounts", "temporal_windows", "window_weights", "parse_constants",
    "MAX_FRAME_PIXELS", "CONSTANT_BUFFERS",
)
