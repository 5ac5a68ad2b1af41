"""Encodings shared by torch training and the runtime (one definition, DESIGN §3.3, §4).

* G-buffer ↔ 3-channel image in [−1, 1] (what the VAE encodes),
* HDR radiance ↔ [−1, 1] (the RGB video the VAE encodes and the forward model renders),
* the equirectangular direction convention and env-map resampling / rotation,
* the three env encodings of the official code (ldr, log, dir) projected per frame.

All functions are numpy, channels last (``[..., H, W, C]``), float32 out.
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.errors import ClipError

# --------------------------------------------------------------------------- colour


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear → sRGB transfer (IEC 61966-2-1); input clipped to ≥ 0.

    The piecewise curve in float32 numpy: colour-science's ``cctf_encoding(…, "sRGB")`` is the
    reference it is tested against (tests/test_srgb.py, ≤ 3e-7) and costs 7× more (float64)."""
    x = np.maximum(np.asarray(x, np.float32), np.float32(0.0))
    return np.where(x <= np.float32(0.0031308), np.float32(12.92) * x,
                    np.float32(1.055) * np.power(x, np.float32(1.0 / 2.4)) - np.float32(0.055)).astype(np.float32)


def srgb_decode(y: np.ndarray) -> np.ndarray:
    """sRGB → linear transfer (IEC 61966-2-1); input clipped to [0, 1] (float32 numpy; colour-science's
    ``cctf_decoding(…, "sRGB")`` is the tested reference)."""
    y = np.clip(np.asarray(y, np.float32), np.float32(0.0), np.float32(1.0))
    return np.where(y <= np.float32(0.04045), y / np.float32(12.92),
                    np.power((y + np.float32(0.055)) / np.float32(1.055), np.float32(2.4))).astype(np.float32)


# --------------------------------------------------------------------------- radiance

#: Largest tone-mapped value decoded back to radiance (y/(1−y) at y = 1 − 1/1024 → 1023).
_RGB_Y_MAX = 1.0 - 1.0 / 1024.0


def tonemap(radiance: np.ndarray) -> np.ndarray:
    """The documented display transform for HDR frames: sRGB(Reinhard x/(1+x)) in [0, 1].

    Used for RGB latents and for every PSNR/SSIM on HDR frames.
    """
    x = np.maximum(np.asarray(radiance, dtype=np.float32), 0.0)
    return srgb_encode(x / (1.0 + x))


def rgb_encode(radiance: np.ndarray) -> np.ndarray:
    """HDR radiance ``[..., 3]`` → [−1, 1]: 2·tonemap − 1 (invertible)."""
    return 2.0 * tonemap(radiance) - 1.0


def rgb_decode(img: np.ndarray) -> np.ndarray:
    """[−1, 1] → HDR radiance, the inverse of :func:`rgb_encode` (saturates at ~1023)."""
    y = np.clip(srgb_decode((np.asarray(img, np.float32) + 1.0) * 0.5), 0.0, _RGB_Y_MAX)
    return (y / (1.0 - y)).astype(np.float32)


# --------------------------------------------------------------------------- G-buffers


def depth_range(depth: np.ndarray, alpha: np.ndarray | None = None) -> tuple[float, float]:
    """Per-clip (near, far) of view-space depth over covered pixels (``depth [..., 1]``)."""
    d = np.asarray(depth, np.float32)[..., 0]
    cover = d > 0 if alpha is None else (np.asarray(alpha)[..., 0] > 0.5) & (d > 0)
    if not np.any(cover):
        return 1.0, 2.0
    # divide out partial coverage: buffers are premultiplied by A (DESIGN §3.2)
    z = d[cover] if alpha is None else d[cover] / np.maximum(np.asarray(alpha)[..., 0][cover], 1e-6)
    near, far = float(z.min()), float(z.max())
    if far - near < 1e-6 * max(1.0, far):
        far = near + max(1e-3, 1e-3 * near)
    return near, far


def gbuffer_encode(name: str, buf: np.ndarray, depth_near_far: tuple[float, float] | None = None,
                   alpha: np.ndarray | None = None) -> np.ndarray:
    """A G-buffer ``[..., C]`` (clip convention) → 3-channel image in [−1, 1].

    albedo: sRGB-encoded; normal: xyz as is; roughness / metallic: repeated to 3 channels;
    depth: per-clip normalised to [−1, 1] between (near, far), background (Z = 0) at +1.

    Depth at partial coverage (``alpha`` ``[..., 1]`` given, 0 < A < 1): the buffer holds
    A·Z (DESIGN §3.2) while (near, far) is a range of Z itself (:func:`depth_range`), so
    A·Z is divided by A before normalising, and the encoded value is the coverage-weighted
    mix of the surface's and the background's codes, A·t + (1 − A)·(+1) — what a
    box-filtered render of the encoded image gives. Without ``alpha`` a premultiplied edge
    would read as nearer than the clip's nearest surface and clip to −1 ("near").
    """
    buf = np.asarray(buf, dtype=np.float32)
    if name == "albedo":
        out = 2.0 * srgb_encode(np.clip(buf, 0.0, 1.0)) - 1.0
    elif name == "normal":
        out = np.clip(buf, -1.0, 1.0)
    elif name in ("roughness", "metallic"):
        out = np.repeat(2.0 * np.clip(buf, 0.0, 1.0) - 1.0, 3, axis=-1)
    elif name == "depth":
        near, far = depth_near_far if depth_near_far is not None else depth_range(buf, alpha)
        z = buf[..., 0]
        if alpha is None:
            t = np.where(z > 0, (z - near) / (far - near), 1.0)
            code = 2.0 * np.clip(t, 0.0, 1.0) - 1.0
        else:
            a = np.clip(np.broadcast_to(np.asarray(alpha, np.float32)[..., 0], z.shape), 0.0, 1.0)
            surface = (z > 0) & (a > 0)
            zs = np.where(surface, z / np.maximum(a, 1e-6), near)
            t = np.clip((zs - near) / (far - near), 0.0, 1.0)
            code = np.where(surface, a * (2.0 * t - 1.0) + (1.0 - a), 1.0)
        out = np.repeat(code[..., None], 3, axis=-1)
    else:
        raise ValueError(f"unknown G-buffer '{name}'")
    return out.astype(np.float32)


def gbuffer_decode(name: str, img: np.ndarray, depth_near_far: tuple[float, float] = (1.0, 2.0)) -> np.ndarray:
    """3-channel image in [−1, 1] → G-buffer in the clip convention (inverse of the encode).

    normal: renormalised (a decoded length below 0.5 is background and becomes 0);
    depth: mapped back to (near, far) — for estimated depth this is *relative* depth.
    """
    img = np.clip(np.asarray(img, dtype=np.float32), -1.0, 1.0)
    if name == "albedo":
        return srgb_decode((img + 1.0) * 0.5)
    if name == "normal":
        n = np.linalg.norm(img, axis=-1, keepdims=True)
        return np.where(n > 0.5, img / np.maximum(n, 1e-6), 0.0).astype(np.float32)
    if name in ("roughness", "metallic"):
        return ((img.mean(axis=-1, keepdims=True) + 1.0) * 0.5).astype(np.float32)
    if name == "depth":
        near, far = depth_near_far
        t = (img.mean(axis=-1, keepdims=True) + 1.0) * 0.5
        return (near + t * (far - near)).astype(np.float32)
    raise ValueError(f"unknown G-buffer '{name}'")


def pack_gbuffer_latents(latents: dict[str, np.ndarray], keep: np.ndarray | None = None) -> np.ndarray:
    """Scaled G-buffer latents ``{buffer: [N, 4, h, w]}`` → ``[N, 5·(4+1), h, w]``: per buffer
    in GBUFFERS order its 4 latent channels then a mask channel (DESIGN §4 "missing buffers"),
    the layout of the forward model's condition and of the gbuffer_decoder's input
    (runtime/contract.py). A buffer not given, or with ``keep[n, k] == 0`` (``keep [N, 5]``),
    is zeros with mask 0."""
    from diffren.runtime.contract import FORWARD_COND_CHANNELS, LATENT_CHANNELS
    from diffren.runtime.io.formats import GBUFFERS

    unknown = [b for b in latents if b not in GBUFFERS]
    if unknown or not latents:
        raise ValueError(f"pack_gbuffer_latents: need latents of some of {GBUFFERS}, got {sorted(latents)}")
    first = np.asarray(next(iter(latents.values())))
    N, h, w = first.shape[0], first.shape[-2], first.shape[-1]
    out = np.zeros((N, FORWARD_COND_CHANNELS, h, w), np.float32)
    C = LATENT_CHANNELS
    for k, b in enumerate(GBUFFERS):
        if b not in latents:
            continue
        m = np.ones((N,), np.float32) if keep is None else np.asarray(keep, np.float32)[:, k]
        out[:, k * (C + 1):k * (C + 1) + C] = np.asarray(latents[b], np.float32) * m[:, None, None, None]
        out[:, k * (C + 1) + C] = m[:, None, None]
    return out


# --------------------------------------------------------------------------- env directions


def equirect_directions(height: int, width: int) -> np.ndarray:
    """Unit direction of every texel centre of an equirect map, ``[H, W, 3]`` (DESIGN §3.3).

    u = (i + 0.5)/W, v = (j + 0.5)/H; φ = 2πu, θ = πv;
    d = (sin θ sin φ, cos θ, −sin θ cos φ): u = 0.25 on the horizon is +X, row 0 is +Y.
    """
    u = (np.arange(width, dtype=np.float64) + 0.5) / width
    v = (np.arange(height, dtype=np.float64) + 0.5) / height
    phi = 2.0 * np.pi * u[None, :]
    theta = np.pi * v[:, None]
    d = np.stack(
        [np.sin(theta) * np.sin(phi), np.cos(theta) * np.ones_like(phi), -np.sin(theta) * np.cos(phi)], axis=-1
    )
    return d


def direction_to_uv(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of the convention: unit directions ``[..., 3]`` → (u, v) in [0, 1)."""
    d = np.asarray(d, dtype=np.float64)
    theta = np.arccos(np.clip(d[..., 1], -1.0, 1.0))
    phi = np.arctan2(d[..., 0], -d[..., 2])
    u = np.mod(phi / (2.0 * np.pi), 1.0)
    return u, theta / np.pi


def sample_env(env: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an equirect map ``[He, We, 3]`` in directions ``[..., 3]`` (wraps in u)."""
    env = np.asarray(env, dtype=np.float32)
    He, We = env.shape[:2]
    u, v = direction_to_uv(dirs)
    x = u * We - 0.5
    y = np.clip(v * He - 0.5, 0.0, He - 1.0)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = (x - x0)[..., None].astype(np.float32)
    fy = (y - y0)[..., None].astype(np.float32)
    x0w, x1w = np.mod(x0, We), np.mod(x0 + 1, We)
    r0, r1 = y0 * We, np.minimum(y0 + 1, He - 1) * We
    flat = env.reshape(He * We, -1)

    def at(r, c):  # gathers by flat index: np.take is faster than env[y, x]
        return np.take(flat, r + c, axis=0)

    top = at(r0, x0w) * (1 - fx) + at(r0, x1w) * fx
    bot = at(r1, x0w) * (1 - fx) + at(r1, x1w) * fx
    return (top * (1 - fy) + bot * fy).astype(np.float32)


def resample_env(env: np.ndarray, height: int, width: int, env_to_world: np.ndarray | None = None) -> np.ndarray:
    """The world-space equirect map of size (height, width) seen through ``env_to_world``.

    A texel with world direction d_w shows radiance E(R⁻¹ d_w), R = env_to_world.
    Downsampling first area-averages with OpenCV so small hot texels keep their energy.
    """
    env = np.asarray(env, dtype=np.float32)
    He, We = env.shape[:2]
    if He > 2 * height and We > 2 * width:
        import cv2

        env = cv2.resize(env, (max(2 * width, 2), max(2 * height, 1)), interpolation=cv2.INTER_AREA)
    d = equirect_directions(height, width)
    if env_to_world is not None:
        d = d @ np.asarray(env_to_world, dtype=np.float64)  # row-vector form of Rᵀ d
    return sample_env(env, d)


def rotation_y(angle_rad: float) -> np.ndarray:
    """Rotation about world +Y (the env maps' up axis) by ``angle_rad``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# --------------------------------------------------------------------------- env encodings

ENV_ENCODINGS: tuple[str, ...] = ("ldr", "log", "dir")


def reinhard(x: np.ndarray, max_white: float = 16.0) -> np.ndarray:
    """Extended Reinhard of the official code: x·(1 + x/w²)/(1 + x), w = 16."""
    return x * (1.0 + x / (max_white**2)) / (1.0 + x)


def env_encodings(
    env: np.ndarray,
    height: int,
    width: int,
    cam_to_world: np.ndarray,
    env_to_world: np.ndarray | None = None,
    parts: tuple[str, ...] = ENV_ENCODINGS,
) -> dict[str, np.ndarray]:
    """The three env encodings of one frame (or those of them named in ``parts``), each
    ``[height, width, 3]`` in [−1, 1].

    The panorama is world-aligned (rotated by env_to_world) and squeezed to the frame's
    resolution; ``dir`` holds each texel's world direction expressed in the frame's
    OpenGL camera frame, so both camera motion and env rotation are visible.

    ldr = sRGB(clip(reinhard(E), 0, 1)); log = clip(sRGB(log1p(E)/log1p(10000)), 0, 1)
    (nv-tlabs/cosmos1-diffusion-renderer, ``rendering_utils.py``).
    """
    out = {}
    if "ldr" in parts or "log" in parts:
        E = resample_env(env, height, width, env_to_world)
        if not np.all(np.isfinite(E)):
            raise ClipError("env map holds NaN/Inf after resampling")
        E = np.maximum(E, 0.0)
        if "ldr" in parts:
            out["ldr"] = (2.0 * srgb_encode(np.clip(reinhard(E), 0.0, 1.0)) - 1.0).astype(np.float32)
        if "log" in parts:
            out["log"] = (2.0 * np.clip(srgb_encode(np.log1p(E) / np.log1p(10000.0)), 0.0, 1.0) - 1.0).astype(np.float32)
    if "dir" in parts:
        R_cam = np.asarray(cam_to_world, dtype=np.float64)[:3, :3]
        d_cam = equirect_directions(height, width) @ R_cam  # row-vector form of R_camᵀ d_world
        out["dir"] = np.clip(d_cam, -1.0, 1.0).astype(np.float32)
    return {k: out[k] for k in ENV_ENCODINGS if k in out}


# --------------------------------------------------------------------------- frames


def frame_encodings(rgb: np.ndarray) -> np.ndarray:
    """Exposure-normalised HDR frames ``[n, H, W, 3]`` → their two encodings ``[n, H, W, 6]``:
    2·tonemap − 1, then the env maps' log encoding 2·clip(sRGB(log1p(x)/log1p(10⁴))) − 1. What the
    inverse networks read of the frames (the guided G-buffer decoder, the det. pixel condition, the
    material head, the full-resolution inverse network)."""
    # both encodings saturate long before float16's largest value (a cache may store frames as
    # float16, where a bright texel × the exposure factor overflows to inf): clamp there
    x = np.clip(np.asarray(rgb, np.float32), 0.0, 65504.0)
    log = np.clip(srgb_encode(np.clip(np.log1p(x) / np.log1p(10000.0), 0.0, 1.0)), 0.0, 1.0)
    return np.concatenate([2.0 * tonemap(x) - 1.0, 2.0 * log - 1.0], axis=-1).astype(np.float32)

