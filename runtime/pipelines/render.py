"""The forward render stage: G-buffers + HDR env map → radiance, and the env encoding.

Encode once, reuse (DESIGN §5): the G-buffer latents and the env-encoder features are
computed once per clip (env encodings once per distinct camera rotation / env rotation)
and serve every step of the forward sampling; both can be passed in precomputed
(``gbuffer_cond``, ``env_features``) to render one scene under several env maps or several
edits under one light.

The forward model's inputs besides ``x`` / ``c_noise`` are its *feeds*: ``cond`` (the
G-buffer condition, :meth:`runtime.codec.LatentCodec.encode_gbuffers`), ``env_feat_k``
(:class:`EnvEncoder`), and those of any ``conditions`` given to :class:`Render` (objects
with ``feeds(guide, pads, size) -> {name: array}``, e.g. VAE-encoded shading hints
computed from the G-buffers and the env map). The latent is decoded by a frame decoder of
:mod:`runtime.decoders` (default :class:`runtime.decoders.VAEFrameDecoder`), which sees the
same ``guide``: the full-resolution G-buffers, env map, cameras and env rotations. The
conditions run first and may add to ``guide`` what a guided decoder reads as well (e.g. the
full-resolution hints they computed), so such inputs are computed once.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from diffren.runtime import contract
from diffren.runtime.models.bundle import Bundle
from diffren.runtime.checks import check_frames, finite
from diffren.runtime.models.codec import LatentCodec
from diffren.runtime.models.frame_decoders import VAEFrameDecoder
from diffren.runtime.diffusion.denoiser import Sampling, stream_seed
from diffren.runtime.diffusion.edm import get_sampler
from diffren.runtime.encodings import env_encodings
from diffren.runtime.errors import DiffrenError
from diffren.runtime.geometry import camera_matrices, env_rotations
from diffren.runtime.io.formats import BUFFER_CHANNELS, GBUFFERS
from diffren.runtime.models.frame_decoders import HintGuide
from diffren.runtime.geometry import camera_fovs
from diffren.runtime.shading.hints import exposure_scale
from diffren.runtime.timing import StageTimer

#: The forward model (bundle graph name).
FORWARD_GRAPH = "forward_unet"
#: One worker computes a render's radiance hints (numpy) while the calling thread runs the
#: encoders and the denoiser (onnxruntime): the two are independent until the frame decoder.
_HINT_POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="diffren-hints")


class EnvEncoder:
    """Env map → the env encoder's features, through ``codec`` and the bundle's ``env_encoder``
    graph, in runs of ``sampling.window`` frames."""

    graph = "env_encoder"

    def __init__(self, bundle: Bundle, codec: LatentCodec, sampling: Sampling, timer: StageTimer | None = None):
        self.bundle, self.codec, self.sampling = bundle, codec, sampling
        self.timer = timer if timer is not None else codec.timer

    def encode(self, env: np.ndarray, height: int, width: int, cameras=None, env_to_world=None,
               frames: int | None = None) -> list[np.ndarray]:
        """:meth:`runtime.pipeline.Renderer.encode_env`."""
        env = np.asarray(env, np.float32)
        if env.ndim != 3 or env.shape[-1] != 3:
            raise DiffrenError(f"env: expected an equirect map [He, We, 3], got shape {env.shape}")
        if not np.all(np.isfinite(env)):
            raise DiffrenError("env: holds NaN/Inf values")
        F = frames if frames is not None else (len(cameras) if cameras is not None else 1)
        cams = camera_matrices(cameras, F)
        rots = env_rotations(env_to_world, F)
        # ldr / log depend on the env rotation alone and dir on the camera rotation alone, so each is
        # made and encoded once per distinct rotation it depends on (a fixed camera under a turning
        # env map shares one dir image; a moving camera under a fixed env, one ldr and one log)
        light_of = _distinct([rots[f] for f in range(F)])
        view_of = _distinct([cams[f, :3, :3] for f in range(F)])
        lights = [light_of.index(u) for u in range(max(light_of) + 1)]  # a frame of each distinct light
        views = [view_of.index(u) for u in range(max(view_of) + 1)]

        def images():
            for f in lights:
                enc = env_encodings(env, height, width, cams[f], rots[f], parts=("ldr", "log"))
                yield np.stack([enc["ldr"], enc["log"]])
            for f in views:
                yield env_encodings(env, height, width, cams[f], rots[f], parts=("dir",))["dir"][None]

        with self.timer.stage("render: env encodings + encode env"):  # streamed: 2 images per light, 1 per view
            lat = self.codec.encode_stream(images())  # [2·L + V, 4, h, w]
        h, w = lat.shape[-2:]
        L = len(lights)
        ldr_log = lat[:2 * L].reshape(L, 2 * contract.LATENT_CHANNELS, h, w)
        dirs = lat[2 * L:]
        lat = np.concatenate([ldr_log[np.asarray(light_of)], dirs[np.asarray(view_of)]], axis=1)  # [F, 12, h, w]
        names = contract.env_feat_names(self.bundle.env_levels)
        window = self.sampling.window
        with self.timer.stage("render: env encoder"):  # a per-frame network (train/env_encoder.py): window-sized runs
            parts = [self.bundle.run(self.graph, {"env": lat[None, s:s + window]}) for s in range(0, F, window)]
            feats = {n: np.concatenate([np.asarray(p[n], np.float32) for p in parts], axis=1) for n in names}
        return [finite(self.graph, feats[n]) for n in names]


def _distinct(mats: list) -> list[int]:
    """The index of each matrix's first equal (to 1e-9) among ``mats``, numbered in order of appearance."""
    first: dict[bytes, int] = {}
    return [first.setdefault(np.round(np.asarray(m, np.float64), 9).tobytes(), len(first)) for m in mats]


def check_env(env: np.ndarray) -> np.ndarray:
    env = np.asarray(env, np.float32)
    if env.ndim != 3 or env.shape[-1] != 3:
        raise DiffrenError(f"env: expected an equirect map [He, We, 3], got shape {env.shape}")
    if not np.all(np.isfinite(env)):
        raise DiffrenError("env: holds NaN/Inf values")
    return env


@dataclass(frozen=True)
class RenderOptions:
    """What a forward render does, validated when made: the forward model's ``steps`` × ``sampler`` from
    ``seed``, and the guided decoder's visibility hint ``hint_quality`` (runtime/shading/hints.py
    ``HintQuality``; None: its default)."""

    steps: int = 15
    sampler: str = "euler"
    seed: int = 0
    hint_quality: object = None

    def __post_init__(self):
        get_sampler(self.sampler)
        if int(self.steps) < 1:
            raise DiffrenError(f"steps must be ≥ 1, got {self.steps}")


@dataclass
class RenderOutput:
    """A forward render: radiance ``rgb [F, H, W, 3]`` and the (stage, seconds) of the call."""

    rgb: np.ndarray
    timings: list


@dataclass
class RenderInputs:
    """What decoding a sampled latent needs (:meth:`Render.sample_latent`)."""

    pads: tuple
    size: tuple[int, int, int]
    k: float  # exposure factor: the networks saw k·env
    guide: np.ndarray | None  # the guided decoder's input [F, H, W, GUIDE_CHANNELS], if computed
    guide_all: dict  # the stage's full guide (G-buffers, normalised env, cameras, …)


class Render:
    """Forward rendering with the bundle's forward model.

    Parts: ``codec`` (G-buffer condition), ``sampling``, ``env_encoder`` (default an
    :class:`EnvEncoder` on the same parts), ``decoder`` (a frame decoder, default
    :class:`runtime.decoders.VAEFrameDecoder`), ``conditions`` (more feeds, module
    docstring). ``guard(frames, height, width, what)``: refuses inputs too large before any work.
    """

    def __init__(self, bundle: Bundle, codec: LatentCodec, sampling: Sampling, env_encoder: EnvEncoder | None = None,
                 decoder=None, conditions: Sequence = (), timer: StageTimer | None = None,
                 guard: Callable[[int, int, int, str], None] | None = None):
        self.bundle, self.codec, self.sampling = bundle, codec, sampling
        self.timer = timer if timer is not None else codec.timer
        self.env_encoder = env_encoder if env_encoder is not None else EnvEncoder(bundle, codec, sampling, self.timer)
        self.decoder = decoder if decoder is not None else VAEFrameDecoder(codec, self.timer)
        self.conditions = list(conditions)
        self.guard = guard
        self.hints = HintGuide(self.timer, getattr(bundle, "threads", 1))

    def encode_gbuffers(self, gbuffers: dict[str, np.ndarray]) -> tuple[np.ndarray, tuple, tuple[int, int, int]]:
        """:meth:`runtime.pipeline.Renderer.encode_gbuffers`: checks, then the codec's encoding."""
        present = [b for b in GBUFFERS if b in gbuffers and gbuffers[b] is not None]
        unknown = [b for b in gbuffers if b not in GBUFFERS and b not in BUFFER_CHANNELS]
        if unknown:
            raise DiffrenError(f"unknown buffer '{unknown[0]}'; G-buffers are {', '.join(GBUFFERS)}")
        if not present:
            raise DiffrenError(f"render needs at least one G-buffer ({', '.join(GBUFFERS)})")
        if self.guard is not None:
            for b in present:
                sh = np.shape(gbuffers[b])
                if len(sh) == 4:
                    self.guard(sh[0], sh[1], sh[2], b)
        arrays = {b: check_frames(b, gbuffers[b], len(BUFFER_CHANNELS[b])) for b in present}
        size = arrays[present[0]].shape[:3]
        for b, a in arrays.items():
            if a.shape[:3] != size:
                raise DiffrenError(f"{b}: shape {a.shape} does not match {present[0]} {arrays[present[0]].shape}")
        alpha = gbuffers.get("alpha")
        if alpha is not None:
            alpha = check_frames("alpha", alpha, 1)
        return self.codec.encode_gbuffers(arrays, alpha, stage="render: encode g-buffers")

    @property
    def exposure_reference(self) -> float | None:
        """The env-map intensity the forward models were trained at (manifest ``exposure_reference``,
        runtime/hints.py :func:`exposure_scale`); None: the bundle predates exposure normalisation."""
        ref = self.bundle.manifest.get("exposure_reference")
        return None if ref is None else float(ref)

    def exposure_factor(self, env: np.ndarray) -> float:
        """k with exposure_scale(k·env) = exposure_reference: the env map the networks see is k·env
        and their output is divided by k, so render(c·E) = c·render(E) for any c > 0 (1 without a reference)."""
        ref = self.exposure_reference
        return 1.0 if ref is None else ref / exposure_scale(env)

    def encode_env(self, env: np.ndarray, height: int, width: int, cameras=None, env_to_world=None,
                   frames: int | None = None) -> list[np.ndarray]:
        """Env-encoder features of the exposure-normalised env map (:meth:`exposure_factor`)."""
        env = check_env(env)
        return self.env_encoder.encode(env * np.float32(self.exposure_factor(env)), height, width, cameras,
                                       env_to_world, frames)

    def sample_latent(self, gbuffers: dict[str, np.ndarray], env: np.ndarray, cameras=None, env_to_world=None,
                      steps: int = 15, sampler: str = "euler", seed: int = 0, gbuffer_cond: tuple | None = None,
                      env_features: list[np.ndarray] | None = None,
                      hints: bool | None = None, hint_quality=None) -> tuple[np.ndarray, RenderInputs]:
        """The forward model's denoised scaled latent ``[F, 4, h, w]`` and what decoding it needs
        (:class:`RenderInputs`: padding, size, exposure factor k, and the guide, which holds the
        guided decoder's full-resolution input when the frame decoder reads one, or ``hints`` is True,
        computed at ``hint_quality``: runtime/hints.py HintQuality, None for the default)."""
        get_sampler(sampler)
        env = check_env(env)
        k = self.exposure_factor(env)
        guide = {"gbuffers": gbuffers, "env": env * np.float32(k), "cameras": cameras, "env_to_world": env_to_world,
                 "hint_quality": hint_quality}
        pending = None
        if hints if hints is not None else getattr(self.decoder, "needs_hints", False):
            F = next(np.shape(v)[0] for v in gbuffers.values() if v is not None) if gbuffers else gbuffer_cond[2][0]
            job = lambda: self.hints.compute(guide, camera_matrices(cameras, F), env_rotations(env_to_world, F),  # noqa: E731
                                             camera_fovs(cameras, F))
            if self.conditions:  # a condition reads the hints: they come first
                guide["guide"] = job()
            else:  # only the frame decoder reads them: numpy computes them while onnxruntime encodes and samples
                pending = _HINT_POOL.submit(job)
        try:
            cond, pads, (F, H, W) = gbuffer_cond if gbuffer_cond is not None else self.encode_gbuffers(gbuffers)
            Hp, Wp = H + pads[0] + pads[1], W + pads[2] + pads[3]
            feats = env_features if env_features is not None else self.encode_env(env, Hp, Wp, cameras, env_to_world,
                                                                                  frames=F)
            feeds = {"cond": cond}
            feeds.update(zip(contract.env_feat_names(self.bundle.env_levels), feats))
            for c in self.conditions:
                feeds.update(c.feeds(guide, pads, (F, H, W)))
            denoise = self.sampling.denoiser(FORWARD_GRAPH, feeds, F, "render")
            shape = (1, F, contract.LATENT_CHANNELS) + cond.shape[-2:]
            with self.timer.stage("render: sampling"):
                lat = self.sampling.sample(denoise, shape, steps, sampler, stream_seed(seed, 1))
        except BaseException:
            if pending is not None:  # the inputs' own error wins: the hints are waited for, their outcome dropped
                wait([pending])
            raise
        if pending is not None:
            guide["guide"] = pending.result()  # re-raises what the hints raised
        prep = RenderInputs(pads, (F, H, W), k, guide.get("guide"), guide)
        return lat[0], prep

    def __call__(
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
        """:meth:`runtime.pipeline.Renderer.render`: :meth:`sample_latent`, then the frame decoder,
        then the exposure factor divided back out."""
        lat, prep = self.sample_latent(gbuffers, env, cameras, env_to_world, steps, sampler, seed, gbuffer_cond,
                                       env_features, hint_quality=hint_quality)
        rgb = self.decoder.decode(lat, prep.pads, prep.size, prep.guide_all)
        if prep.k != 1.0:
            rgb = rgb * np.float32(1.0 / prep.k)
        return finite("render", rgb)

    def run(self, gbuffers: dict[str, np.ndarray], env: np.ndarray, options: RenderOptions | None = None, *,
            cameras=None, env_to_world=None, gbuffer_cond: tuple | None = None,
            env_features: list[np.ndarray] | None = None) -> RenderOutput:
        """:meth:`__call__` with a :class:`RenderOptions`; the radiance with the call's timings."""
        o = options if options is not None else RenderOptions()
        n0 = len(self.timer.records)
        rgb = self(gbuffers, env, cameras, env_to_world, o.steps, o.sampler, o.seed, gbuffer_cond=gbuffer_cond,
                   env_features=env_features, hint_quality=o.hint_quality)
        return RenderOutput(rgb, list(self.timer.records[n0:]))


__all__ = ("FORWARD_GRAPH", "EnvEncoder", "Render", "RenderOptions", "RenderOutput")
