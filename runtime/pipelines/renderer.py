"""The Python API on arrays: decompose (inverse rendering), render (forward), relight.

Everything here is numpy + onnxruntime (through :class:`runtime.bundle.Bundle`). Arrays
follow the clip convention of :mod:`runtime.formats`: ``[F, H, W, C]`` float32, HDR
radiance for RGB, G-buffers as in DESIGN §3.2. Latents are ``[B, F, 4, h, w]`` with
h×w = H/8 × W/8 and are always *scaled* (× manifest ``latent_scale``) outside the VAE.

Encode once, reuse (DESIGN §5): the RGB latent of a clip is computed once and serves
every step of every buffer's sampling; G-buffer latents and env-encoder features are
computed once per clip (env encodings once per distinct camera rotation / env rotation)
and serve every step of the forward sampling.

:class:`Renderer` is a façade over parts with one job each (a new pipeline stage is a new
part, not more branches here):

* runtime/diffusion/windows.py — spatial padding, temporal windows and their blend weights;
* runtime/diffusion/denoiser.py — ``Denoiser``, the EDM-preconditioned D(x; σ) of one graph over
  temporal windows, and ``Sampling`` (samplers, the det. one step, seed streams);
* runtime/models/codec.py — ``LatentCodec``: the VAE (batched, streamed) and the RGB / G-buffer
  encodings; runtime/models/gbuffer_decoders.py, frame_decoders.py — latents → outputs;
* runtime/pipelines/decompose.py — ``Decompose``, the inverse pipeline (numbered steps: the networks'
  estimate, the post-stages of runtime/stages/, constant buffers, coverage, the albedo gain);
* runtime/pipelines/render.py — ``Render`` and ``EnvEncoder``, the forward pipeline;
* runtime/pipelines/relight.py — decompose, then render;
* runtime/timing.py, runtime/checks.py — stage timings, input / output checks.

Two ways in: the keyword methods (:meth:`Renderer.decompose`, :meth:`~Renderer.render`,
:meth:`~Renderer.relight`) return arrays; :meth:`~Renderer.run_decompose`, :meth:`~Renderer.run_render`
and :meth:`~Renderer.run_relight` take one options dataclass (``DecomposeOptions``, ``RenderOptions``,
``RelightOptions``, validated when made) and return an output dataclass with the buffers, the post-stages'
records and the call's timings. The commands' pipelines on clips (footage in, clip directories out) are
runtime/pipelines/clips.py, edit.py and demo.py. This module keeps the configuration (quality presets,
size guard) and the names other code imports from it.
"""
from __future__ import annotations

import os
from typing import Iterable, NamedTuple, Sequence

import numpy as np

from diffren.runtime.diffusion.denoiser import Sampling, check_churn, det_input
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.models.bundle import Bundle
from diffren.runtime.models.codec import LatentCodec
from diffren.runtime.models.frame_decoders import make_frame_decoder
from diffren.runtime.models.gbuffer_decoders import JointGBufferDecoder, make_gbuffer_decoder
from diffren.runtime.pipelines.decompose import Decompose, DecomposeOptions, DecomposeOutput
from diffren.runtime.pipelines.relight import RelightOptions, RelightOutput, relight
from diffren.runtime.pipelines.render import EnvEncoder, Render, RenderOptions, RenderOutput
from diffren.runtime.shading.hints import DEFAULT_HINT_QUALITY, HintQuality
from diffren.runtime.stages.albedo_gain import AlbedoGain, SourceLight
from diffren.runtime.timing import StageTimer


class Tier(NamedTuple):
    """A speed/accuracy tier: the denoisers' ``sampler`` × ``steps`` and the guided decoder's
    visibility hint (runtime/hints.py HintQuality)."""

    sampler: str
    steps: int
    hints: HintQuality = DEFAULT_HINT_QUALITY


#: Quality presets → :class:`Tier`; ``None`` = the classic renderer (zero steps). Measured on the
#: 16 held-out v2 clips (2026-12-24, AVX2, 1 thread; `python experiments/hint_quality_grid.py
#: /work/data/eval --configs 2@8x24,2@16x48,4@16x24,4@32x48,2@32x48`), tone-mapped PSNR of the
#: forward render from ground-truth buffers, and seconds per clip: denoiser steps do not buy
#: accuracy here (the guided decoder reads the full-resolution hints) — 16 × 24 hints: 29.80 dB at
#: Euler × 4 against 29.95 for 16 × 48 at × 2; 32 × 48: 29.91 at × 4, 29.96 at × 2 — while the
#: visibility hint's rays × march steps do: 8 × 24 29.81 (1.03 s), 16 × 48 29.95 (1.38 s),
#: 32 × 48 29.96 (1.78 s), all at Euler × 2. The sampled inverse renderer is also better at few
#: steps (Euler × 2 against × 4, 6 clips: normals 24.0° vs 24.6°, roughness 0.180 vs 0.199). So
#: every tier samples Euler × 2 and the costlier ones buy finer hints (the ladder:
#: results/forward_ladder.md). (Euler × 15 is the official code's default; `--steps` /
#: `--sampler` still override a tier's sampling, not its hints.)
QUALITY_PRESETS: dict[str, Tier | None] = {
    "preview": None,
    "fast": Tier("euler", 2, HintQuality(lights=8, steps=24)),
    "balanced": Tier("euler", 2, HintQuality(lights=16, steps=48)),
    "best": Tier("euler", 2, HintQuality(lights=32, steps=48)),
}
DEFAULT_QUALITY = "balanced"
#: Frames per denoiser window when the manifest has no ``train_frames`` (DESIGN §4: clips of 8).
DEFAULT_WINDOW = 8
#: Largest frame accepted (pixels): 2048 × 2048. Larger frames are refused before any work.
MAX_FRAME_PIXELS = 2048 * 2048


def quality_preset(name: str) -> Tier | None:
    try:
        return QUALITY_PRESETS[name]
    except KeyError:
        raise DiffrenError(f"unknown quality '{name}'; choose one of {', '.join(QUALITY_PRESETS)}") from None


# --------------------------------------------------------------------------- renderer


class Renderer:
    """Inverse and forward rendering with one bundle. Stateless between calls except ``timings`` (and
    what the last decomposition's post-stages did, ``albedo_gains`` and ``decomposer.static_fraction`` /
    ``floor_turns`` / ``floor_plane_fits`` / ``head_ran``; the options-based calls return it instead:
    :meth:`run_decompose`, :meth:`run_render`, :meth:`run_relight` take an options dataclass and return
    an output dataclass with the buffers, the post-stages' records and the call's timings).

    ``batch``: images per VAE run (memory stays flat as clips grow).
    ``window`` / ``overlap``: frames per denoiser window and frames shared by consecutive
    windows (:mod:`runtime.windows`); default the manifest's ``train_frames`` (else 8) and a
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
    ``frame_decoder``: how render decodes the forward latent, one of :data:`FRAME_DECODERS`:
    "guided" (the bundle's guided_decoder graph reading the radiance hints and G-buffers at
    full resolution, runtime/guided.py; the default where the bundle has it) or "vae".

    The parts (module docstring), shared by the stages: ``codec`` (:class:`LatentCodec`),
    ``sampling`` (:class:`Sampling`), ``decomposer`` (:class:`Decompose`, with its G-buffer
    decoder), ``forward`` (:class:`Render`, with its :class:`EnvEncoder` and frame decoder).
    """

    def __init__(self, bundle: Bundle, batch: int = 8, window: int | None = None, overlap: int | None = None,
                 max_pixels: int = MAX_FRAME_PIXELS, memory_budget: int | None = None, vae: str | None = None,
                 buffer_batch: int = len(GBUFFERS), churn: float = 0.0, gbuffer_decoder: str | None = None,
                 frame_decoder: str | None = None):
        self.bundle = bundle
        churn = check_churn(churn)  # refused before any other setting is looked at
        self._timer = StageTimer()
        self.codec = LatentCodec(bundle, vae, batch, self._timer)
        decoder = make_gbuffer_decoder(self.codec, gbuffer_decoder, self._timer)
        window = int(window) if window is not None else _manifest_int(bundle, "train_frames", DEFAULT_WINDOW)
        overlap = int(overlap) if overlap is not None else window // 2
        self.sampling = Sampling(bundle, window, overlap, churn)
        self.max_pixels = int(max_pixels)
        self.memory_budget = int(memory_budget) if memory_budget is not None else _default_memory_budget()
        self.decomposer = Decompose(bundle, self.codec, self.sampling, decoder, buffer_batch, self._timer,
                                    guard=self.check_size)
        self.forward = Render(bundle, self.codec, self.sampling, EnvEncoder(bundle, self.codec, self.sampling, self._timer),
                              decoder=make_frame_decoder(bundle, self.codec, frame_decoder, self._timer),
                              timer=self._timer, guard=self.check_size)

    @property
    def gain(self) -> AlbedoGain:
        """The albedo-gain post-stage's part (runtime/albedo_gain.py): decompose's, and what relighting a
        decomposition applies (``gain(gbuffers, rgb, env, cameras, env_to_world) -> (gbuffers, gains)``)."""
        return self.decomposer.gain

    @gain.setter
    def gain(self, value: AlbedoGain) -> None:
        self.decomposer.gain = value

    @property
    def albedo_gains(self) -> list | None:
        """Per channel the albedo gain the last ``decompose(albedo_gain="env")`` applied (None: not run)."""
        return self.decomposer.albedo_gains

    # ---------------------------------------------------------------- settings (held by the parts)

    @property
    def vae(self) -> str:
        """The VAE choice (:data:`VAE_CHOICES`)."""
        return self.codec.vae

    @property
    def vae_encoder_graph(self) -> str:
        """The graph this renderer encodes with (per ``vae``)."""
        return self.codec.encoder_graph

    @property
    def vae_decoder_graph(self) -> str:
        """The graph this renderer decodes with (per ``vae``)."""
        return self.codec.decoder_graph

    @property
    def batch(self) -> int:
        """Images per VAE run (and frames per joint G-buffer decoder run)."""
        return self.codec.batch

    @batch.setter
    def batch(self, value: int) -> None:
        self.codec.batch = max(1, int(value))
        if isinstance(self.decomposer.decoder, JointGBufferDecoder):
            self.decomposer.decoder.batch = self.codec.batch

    @property
    def window(self) -> int:
        """Frames per denoiser window."""
        return self.sampling.window

    @window.setter
    def window(self, value: int) -> None:
        self.sampling.window = int(value)

    @property
    def overlap(self) -> int:
        """Frames shared by consecutive denoiser windows."""
        return self.sampling.overlap

    @overlap.setter
    def overlap(self, value: int) -> None:
        self.sampling.overlap = int(value)

    @property
    def churn(self) -> float:
        """EDM S_churn of the Heun sampler (0: deterministic); :mod:`runtime.denoiser` "Seeds"."""
        return self.sampling.churn

    @churn.setter
    def churn(self, value: float) -> None:
        self.sampling.churn = check_churn(value)

    @property
    def buffer_batch(self) -> int:
        """G-buffers sampled together in one denoiser batch by :meth:`decompose` (:mod:`runtime.decompose`)."""
        return self.decomposer.buffer_batch

    @buffer_batch.setter
    def buffer_batch(self, value: int) -> None:
        self.decomposer.buffer_batch = max(1, int(value))

    @property
    def frame_decoder(self) -> str:
        """How render decodes the forward latent (:data:`FRAME_DECODERS`)."""
        return self.forward.decoder.name

    @property
    def exposure_reference(self) -> float | None:
        """Env-map intensity the forward path normalises to (None: no normalisation); runtime/render.py."""
        return self.forward.exposure_reference

    def sample_latent(self, gbuffers, env, cameras=None, env_to_world=None, steps: int = 15, sampler: str = "euler",
                      seed: int = 0, gbuffer_cond=None, env_features=None, hints: bool | None = None,
                      hint_quality=None):
        """The forward model's denoised latent and its decoding inputs (:meth:`runtime.render.Render.sample_latent`)."""
        return self.forward.sample_latent(gbuffers, env, cameras, env_to_world, steps, sampler, seed, gbuffer_cond,
                                          env_features, hints, hint_quality)

    @property
    def gbuffer_decoder(self) -> str:
        """How decompose decodes G-buffer latents (:data:`GBUFFER_DECODERS`)."""
        return self.decomposer.decoder.name

    @gbuffer_decoder.setter
    def gbuffer_decoder(self, value: str) -> None:
        self.decomposer.decoder = make_gbuffer_decoder(self.codec, value, self._timer)

    @property
    def stage_timer(self):
        """The timer the stages record their (stage, seconds) into (:attr:`timings`)."""
        return self._timer

    @property
    def timings(self) -> list[tuple[str, float]]:
        """(stage, seconds) of the calls so far, in order."""
        return self._timer.records

    @timings.setter
    def timings(self, value: list[tuple[str, float]]) -> None:
        self._timer.records = value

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
        return det_input(self.bundle)

    # ---------------------------------------------------------------- bookkeeping

    def reset_timings(self) -> None:
        self._timer.reset()

    # ---------------------------------------------------------------- VAE

    def encode_images(self, imgs: np.ndarray) -> np.ndarray:
        """Images ``[N, H, W, 3]`` in [−1, 1] (H, W multiples of 8) → scaled latents ``[N, 4, h, w]``."""
        return self.codec.encode_images(imgs)

    def decode_latents(self, lat: np.ndarray) -> np.ndarray:
        """Scaled latents ``[N, 4, h, w]`` → images ``[N, 8h, 8w, 3]`` (nominally in [−1, 1])."""
        return self.codec.decode_latents(lat)

    # ---------------------------------------------------------------- inverse rendering

    def encode_rgb(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """HDR frames ``[F, H, W, 3]`` → (the scaled RGB latent ``[1, F, 4, h, w]``, padding).

        Encoded in streamed chunks of ``batch`` frames (tone map + pad per chunk)."""
        return self.decomposer.encode_rgb(rgb)

    def decompose(self, rgb: np.ndarray, buffers: Iterable[str] = GBUFFERS, steps: int = 15, sampler: str = "euler",
                  seed: int = 0, *, alpha: np.ndarray | None = None, cameras=None, env: np.ndarray | None = None,
                  env_to_world=None, rgb_latent: tuple | None = None, **options) -> dict[str, np.ndarray]:
        """Estimate G-buffers of HDR frames ``rgb [F, H, W, 3]``; only ``buffers`` are computed. The
        keywords after ``seed`` other than the inputs (``alpha``, ``cameras``, ``env``, ``env_to_world``,
        ``rgb_latent``) are :class:`DecomposeOptions`' (:meth:`run_decompose` takes them as one object).

        Returns buffer → ``[F, H, W, C]`` in the clip convention, plus ``alpha`` (coverage):
        the given ``alpha [F, H, W, 1]`` if any, else estimated from the decoded normal's
        length when the normal was asked for (absent otherwise). Depth is relative,
        Z ∈ [1, 2] (:mod:`runtime.decompose`). ``det``: the one-step deterministic model (needs
        ``inverse_unet_det`` in the bundle; ``steps``/``sampler``/``seed`` unused).
        ``rgb_latent``: the result of :meth:`encode_rgb` for these frames, to reuse it.
        ``constants``: buffer → known value (:func:`parse_constants`); such a buffer is
        returned as that value without a sampling pass, whether or not it is in ``buffers``.
        With a coverage (given or estimated) every buffer, decoded or constant, is
        premultiplied by it (DESIGN §3.2; :func:`runtime.decompose.apply_coverage`).
        ``static_scene`` (runtime/temporal.py): "auto" — where ``cameras`` (the clip's, list of
        :class:`Camera`) are known and identical and normal and depth are decoded, every pixel that
        holds still gets one value over the clip (its temporal median); "on" — the scene is declared
        static (e.g. tripod footage); "off" — per-frame values always. ``level_floor``
        (runtime/ground.py): "auto" — where ``cameras`` are given, each frame's estimated floor is
        made one level plane (DESIGN §3.3: +Y up) when it is within 30° of it; "off" — never.
        ``ensemble`` (runtime/stages/ensemble.py): "none" — one pass; "mirror" — the clip is also decomposed
        mirrored left-right and the two estimates averaged (twice the networks' time); "auto" (the default) —
        "mirror" for the full-resolution pixel network, "none" for the latent model. ``refine``
        (runtime/refine.py): "edges" — albedo, normal, roughness and metallic refined on the frames by an
        edge-aware filter, so that outlines follow the frames' edges; "none" — as decoded. ``materials``
        (runtime/materials.py): "auto" — with ``det``, where the bundle has a material head and every buffer is decoded,
        albedo, roughness and metallic re-estimated by it from the frames and the whole estimate (before the
        refinement); "head" — the same, required; "none" — as decoded. ``albedo_gain``
        (runtime/albedo_gain.py): "env" — the albedo's per-channel gain fitted against the frames under
        the clip's own env map ``env`` (with ``env_to_world``, ``cameras``), the last stage; needs albedo
        and normal among the buffers; the gains are in :attr:`albedo_gains`; "auto" — "env" where ``env`` is
        given, else "none"; "none" — exposure-invariant as estimated.
        """
        opts = DecomposeOptions(tuple(buffers), steps, sampler, seed, **options)
        light = SourceLight(np.asarray(env, np.float32), env_to_world) if env is not None else None
        return self.run_decompose(rgb, opts, alpha=alpha, cameras=cameras, light=light, rgb_latent=rgb_latent).buffers

    def run_decompose(self, rgb: np.ndarray, options: DecomposeOptions | None = None, *,
                      alpha: np.ndarray | None = None, cameras=None, light: SourceLight | None = None,
                      rgb_latent: tuple | None = None) -> DecomposeOutput:
        """:meth:`decompose` with its options as one :class:`DecomposeOptions` and ``light`` the frames' own
        (runtime/stages/albedo_gain.py ``SourceLight``) → a :class:`DecomposeOutput`: the buffers, the
        post-stages' records, the call's timings (runtime/pipelines/decompose.py ``Decompose.run``)."""
        return self.decomposer.run(rgb, options, alpha=alpha, cameras=cameras, light=light, rgb_latent=rgb_latent)

    def _decode_joint(self, lats: dict[str, np.ndarray], pads: tuple, size: tuple[int, int, int],
                      alpha_out: np.ndarray | None) -> dict[str, np.ndarray]:
        """Decode the scaled latents ``{buffer: [F, 4, h, w]}`` together with the bundle's
        gbuffer_decoder, ``batch`` frames per run; buffers not given are masked out."""
        return JointGBufferDecoder(self.bundle, self.batch, self._timer).decode(lats, pads, size, alpha_out)

    # ---------------------------------------------------------------- forward rendering

    def encode_gbuffers(self, gbuffers: dict[str, np.ndarray]) -> tuple[np.ndarray, tuple, tuple[int, int, int]]:
        """G-buffers (any subset of GBUFFERS, plus optional ``alpha``) → forward condition.

        Returns (cond ``[1, F, 5·(4+1), h, w]``: per buffer 4 latent channels then its mask,
        zeros + mask 0 for a missing buffer; the padding; (F, H, W)).
        """
        return self.forward.encode_gbuffers(gbuffers)

    def encode_env(self, env: np.ndarray, height: int, width: int, cameras=None, env_to_world=None,
                   frames: int | None = None) -> list[np.ndarray]:
        """Env map ``[He, We, 3]`` → env-encoder features (one array per UNet level).

        The three encodings (ldr, log, dir) are computed per frame at the (padded) frame
        size ``height × width`` — once per distinct (camera rotation, env rotation) —
        VAE-encoded as they are made (streamed), and fed to env_encoder in runs of
        ``window`` frames (the env encoder is per frame: train/env_encoder.py folds F into
        the batch), so one run for a clip no longer than a window.
        """
        return self.forward.encode_env(env, height, width, cameras, env_to_world, frames)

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
        hint_quality=None,
    ) -> np.ndarray:
        """Forward-render G-buffers (any subset) under the HDR env map → radiance ``[F, H, W, 3]``.

        ``cameras``: per-frame cam_to_world (list of :class:`Camera` or ``[F, 4, 4]``;
        identity if None); ``env_to_world``: ``[F, 3, 3]`` or one 3×3 (identity if None).
        Reuse across calls: ``gbuffer_cond`` = :meth:`encode_gbuffers` of these G-buffers
        (e.g. one scene under several env maps), ``env_features`` = :meth:`encode_env` of
        this env at the padded size (e.g. several material edits under one light); each
        replaces that encoding (``gbuffers`` / ``env`` are then not re-encoded). ``hint_quality``:
        the guided decoder's visibility hint (runtime/hints.py HintQuality; a :class:`Tier`'s ``hints``).
        """
        return self.forward(gbuffers, env, cameras, env_to_world, steps, sampler, seed,
                            gbuffer_cond=gbuffer_cond, env_features=env_features, hint_quality=hint_quality)

    def run_render(self, gbuffers: dict[str, np.ndarray], env: np.ndarray, options: RenderOptions | None = None, *,
                   cameras=None, env_to_world=None, gbuffer_cond: tuple | None = None,
                   env_features: list[np.ndarray] | None = None) -> RenderOutput:
        """:meth:`render` with a :class:`RenderOptions` → a :class:`RenderOutput` (radiance, the call's timings)."""
        return self.forward.run(gbuffers, env, options, cameras=cameras, env_to_world=env_to_world,
                                gbuffer_cond=gbuffer_cond, env_features=env_features)

    def relight(self, rgb: np.ndarray, env: np.ndarray, cameras=None, env_to_world=None, steps: int = 15,
                sampler: str = "euler", seed: int = 0, *, alpha: np.ndarray | None = None, hint_quality=None,
                own_env: np.ndarray | None = None, own_env_to_world=None,
                **options) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Decompose ``rgb`` into all G-buffers (the keywords other than the inputs are
        :class:`DecomposeOptions`' — ``det``, ``constants``, the post-stages' modes — as in :meth:`decompose`,
        with ``cameras``; ``own_env`` / ``own_env_to_world``: the clip's own light, which ``albedo_gain="env"``
        reads), then render them under ``env`` at ``steps`` × ``sampler`` from ``seed``.

        Returns (relit radiance ``[F, H, W, 3]``, the G-buffers used); :meth:`run_relight` returns the
        records and timings too.
        """
        opts = RelightOptions(DecomposeOptions(GBUFFERS, steps, sampler, seed, **options),
                              RenderOptions(steps, sampler, seed, hint_quality))
        light = SourceLight(np.asarray(own_env, np.float32), own_env_to_world) if own_env is not None else None
        out = self.run_relight(rgb, env, opts, cameras=cameras, env_to_world=env_to_world, alpha=alpha, light=light)
        return out.rgb, out.gbuffers

    def run_relight(self, rgb: np.ndarray, env: np.ndarray, options: RelightOptions | None = None, *, cameras=None,
                    env_to_world=None, alpha: np.ndarray | None = None,
                    light: SourceLight | None = None) -> RelightOutput:
        """:meth:`relight` with a :class:`RelightOptions` → a :class:`RelightOutput` (runtime/pipelines/relight.py)."""
        return relight(self, rgb, env, options, cameras=cameras, env_to_world=env_to_world, alpha=alpha, light=light)

    # ---------------------------------------------------------------- provenance

    def provenance(self, command: str, sampler: str, steps: int, seed: int, **extra) -> dict:
        """clip.json's ``"diffren"`` record of a command run with this renderer: the command, the version,
        the bundle, the sampling, this renderer's settings, then ``extra``."""
        from diffren.runtime import __version__

        return {"command": command, "version": __version__, "bundle": str(self.bundle.path), "sampler": sampler,
                "steps": steps, "seed": seed, "window": self.window, "overlap": self.overlap, "vae": self.vae,
                "gbuffer_decoder": self.gbuffer_decoder, "frame_decoder": self.frame_decoder,
                "exposure_reference": self.exposure_reference, "churn": self.churn, "engine": self.bundle.engine,
                "precision": self.bundle.precisions, **extra}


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


__all__: Sequence[str] = ("QUALITY_PRESETS", "Tier", "DEFAULT_QUALITY", "Renderer", "quality_preset", "MAX_FRAME_PIXELS")
