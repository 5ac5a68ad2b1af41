"""Radiance hints: per-pixel classic shading of G-buffers under an env map, for a whole clip at once.

What the forward renderer's networks get for free (DiLightNet, Zeng et al. SIGGRAPH 2024;
Deep Shading, Nalbach et al. 2017): the light transport a classic renderer already knows,
so that the networks model only what remains (shadows it misses, interreflection, glossy
bounce, texture the latent space loses). Kept apart rather than summed:

* ``diffuse``   — k_d · E(n)/π, k_d = (1 − metallic)·base colour, E from 9 SH coefficients
  (Ramamoorthi & Hanrahan 2001), unshadowed;
* ``specular``  — split-sum: GGX-prefiltered radiance along the mirror direction at the
  pixel's roughness × (F0·A + B) from the DFG table (Karis 2013; runtime/classic.py);
* ``visibility``— the share of the diffuse irradiance not occluded in the depth buffer: ``LIGHTS``
  screen-space shadow rays per pixel (``STEPS`` steps each), split between the env map's bright
  texels and its sky, each stratum weighted by its exact share (runtime/shading/visibility.py);
  1 where no depth is given;
* ``background``— the env map along each camera ray (what A = 0 pixels show);
* ``composite`` — A·(diffuse·visibility + specular) + (1 − A)·background, the visibility taken per colour
  channel (the bright lights' and the sky's shares of each channel's irradiance, each times its own
  visibility: a sun's shadow keeps the sky's colour): the classic image the guided decoder starts from
  (split-sum with screen-space shadows). Where nothing is occluded it is split-sum exactly.

Cost (the point of this module): the env map is prepared once per map (SH, a small GGX pyramid stored
at one resolution, the light strata; cached by content), and every per-pixel
step runs once over all frames of the clip (no Python loop over frames or pixels).

Exposure (DESIGN §4, "exposure-normalised by one scalar"): transport is linear in the env
map, so :func:`exposure_scale` gives one scalar s of the env map (its mean luminance over
the sphere) and the hints of E/s equal the hints of E divided by s; the networks see E/s
and their output is multiplied back by s (render(k·E) = k·render(E)).
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from diffren.runtime.shading.classic import _SH_BAND, _lut_lookup, _solid_angles, camera_rays, dfg_lut, ggx_d, sh9_basis
from diffren.runtime.shading.visibility import LightStrata, estimate_visibility, light_strata
from diffren.runtime.encodings import equirect_directions, resample_env, sample_env

#: Hint names and channel counts, in the order the guided decoder reads them.
HINTS: dict[str, int] = {"diffuse": 3, "specular": 3, "visibility": 1, "background": 3, "composite": 3}
#: Roughness of each level of the prefiltered pyramid (level 0: the map itself). The lobe narrows fastest
#: near 0, where a blend of two levels is furthest from the lobe between them: 0.1 sits between the mirror
#: and 0.2 (a near-mirror metal under a low sun: 39.83 -> 40.20 dB at visibility 1, the classic
#: split-sum's 9 levels 40.12; experiments/pyramid_levels.py).
PYRAMID_ROUGHNESS = (0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.0)
#: (target, source) equirect heights of each level's GGX convolution (width = 2 × height). Every lobe
#: integrates a 32-high map at least: at 16 rows a sun 12° above the horizon moves by up to half a row
#: (5.6°), which a rough lobe still shows (16.84 -> 17.01 dB on a rough, sun-lit object).
_PYRAMID_RES = ((64, 64), (32, 32), (32, 32), (16, 32), (16, 32), (16, 32), (16, 32))
#: Resolution every level is stored at (one gather for all pixels and levels).
_STORE = (64, 128)
#: Shadow rays per pixel and march steps of the visibility hint (the guided decoder was trained on
#: hints of these; :class:`HintQuality` raises both for the costlier tiers).
LIGHTS = 8
STEPS = 12


@dataclass(frozen=True)
class HintQuality:
    """How finely the visibility hint is estimated: ``lights`` shadow rays per pixel (runtime/shading/
    visibility.py: half toward the env map's bright texels, half toward its sky), each marched in
    ``steps`` steps through the depth buffer (the bright ones in twice as many). More of
    either is a less noisy, less biased estimate of the same quantity (the quality tiers of
    runtime/pipeline.py QUALITY_PRESETS trade it for time; the README's forward ladder measures it)."""

    lights: int = LIGHTS
    steps: int = STEPS

    def __post_init__(self):
        if int(self.lights) < 1 or int(self.steps) < 1:
            raise ValueError(f"hint quality needs ≥ 1 light and ≥ 1 march step, got {self.lights}, {self.steps}")


def parse_hint_quality(text: str) -> HintQuality:
    """``"LIGHTSxSTEPS"`` (e.g. ``"48x24"``) → :class:`HintQuality`."""
    try:
        lights, steps = (int(x) for x in str(text).lower().split("x"))
        return HintQuality(lights, steps)
    except ValueError:
        raise ValueError(f"hint quality '{text}': expected LIGHTSxSTEPS with both ≥ 1, e.g. 48x24") from None


#: The hints the guided decoder was trained on.
DEFAULT_HINT_QUALITY = HintQuality()
_LUMA = np.array([0.2126, 0.7152, 0.0722])
#: The guided decoder's full-resolution input (contract: graph ``guided_decoder`` input
#: ``guide``), channels in this order. HDR hints are tone-mapped (encodings.tonemap, the
#: display space of the decoder's output); G-buffers as stored (premultiplied by A; albedo
#: sRGB-encoded; missing ones are zeros). The first three are the classic composite, which
#: the decoder's zero-initialised residual starts from.
GUIDE_LAYOUT: dict[str, int] = {
    "composite": 3, "diffuse": 3, "specular": 3, "visibility": 1, "background": 3,
    "albedo": 3, "normal": 3, "roughness": 1, "metallic": 1, "alpha": 1,
}
GUIDE_CHANNELS = sum(GUIDE_LAYOUT.values())
_CACHE: "OrderedDict[bytes, PreparedEnvMap]" = OrderedDict()
_CACHE_SIZE = 8


def exposure_scale(env: np.ndarray) -> float:
    """One scalar of an env map's intensity: its mean luminance over the sphere (∫L dω / 4π).

    1.0 for an all-black map (nothing to normalise). Linear: exposure_scale(k·E) = k·exposure_scale(E).
    """
    env = np.asarray(env, np.float64)
    H, W = env.shape[:2]
    s = float(np.sum((env @ _LUMA) * _solid_angles(H, W)) / (4.0 * np.pi))
    return s if np.isfinite(s) and s > 0 else 1.0


def frame_exposure_scale(rgb: np.ndarray) -> float:
    """One scalar of a clip's exposure: the median luminance of its lit pixels (luminance > 0),
    over all frames. Positively homogeneous (frame_exposure_scale(k·V) = k·frame_exposure_scale(V))
    and robust to a few bright highlights; 1.0 for an all-black clip. The inverse renderer divides
    its input by it (times the manifest's ``rgb_exposure_reference``): albedo does not depend on the
    camera's exposure."""
    lum = np.asarray(rgb, np.float32).reshape(-1, 3) @ _LUMA.astype(np.float32)
    lum = lum[lum > 0]
    if lum.size == 0:
        return 1.0
    s = float(np.median(lum))
    return s if np.isfinite(s) and s > 0 else 1.0


@dataclass
class PreparedEnvMap:
    """An env map prepared once for hints (env-local coordinates)."""

    sh_irradiance: np.ndarray  # [9, 3]: E(n) = Y(n) @ sh_irradiance
    pyramid: np.ndarray  # [L, 64, 128, 3] GGX-prefiltered radiance per PYRAMID_ROUGHNESS level
    strata: "LightStrata"  # the visibility hint's bright and sky strata (runtime/shading/visibility.py)
    env: np.ndarray  # the map (background lookups)


@lru_cache(maxsize=None)
def _ggx_kernel(rough: float, h: int, hs: int) -> np.ndarray:
    """The GGX prefiltering operator of ``rough`` from a ``hs``-high equirect map to an
    ``h``-high one, as a normalised ``[h·2h, hs·2hs]`` float32 matrix (n = v = r; weights
    D(h)·(r·l)·dω). It does not depend on the map, so it is built once per process."""
    d_src = equirect_directions(hs, 2 * hs).reshape(-1, 3).astype(np.float32)
    dw = _solid_angles(hs, 2 * hs).reshape(-1).astype(np.float32)
    d_t = equirect_directions(h, 2 * h).reshape(-1, 3).astype(np.float32)
    cos = d_t @ d_src.T  # r·l
    noh = np.sqrt(np.clip((1.0 + cos) * 0.5, 0.0, 1.0))  # r·h, h = (r + l)/|r + l|
    wgt = ggx_d(noh, np.float32(rough * rough)).astype(np.float32) * np.maximum(cos, 0.0) * dw[None, :]
    wgt /= np.maximum(wgt.sum(axis=1, keepdims=True), 1e-12)
    wgt.setflags(write=False)
    return wgt


def _ggx_level(src: np.ndarray, rough: float, h: int) -> np.ndarray:
    """``src`` [Hs, 2Hs, 3] convolved with the GGX lobe of ``rough`` (n = v = r) at height h."""
    pre = _ggx_kernel(float(rough), int(h), int(src.shape[0])) @ src.reshape(-1, 3).astype(np.float32)
    return pre.reshape(h, 2 * h, 3)


def prepare_env_map(env: np.ndarray) -> PreparedEnvMap:
    """The GGX pyramid and the light strata of ``env`` (irradiance and visibility; cached by content)."""
    env = np.ascontiguousarray(env, np.float32)
    key = hashlib.sha1(env.tobytes()).digest() + np.asarray(env.shape, np.int64).tobytes()
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    src32 = resample_env(env, 32, 64)
    d32 = equirect_directions(32, 64).reshape(-1, 3)
    sh = (sh9_basis(d32) * _solid_angles(32, 64).reshape(-1, 1)).T @ src32.reshape(-1, 3).astype(np.float64)
    sources = {64: resample_env(env, 64, 128), 32: src32, 16: resample_env(env, 16, 32)}
    levels = []
    for rough, (h, hs) in zip(PYRAMID_ROUGHNESS, _PYRAMID_RES):
        lvl = sources[hs] if rough == 0.0 else _ggx_level(sources[hs], rough, h)
        levels.append(lvl if lvl.shape[:2] == _STORE else resample_env(lvl, *_STORE))
    prep = PreparedEnvMap((sh * _SH_BAND[:, None]), np.stack(levels).astype(np.float32), light_strata(env), env)
    _CACHE[key] = prep
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return prep


def _pyramid_lookup(pyr: np.ndarray, dirs: np.ndarray, rough: np.ndarray) -> np.ndarray:
    """Trilinear lookup: bilinear in each of the two levels nearest ``rough``, blended."""
    L, He, We = pyr.shape[:3]
    pos = np.interp(rough, PYRAMID_ROUGHNESS, np.arange(L))
    lo = np.minimum(np.floor(pos).astype(np.int64), L - 2)
    t = (pos - lo)[..., None].astype(np.float32)
    theta = np.arccos(np.clip(dirs[..., 1], -1.0, 1.0))
    u = np.mod(np.arctan2(dirs[..., 0], -dirs[..., 2]) / (2.0 * np.pi), 1.0)
    x = u * We - 0.5
    y = np.clip(theta / np.pi * He - 0.5, 0.0, He - 1.0)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[..., None].astype(np.float32), (y - y0)[..., None].astype(np.float32)
    x0w, x1w, y1 = np.mod(x0, We), np.mod(x0 + 1, We), np.minimum(y0 + 1, He - 1)
    flat = pyr.reshape(-1, pyr.shape[-1])
    r0, r1 = y0 * We, y1 * We

    def bilinear(level):  # gathers by flat index (np.take): a third of the time of pyr[level, y, x]
        base = level * (He * We)

        def at(r, c):
            return np.take(flat, base + r + c, axis=0)

        top = at(r0, x0w) * (1 - fx) + at(r0, x1w) * fx
        bot = at(r1, x0w) * (1 - fx) + at(r1, x1w) * fx
        return top * (1 - fy) + bot * fy

    return bilinear(lo) * (1 - t) + bilinear(lo + 1) * t


def radiance_hints(gbuffers: dict, env: np.ndarray, cam_to_world: np.ndarray, fov_y_deg, env_to_world=None,
                   alpha: np.ndarray | None = None, quality: HintQuality | None = None,
                   threads: int = 1) -> dict[str, np.ndarray]:
    """The radiance hints of a clip's G-buffers (each ``[F, H, W, C]``, DESIGN §3.2) → name → ``[F, H, W, C]``.

    ``cam_to_world`` ``[F, 4, 4]``; ``fov_y_deg`` one value or ``[F]``; ``env_to_world``
    ``[F, 3, 3]`` / one 3×3 / None. Missing roughness → 0.5, metallic → 0, depth → no
    shadows (visibility 1), albedo → 0.8 grey (the hints still show the light's shape);
    normal is required. Coverage from ``alpha`` or the normal's length. ``quality``: the
    visibility hint's sampling (:class:`HintQuality`; None: :data:`DEFAULT_HINT_QUALITY`).
    ``threads``: CPU threads of the visibility march (the hints do not depend on it).
    """
    q = quality if quality is not None else DEFAULT_HINT_QUALITY
    if gbuffers.get("normal") is None:
        from diffren.runtime.errors import ClipError

        raise ClipError("radiance hints need the normal G-buffer")
    n_raw = np.asarray(gbuffers["normal"], np.float32)
    F, H, W = n_raw.shape[:3]
    a = (np.clip(np.linalg.norm(n_raw, axis=-1, keepdims=True), 0.0, 1.0) if alpha is None
         else np.clip(np.asarray(alpha, np.float32), 0.0, 1.0))
    inv_a = np.where(a > 1e-4, 1.0 / np.maximum(a, 1e-4), 0.0)

    def unpremult(name, default, channels):
        v = gbuffers.get(name)
        if v is None:
            return np.broadcast_to(np.float32(default), (F, H, W, channels))
        return np.clip(np.asarray(v, np.float32) * inv_a, 0.0, 1.0)

    base = unpremult("albedo", 0.8, 3)
    rough = unpremult("roughness", 0.5, 1)[..., 0]
    metal = unpremult("metallic", 0.0, 1)[..., 0]
    nlen = np.linalg.norm(n_raw, axis=-1, keepdims=True)
    n_c = np.where(nlen > 1e-6, n_raw / np.maximum(nlen, 1e-6), np.float32([0, 0, 1]))
    cams = np.asarray(cam_to_world, np.float64).reshape(-1, 4, 4)
    cams = np.broadcast_to(cams, (F, 4, 4)) if cams.shape[0] == 1 else cams
    fov = np.broadcast_to(np.asarray(fov_y_deg, np.float64).reshape(-1), (F,)).astype(np.float64)
    R_env = np.broadcast_to(np.eye(3) if env_to_world is None else np.asarray(env_to_world, np.float64), (F, 3, 3))
    to_env = np.einsum("fji,fjk->fik", R_env, cams[:, :3, :3]).astype(np.float32)  # R_envᵀ R_cam: camera → env-local
    ray = np.stack([camera_rays(H, W, f) for f in np.unique(fov)]) if np.unique(fov).size > 1 else None
    rays = (np.stack([camera_rays(H, W, f) for f in fov]) if ray is not None
            else np.broadcast_to(camera_rays(H, W, float(fov[0])), (F, H, W, 3))).astype(np.float32)
    v_c = -rays
    nov = np.sum(n_c * v_c, axis=-1)
    n_c = np.where((nov < 0)[..., None], n_c - 2.0 * nov[..., None] * v_c, n_c)  # back-facing: toward the viewer
    nov = np.clip(np.abs(nov), 1e-4, 1.0)
    r_c = 2.0 * nov[..., None] * n_c - v_c

    prep = prepare_env_map(env)
    def to_env_px(d):  # camera → env-local, per frame: d @ to_envᵀ (one batched matmul)
        return np.matmul(d.reshape(F, H * W, 3), to_env.transpose(0, 2, 1)).reshape(F, H, W, 3)
    n_env = to_env_px(n_c)
    irradiance = np.maximum(sh9_basis(n_env) @ prep.sh_irradiance.astype(np.float32), 0.0)
    kd = (1.0 - metal)[..., None] * base
    diffuse = kd * irradiance / np.pi
    f0 = 0.04 * (1.0 - metal)[..., None] + base * metal[..., None]
    ab = _lut_lookup(dfg_lut(), rough, nov).astype(np.float32)
    specular = _pyramid_lookup(prep.pyramid, to_env_px(r_c), rough) * (f0 * ab[..., :1] + ab[..., 1:2])
    background = sample_env(prep.env, to_env_px(rays))
    if gbuffers.get("depth") is not None:
        depth = (np.asarray(gbuffers["depth"], np.float32) * inv_a)[..., 0]
        vis, v_b, v_s = estimate_visibility(depth, (a[..., 0] > 0.5) & (depth > 0), n_c, to_env, fov, prep.strata,
                                            q.lights, q.steps, threads, strata_maps=True)
        visibility = vis[..., None]
        e_b, e_s = prep.strata.irradiance(n_env)  # each stratum's share, per colour channel
        share = (e_b * v_b[..., None] + e_s * v_s[..., None]) / np.maximum(e_b + e_s, 1e-30)
        shadowed = diffuse * np.where(e_b + e_s > 0, share, visibility)
    else:
        visibility = np.ones((F, H, W, 1), np.float32)
        shadowed = diffuse
    composite = np.maximum(a * (shadowed + specular) + (1.0 - a) * background, 0.0)
    out = {"diffuse": diffuse, "specular": specular, "visibility": visibility, "background": background,
           "composite": composite}
    return {k: np.ascontiguousarray(v, np.float32) for k, v in out.items()}


def guided_inputs(hints: dict[str, np.ndarray], gbuffers: dict, alpha: np.ndarray | None = None) -> np.ndarray:
    """Radiance hints (of the *exposure-normalised* env map) and G-buffers → the guided
    decoder's input ``[F, H, W, GUIDE_CHANNELS]`` float32 (:data:`GUIDE_LAYOUT`)."""
    from diffren.runtime.encodings import srgb_encode, tonemap

    F, H, W = hints["composite"].shape[:3]
    a = (np.clip(np.asarray(alpha, np.float32), 0, 1) if alpha is not None
         else np.clip(np.linalg.norm(np.asarray(gbuffers["normal"], np.float32), axis=-1, keepdims=True), 0, 1))
    parts = []
    for name, ch in GUIDE_LAYOUT.items():
        if name in ("composite", "diffuse", "specular", "background"):
            v = tonemap(hints[name])
        elif name == "visibility":
            v = hints[name]
        elif name == "alpha":
            v = a
        else:
            g = gbuffers.get(name)
            v = np.zeros((F, H, W, ch), np.float32) if g is None else np.asarray(g, np.float32)
            if name == "albedo" and g is not None:
                v = srgb_encode(np.clip(v, 0.0, 1.0))
            elif name == "normal":
                v = np.clip(v, -1.0, 1.0)
            else:
                v = np.clip(v, 0.0, 1.0)
        parts.append(np.asarray(v, np.float32).reshape(F, H, W, ch))
    return np.concatenate(parts, axis=-1)


def preview_render(gbuffers: dict, env: np.ndarray, cameras, env_to_world=None, threads: int = 1) -> np.ndarray:
    """``--quality preview``: the classic composite (split-sum IBL with screen-space shadows where
    the clip has depth) of a clip's G-buffers, ``[F, H, W, 3]``; ``cameras``: :class:`Camera` list;
    ``threads``: CPU threads of the shadow march."""
    from diffren.runtime.geometry import camera_fovs
    from diffren.runtime.geometry import camera_matrices, env_rotations

    gb = {k: v for k, v in gbuffers.items() if v is not None}
    if "normal" not in gb:
        from diffren.runtime.errors import ClipError

        raise ClipError("the classic renderer needs G-buffer(s) normal")
    F = np.shape(gb["normal"])[0]
    h = radiance_hints(gb, env, camera_matrices(cameras, F), camera_fovs(cameras, F), env_rotations(env_to_world, F),
                       gb.get("alpha"), threads=threads)
    return h["composite"]


__all__ = ("HintQuality", "DEFAULT_HINT_QUALITY", "frame_exposure_scale", "HINTS", "preview_render", "GUIDE_LAYOUT", "GUIDE_CHANNELS", "guided_inputs", "LIGHTS", "STEPS", "PYRAMID_ROUGHNESS", "PreparedEnvMap", "exposure_scale", "prepare_env_map",
           "radiance_hints")
