"""The albedo's gain from the clip's own light (a decompose post-stage, issue 12; ``--albedo-gain env``).

From the frames alone the albedo's scale is open: a surface twice as bright is as well explained by
twice the light as by twice the albedo, and decompose is exposure-invariant by design (it divides
its input by one robust statistic), so the networks guess the scale from the training scenes'
priors. Measured on the shipped bundle: about 2 dB of the albedo's PSNR is that one gain per clip
(results/albedo_gain_heldout.md). Where the clip's env map is known (clip.json ``"env"``: a rendered clip, or a
capture with a light probe in the frames' units), the light is not something to infer, and the
albedo's gain per colour channel follows from the frames.

:class:`AlbedoGain` renders the estimated buffers twice with the classic renderer of the radiance
hints (runtime/hints.py: split-sum IBL with screen-space shadows, the ``--quality preview``
image), once with the estimated albedo and once with albedo 0. That composite is linear in the
albedo (its diffuse term is albedo × irradiance × visibility, the metals' specular F0 is the albedo),
so the render of g·albedo is P₀ + g·(P₁ − P₀), and each channel's gain is the median over covered
pixels of (V − P₀) / (P₁ − P₀), the frames V against the two renders. A median, because the classic
render misses interreflections and part of the shadows, and the estimate's materials are wrong on
whole objects: each such pixel gives a wrong ratio, and most pixels do not. The albedo is then
multiplied by the gains and clipped to its range [0, 1] (premultiplied: [0, A]).

A gain per channel (``per_channel=True``, the default), because the light's colour is known too: the
frames hold albedo × the light's colour, and networks that do not see the light bake that colour into
the albedo. On the demo's sample clip a magenta light (mean RGB 0.25 / 0.08 / 0.14) over a pale-green
sphere gives a pink estimate; the fit's gains 1.12 / 2.52 / 1.18 give the sphere back its green
(measured 2026-12-20). ``per_channel=False`` fits one gain for the three channels.

**Per pixel** (``pixel_limit``, 1.5 by default). After the gain, what the render of g·albedo,
P₀ + g·(P₁ − P₀), still misses at each pixel is the ratio (V − P₀)/(g·(P₁ − P₀)); the albedo is
multiplied by it, clipped to [1/``pixel_limit``, ``pixel_limit``] (no further renders: the two above
give it). The frames hold what the networks' 8×-downsampled latents blur, at full resolution: the
floor's checker, a torus's hole, a pattern on a ball; the clip keeps the classic render's errors
(interreflections, its screen-space shadows) from turning into more than a 1.5× change, and the
frames' own noise comes with it. Measured, with the gain (``python experiments/classic_priors_check.py
pixel-limit SPLIT``, results/pixel_limit_*.md; the limit chosen on the tuning split): tuning
albedo PSNR 17.57 → 18.08 dB, si-PSNR 18.99 → 19.45, grey chroma 0.112 → 0.086; then once on the
held-out split 19.67 → 20.31 dB, 20.72 → 21.34, 0.091 → 0.077. A limit of 2 scored less on both
(17.83 / 20.09 dB), and so did a 3×3 median of the ratio (17.90 / 20.14 dB) against the frames' noise.
``pixel_limit=None``: the gain alone.

With the env map known, the albedo follows the frames' exposure: decompose(k·V) gives k× the
albedo (until it clips), as it physically should for a known light. So ``diffren decompose``'s
default is ``none`` (exposure-invariant, and always so for footage, which has no env map), while
``diffren relight`` defaults to ``auto``: where the clip has its own env map, its albedo gets the
scale the known light implies.

Measured (``python experiments/albedo_gain_check.py SPLIT``, results/albedo_gain_{tune,heldout}.md;
default decomposition with the clip's coverage and cameras): tuning split (24 clips) albedo PSNR
16.37 → 17.57 dB (one gain for all channels: 17.39), then once on the held-out split (16 clips) 17.29 →
19.67 dB (one gain: 19.32), si-PSNR 20.65 → 20.72, grey-albedo chroma 0.099 → 0.091. It is a median
over a clip: it is wrong on clips where the classic render and the estimate disagree most (held-out
clip_00014: 21.96 → 18.24 dB).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffren.runtime.errors import DiffrenError

#: ``--albedo-gain`` choices: "env" — fit it against the clip's own env map (required); "auto" — where the clip
#: has one (``diffren relight``'s default), else as "none"; "none" — exposure-invariant as estimated
#: (``diffren decompose``'s default).
ALBEDO_GAIN_MODES = ("none", "env", "auto")
#: Fewest covered pixels with a usable ratio a channel needs before its gain is fitted.
MIN_PIXELS = 200


def albedo_renders(gbuffers: dict, env: np.ndarray, cameras, env_to_world=None,
                   threads: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(P₁, P₀): the classic composite (runtime/hints.py ``preview_render``) of the buffers as they are
    and with albedo 0. The composite is linear in the albedo, so the render of g·albedo is
    P₀ + g·(P₁ − P₀). Albedo 0 has no diffuse term and only the dielectric F0; its composite has no
    visibility factor (A·(diffuse·visibility + specular) + (1 − A)·background), so no depth is needed."""
    from diffren.runtime.shading.hints import preview_render

    P1 = preview_render(gbuffers, env, cameras, env_to_world, threads=threads)
    zero = {k: v for k, v in gbuffers.items() if k != "depth"}
    zero["albedo"] = np.zeros_like(np.asarray(gbuffers["albedo"], np.float32))
    return P1, preview_render(zero, env, cameras, env_to_world, threads=threads)


@dataclass
class AlbedoGain:
    """Fit and apply the albedo's per-channel gain, then its per-pixel residual, against the clip's own
    light (module docstring).
    ``gain_range``: the largest correction either way (a ratio outside it means the renders cannot
    explain the frames: the channel is left alone); ``min_signal``: the smallest albedo-driven part
    P₁ − P₀ of a pixel, relative to the frames' median, for its ratio to count."""

    gain_range: tuple[float, float] = (1.0 / 16.0, 16.0)
    min_signal: float = 1e-3
    per_channel: bool = True
    #: per pixel, the residual of the classic render after the gain, clipped to [1/limit, limit]
    #: (module docstring, "Per pixel"; chosen on the tuning split); None: the per-channel gain only
    pixel_limit: float | None = 1.5

    def __post_init__(self):
        if self.pixel_limit is not None and not float(self.pixel_limit) > 1.0:
            raise DiffrenError(f"albedo gain: pixel_limit must be > 1 (or None: the gain only), got {self.pixel_limit}")

    def fit(self, gbuffers: dict, rgb: np.ndarray, env: np.ndarray, cameras, env_to_world=None,
            threads: int = 1) -> list[float | None]:
        """Per channel (R, G, B) the gain, or None where it could not be fitted."""
        return self._fit(gbuffers, rgb, env, cameras, env_to_world, threads)[0]

    def _fit(self, gbuffers: dict, rgb: np.ndarray, env: np.ndarray, cameras, env_to_world=None,
             threads: int = 1) -> tuple[list[float | None], np.ndarray, np.ndarray]:
        """(:meth:`fit`'s gains, the per-pixel ratio (V − P₀)/(P₁ − P₀) ``[F, H, W, 3]``, where it is usable)."""
        if gbuffers.get("albedo") is None or gbuffers.get("normal") is None:
            raise DiffrenError("--albedo-gain env needs the albedo and the normals (decompose them too)")
        rgb = np.asarray(rgb, np.float32)
        P1, P0 = albedo_renders(gbuffers, env, cameras, env_to_world, threads)
        alpha = gbuffers.get("alpha")
        cover = (np.asarray(alpha, np.float32)[..., 0] > 0.5 if alpha is not None
                 else np.linalg.norm(np.asarray(gbuffers["normal"], np.float32), axis=-1) > 0.5)
        D = P1 - P0
        floor = self.min_signal * max(float(np.median(rgb[cover])) if cover.any() else 0.0, 1e-12)
        ok = cover[..., None] & (D > floor) & np.isfinite(rgb)
        ratio = (rgb - P0) / np.where(ok, D, 1.0)
        groups = [[c] for c in range(3)] if self.per_channel else [[0, 1, 2]]
        gains: list[float | None] = []
        for chans in groups:
            sel = ok[..., chans]
            if np.count_nonzero(sel) < MIN_PIXELS * len(chans):
                gains.append(None)
                continue
            g = float(np.median(ratio[..., chans][sel]))
            gains.append(g if self.gain_range[0] <= g <= self.gain_range[1] else None)
        return (gains * 3 if not self.per_channel else gains), ratio, ok

    def __call__(self, gbuffers: dict, rgb: np.ndarray, env: np.ndarray, cameras, env_to_world=None,
                 threads: int = 1) -> tuple[dict, list[float | None]]:
        """→ (the buffers with the albedo multiplied by the fitted gains and, where ``pixel_limit`` is set,
        by each pixel's clipped residual ratio, then clipped to [0, A]; the gains). A channel whose gain
        could not be fitted is left as it is, per pixel too."""
        gains, ratio, ok = self._fit(gbuffers, rgb, env, cameras, env_to_world, threads)
        out = dict(gbuffers)
        g = np.array([1.0 if x is None else x for x in gains], np.float32)
        scale = g
        if self.pixel_limit is not None:  # the render of g·albedo is P₀ + g·(P₁ − P₀): its residual ratio per pixel
            use = ok & np.array([x is not None for x in gains])
            lim = np.float32(self.pixel_limit)
            scale = (g * np.where(use, np.clip(ratio / g, 1.0 / lim, lim), 1.0)).astype(np.float32)
        top = np.asarray(gbuffers["alpha"], np.float32) if gbuffers.get("alpha") is not None else np.float32(1.0)
        out["albedo"] = np.minimum(np.asarray(gbuffers["albedo"], np.float32) * scale, top).astype(np.float32)
        return out, gains


@dataclass
class SourceLight:
    """The light a clip's frames were captured under: an env map ``[He, We, 3]`` in the frames' units,
    its ``env_to_world`` (None: identity) and how clip.json names it (``label``)."""

    env: np.ndarray
    env_to_world: np.ndarray | None = None
    label: str = "the clip's own env map"


@dataclass
class AlbedoGainRecord:
    """What the albedo-gain stage did: per channel the gain (None: not fitted), the per-pixel limit, the light."""

    gains: list
    pixel_limit: float | None
    light: str
    key = "albedo_gain"

    def to_json(self) -> dict:
        return {"gains_rgb": [None if g is None else round(float(g), 4) for g in self.gains],
                "pixel_limit": self.pixel_limit, "light": self.light,
                "how": "per-channel gain fitted against the frames under that light, then each pixel's residual "
                       "ratio within [1/pixel_limit, pixel_limit] (runtime/albedo_gain.py)"}


def gain_mode(mode: str, light: SourceLight | None) -> str:
    """``--albedo-gain`` resolved: "auto" is "env" where the light is known, else "none"."""
    return ("env" if light is not None else "none") if mode == "auto" else mode


class AlbedoGainStage:
    """The albedo gain as a post-stage, ``stage(buffers, ctx) -> (buffers, record)`` (runtime/stages/base.py),
    the last one (after the coverage): with ``ctx.options.albedo_gain`` "env" (or "auto" where ``ctx.light``
    is known), :class:`AlbedoGain` (``part``) fitted against the frames as given, ``ctx.frames``."""

    key = "albedo_gain"

    def __init__(self, part: AlbedoGain | None = None):
        self.part = part if part is not None else AlbedoGain()

    def __call__(self, buffers: dict, ctx) -> tuple[dict, AlbedoGainRecord | None]:
        light = ctx.light
        if gain_mode(ctx.options.albedo_gain, light) != "env":
            return buffers, None
        if light is None:
            raise DiffrenError("--albedo-gain env needs the clip's own env map (clip.json \"env\")")
        with ctx.timer.stage("albedo gain"):
            out, gains = self.part(buffers, ctx.frames, np.asarray(light.env, np.float32), ctx.cameras,
                                   light.env_to_world, threads=ctx.threads)
        return out, AlbedoGainRecord(gains, self.part.pixel_limit, light.label)


__all__ = ("ALBEDO_GAIN_MODES", "AlbedoGain", "AlbedoGainRecord", "AlbedoGainStage", "MIN_PIXELS", "SourceLight",
           "albedo_renders", "gain_mode")
