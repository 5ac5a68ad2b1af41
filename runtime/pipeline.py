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
were asked for.

Depth from :meth:`Renderer.decompose` is *relative*: the model predicts per-clip
normalised depth, decoded with ``gbuffer_decode('depth', …, (1.0, 2.0))`` to Z ∈ [1, 2]
on surfaces (0 where the coverage A is 0).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterable, Sequence

import numpy as np

from . import contract
from .bundle import Bundle
from .edm import get_sampler, initial_noise, karras_sigmas, precondition
from .encodings import ENV_ENCODINGS, depth_range, env_encodings, gbuffer_decode, gbuffer_encode, rgb_decode, rgb_encode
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
    ``timings``: (stage, seconds) of the calls so far, in order; :meth:`reset_timings`.
    """

    def __init__(self, bundle: Bundle, batch: int = 8):
        self.bundle = bundle
        self.batch = max(1, int(batch))
        self.timings: list[tuple[str, float]] = []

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
            out.append(self.bundle.run("vae_encoder", {"image": x})["latent"].astype(np.float32))
        lat = np.concatenate(out, axis=0) * np.float32(self.bundle.latent_scale)  # [N, 4, h, w]
        return _finite("vae_encoder", lat)

    def decode_latents(self, lat: np.ndarray) -> np.ndarray:
        """Scaled latents ``[N, 4, h, w]`` → images ``[N, 8h, 8w, 3]`` (nominally in [−1, 1])."""
        lat = np.asarray(lat, np.float32) / np.float32(self.bundle.latent_scale)
        out = []
        for i in range(0, lat.shape[0], self.batch):
            img = self.bundle.run("vae_decoder", {"latent": np.ascontiguousarray(lat[i:i + self.batch])})["image"]
            out.append(np.asarray(img, np.float32).transpose(0, 2, 3, 1))  # [n, H, W, 3]
        return _finite("vae_decoder", np.concatenate(out, axis=0))

    # ---------------------------------------------------------------- denoisers

    def _denoiser(self, graph: str, feeds: dict[str, np.ndarray], label: str):
        """k-diffusion style ``denoise(x, σ)`` around the raw graph F_θ (EDM preconditioning, float64)."""

        def denoise(x: np.ndarray, sigma: float) -> np.ndarray:
            c_skip, c_out, c_in, c_noise = precondition(sigma)
            x64 = np.asarray(x, np.float64)
            B = x64.shape[0]
            run = dict(feeds)
            run["x"] = (c_in * x64).astype(np.float32)
            run["c_noise"] = np.full((B,), c_noise, np.float32)
            F_x = np.asarray(self.bundle.run(graph, run)["F_x"], np.float64)
            if F_x.shape != x64.shape:
                raise DiffrenError(f"{self.bundle.graph_file(graph)}: F_x of shape {F_x.shape}, expected {x64.shape}")
            return _finite(f"{label} (σ = {sigma:.4g})", c_skip * x64 + c_out * F_x)

        return denoise

    def _sample(self, denoise, shape, steps: int, sampler: str, seed: int) -> np.ndarray:
        sample = get_sampler(sampler)
        if int(steps) < 1:
            raise DiffrenError(f"steps must be ≥ 1, got {steps}")
        b = self.bundle
        sigmas = karras_sigmas(int(steps), b.sigma_min, b.sigma_max, b.rho)
        x = initial_noise(shape, sigmas[0], seed)
        return sample(denoise, x, sigmas)

    # ---------------------------------------------------------------- inverse rendering

    def encode_rgb(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """HDR frames ``[F, H, W, 3]`` → (the scaled RGB latent ``[1, F, 4, h, w]``, padding)."""
        rgb = _check_frames("rgb", rgb, 3)
        padded, pads = pad_frames(rgb_encode(rgb), self.bundle.pad_multiple)
        with self._stage("encode rgb"):
            lat = self.encode_images(padded)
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
    ) -> dict[str, np.ndarray]:
        """Estimate G-buffers of HDR frames ``rgb [F, H, W, 3]``; only ``buffers`` are computed.

        Returns buffer → ``[F, H, W, C]`` in the clip convention, plus ``alpha`` (coverage):
        the given ``alpha [F, H, W, 1]`` if any, else estimated from the decoded normal's
        length when the normal was asked for (absent otherwise). Depth is relative,
        Z ∈ [1, 2] (module docstring). ``det``: the one-step deterministic model (needs
        ``inverse_unet_det`` in the bundle; ``steps``/``sampler``/``seed`` unused).
        ``rgb_latent``: the result of :meth:`encode_rgb` for these frames, to reuse it.
        """
        buffers = list(dict.fromkeys(buffers))
        bad = [b for b in buffers if b not in GBUFFERS]
        if bad or not buffers:
            raise DiffrenError(f"unknown G-buffer '{bad[0] if bad else ''}'; choose from {', '.join(GBUFFERS)}")
        get_sampler(sampler)  # fail before any work
        if not det and int(steps) < 1:
            raise DiffrenError(f"steps must be ≥ 1, got {steps}")
        rgb = _check_frames("rgb", rgb, 3)
        if alpha is not None:
            alpha = _check_frames("alpha", alpha, 1)
            if alpha.shape[:3] != rgb.shape[:3]:
                raise DiffrenError(f"alpha: shape {alpha.shape} does not match rgb {rgb.shape}")
        graph = "inverse_unet_det" if det else "inverse_unet"
        if det and not self.bundle.has_graph(graph):
            raise DiffrenError(f"{self.bundle.path}: bundle has no deterministic model (inverse_unet_det)")

        cond, pads = rgb_latent if rgb_latent is not None else self.encode_rgb(rgb)  # [1, F, 4, h, w], once
        out: dict[str, np.ndarray] = {}
        images: dict[str, np.ndarray] = {}
        for b in GBUFFERS:  # fixed order: results do not depend on the order asked
            if b not in buffers:
                continue
            k = GBUFFERS.index(b)
            feeds = {"cond": cond, "domain": np.full((1,), k, np.int64)}
            denoise = self._denoiser(graph, feeds, f"decompose {b}")
            with self._stage(f"{b}: sampling"):
                if det:
                    x_det = (initial_noise(cond.shape, self.bundle.sigma_det, stream_seed(seed, 0, k))
                             if self.det_input == "noise" else np.zeros(cond.shape))
                    lat = denoise(x_det.astype(np.float32), self.bundle.sigma_det).astype(np.float32)
                else:
                    lat = self._sample(denoise, cond.shape, steps, sampler, stream_seed(seed, 0, k))
            with self._stage(f"{b}: vae decode"):
                img = crop_frames(self.decode_latents(lat[0]), pads)  # [F, H, W, 3] in [−1, 1]
            images[b] = img
            out[b] = gbuffer_decode(b, img, RELATIVE_DEPTH)

        if alpha is None and "normal" in images:
            length = np.linalg.norm(np.clip(images["normal"], -1.0, 1.0), axis=-1, keepdims=True)
            alpha = (length > 0.5).astype(np.float32)  # gbuffer_decode's background threshold
        if alpha is not None:
            if "normal" in out:  # where A says covered, trust A over gbuffer_decode's length threshold
                img = np.clip(images["normal"], -1.0, 1.0)
                out["normal"] = (img / np.maximum(np.linalg.norm(img, axis=-1, keepdims=True), 1e-6)).astype(np.float32)
            out = {b: _apply_coverage(b, v, alpha) for b, v in out.items()}
            out["alpha"] = alpha
        for b, v in out.items():
            _finite(f"decompose {b}", v)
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
        arrays = {b: _check_frames(b, gbuffers[b], len(BUFFER_CHANNELS[b])) for b in present}
        F, H, W = arrays[present[0]].shape[:3]
        for b, a in arrays.items():
            if a.shape[:3] != (F, H, W):
                raise DiffrenError(f"{b}: shape {a.shape} does not match {present[0]} {arrays[present[0]].shape}")
        alpha = gbuffers.get("alpha")
        if alpha is not None:
            alpha = _check_frames("alpha", alpha, 1)
        imgs = []
        for b in present:
            nf = depth_range(arrays[b], alpha) if b == "depth" else None
            imgs.append(gbuffer_encode(b, arrays[b], nf))
        stacked = np.concatenate(imgs, axis=0)  # [len(present)·F, H, W, 3], buffer-major
        padded, pads = pad_frames(stacked, self.bundle.pad_multiple)
        with self._stage("render: encode g-buffers"):
            lat = self.encode_images(padded)  # [len(present)·F, 4, h, w]
        h, w = lat.shape[-2:]
        C = contract.LATENT_CHANNELS
        cond = np.zeros((1, F, contract.FORWARD_COND_CHANNELS, h, w), np.float32)
        for i, b in enumerate(present):
            k = GBUFFERS.index(b)
            cond[0, :, k * (C + 1):k * (C + 1) + C] = lat[i * F:(i + 1) * F]
            cond[0, :, k * (C + 1) + C] = 1.0  # mask: buffer present
        return cond, pads, (F, H, W)

    def encode_env(self, env: np.ndarray, height: int, width: int, cameras=None, env_to_world=None,
                   frames: int | None = None) -> list[np.ndarray]:
        """Env map ``[He, We, 3]`` → env-encoder features (one array per UNet level).

        The three encodings (ldr, log, dir) are computed per frame at the (padded) frame
        size ``height × width`` — once per distinct (camera rotation, env rotation) —
        VAE-encoded, and fed to env_encoder once.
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
        with self._stage("render: env encodings"):
            imgs = []
            for f in uniq:
                enc = env_encodings(env, height, width, cams[f], rots[f])
                imgs.extend(enc[n] for n in ENV_ENCODINGS)
            imgs = np.stack(imgs)  # [U·3, H, W, 3]
        with self._stage("render: encode env"):
            lat = self.encode_images(imgs)  # [U·3, 4, h, w]
        h, w = lat.shape[-2:]
        lat = lat.reshape(len(uniq), contract.ENV_CHANNELS, h, w)[np.asarray(keys)]  # [F, 12, h, w]: ldr‖log‖dir
        with self._stage("render: env encoder"):
            feats = self.bundle.run("env_encoder", {"env": lat[None]})
        names = contract.env_feat_names(self.bundle.env_levels)
        return [_finite("env_encoder", np.asarray(feats[n], np.float32)) for n in names]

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
        denoise = self._denoiser("forward_unet", feeds, "render")
        shape = (1, F, contract.LATENT_CHANNELS) + cond.shape[-2:]
        with self._stage("render: sampling"):
            lat = self._sample(denoise, shape, steps, sampler, stream_seed(seed, 1))
        with self._stage("render: vae decode"):
            img = crop_frames(self.decode_latents(lat[0]), pads)
        return _finite("render", rgb_decode(img))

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
    ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Decompose ``rgb`` into all G-buffers, then render them under ``env``.

        Returns (relit radiance ``[F, H, W, 3]``, the G-buffers used).
        """
        gb = self.decompose(rgb, GBUFFERS, steps, sampler, seed, det=det, alpha=alpha)
        return self.render(gb, env, cameras, env_to_world, steps, sampler, seed), gb


def _apply_coverage(name: str, buf: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Impose DESIGN §3.2 on a decoded buffer: 0 where A = 0; normal = A × unit normal;
    depth = A × Z (buffers are premultiplied by coverage)."""
    covered = alpha > 0
    if name in ("normal", "depth"):
        return np.where(covered, buf * alpha, 0.0).astype(np.float32)
    return np.where(covered, buf, 0.0).astype(np.float32)


__all__: Sequence[str] = (
    "QUALITY_PRESETS", "DEFAULT_QUALITY", "RELATIVE_DEPTH", "Renderer", "quality_preset", "stream_seed",
    "pad_frames", "crop_frames", "pad_amounts",
)
