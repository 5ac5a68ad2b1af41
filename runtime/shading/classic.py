"""Classic image-based lighting of G-buffers (numpy): the split-sum approximation.

The paper's forward-rendering baseline (Table 1, "SplitSum") and the runtime's zero-step
quality tier (``--quality preview``). Formulas:

* Karis, "Real Shading in Unreal Engine 4", SIGGRAPH 2013 course notes: the split-sum
  L_spec ≈ PrefilteredRadiance(R, α) · (F0·A + B), with (A, B) = the DFG / environment-BRDF
  integral over (n·v, roughness) under GGX + Smith (Schlick-GGX, k = α/2 for IBL) and
  Schlick Fresnel; prefiltering weights source directions by D(h)·(n·l) with n = v = r.
* Filament ("Physically Based Rendering in Filament", §5.3 / §9): metallic workflow
  F0 = mix(0.04, base_color, metallic), diffuse colour = (1 − metallic)·base_color.
* Ramamoorthi & Hanrahan 2001, "An efficient representation for irradiance environment
  maps": diffuse irradiance from 9 SH coefficients, Â_0 = π, Â_1 = 2π/3, Â_2 = π/4.

Inputs follow the clip convention (DESIGN §3.2): buffers premultiplied by coverage A,
normals in OpenGL camera space; the env map is world-space equirect (DESIGN §3.3) turned
by ``env_to_world``. Background pixels (A = 0) show the env map along the camera ray.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from diffren.runtime.geometry import camera_rays  # noqa: F401  (re-exported: one definition)

from diffren.runtime.encodings import equirect_directions, resample_env, sample_env

#: Roughness of each prefiltered level; level 0 is the (downsampled) map itself.
PREFILTER_ROUGHNESS = (0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0)
_PREFILTER_SRC = (32, 64)  # source resolution the GGX convolution integrates over


# --------------------------------------------------------------------------- GGX pieces


def ggx_d(n_dot_h: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """GGX / Trowbridge-Reitz normal distribution D(h), α = roughness² (Karis 2013 eq. 3)."""
    a2 = np.maximum(alpha, 1e-4) ** 2
    d = n_dot_h**2 * (a2 - 1.0) + 1.0
    return a2 / (np.pi * d * d)


@lru_cache(maxsize=4)
def dfg_lut(size: int = 32, samples: int = 512) -> np.ndarray:
    """The environment-BRDF table (A, B)[roughness_idx, nov_idx] (Karis 2013, IntegrateBRDF).

    GGX importance sampling with a Hammersley set, Smith-Schlick G with k = α/2.
    """
    i = np.arange(samples)
    xi1 = (i + 0.5) / samples
    xi2 = np.array([int(f"{k:032b}"[::-1], 2) for k in i], dtype=np.float64) / 2.0**32  # radical inverse
    out = np.zeros((size, size, 2))
    for ri in range(size):
        rough = (ri + 0.5) / size
        alpha = rough * rough
        phi = 2.0 * np.pi * xi1
        cos_t = np.sqrt((1.0 - xi2) / (1.0 + (alpha * alpha - 1.0) * xi2))
        sin_t = np.sqrt(1.0 - cos_t**2)
        h = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], -1)  # around n = +z
        for vi in range(size):
            nov = (vi + 0.5) / size
            v = np.array([np.sqrt(1.0 - nov * nov), 0.0, nov])
            voh = h @ v
            l = 2.0 * voh[:, None] * h - v
            nol = np.clip(l[:, 2], 0.0, 1.0)
            noh = np.clip(h[:, 2], 0.0, 1.0)
            voh = np.clip(voh, 0.0, 1.0)
            k = alpha / 2.0
            g = (nov / (nov * (1 - k) + k)) * (nol / (nol * (1 - k) + k))
            g_vis = np.where(nol > 0, g * voh / np.maximum(noh * nov, 1e-8), 0.0)
            fc = (1.0 - voh) ** 5
            out[ri, vi, 0] = np.mean((1.0 - fc) * g_vis)
            out[ri, vi, 1] = np.mean(fc * g_vis)
    return out


def _lut_lookup(lut: np.ndarray, rough: np.ndarray, nov: np.ndarray) -> np.ndarray:
    size = lut.shape[0]
    ri = np.clip(rough * size - 0.5, 0, size - 1)
    vi = np.clip(nov * size - 0.5, 0, size - 1)
    r0, v0 = np.floor(ri).astype(int), np.floor(vi).astype(int)
    r1, v1 = np.minimum(r0 + 1, size - 1), np.minimum(v0 + 1, size - 1)
    fr, fv = (ri - r0)[..., None], (vi - v0)[..., None]
    flat = lut.reshape(size * lut.shape[1], -1)
    n = lut.shape[1]

    def at(r, v):  # gathers by flat index: np.take is faster than lut[r, v]
        return np.take(flat, r * n + v, axis=0)

    top = at(r0, v0) * (1 - fv) + at(r0, v1) * fv
    bot = at(r1, v0) * (1 - fv) + at(r1, v1) * fv
    return top * (1 - fr) + bot * fr


# --------------------------------------------------------------------------- env precomputation


def _solid_angles(height: int, width: int) -> np.ndarray:
    v = (np.arange(height) + 0.5) / height
    return (np.sin(np.pi * v) * (np.pi / height) * (2.0 * np.pi / width))[:, None] * np.ones((1, width))


def sh9_basis(d: np.ndarray) -> np.ndarray:
    """Real SH basis Y_lm, l ≤ 2, of unit directions ``[..., 3]`` → ``[..., 9]``."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack(
        [
            0.282095 * np.ones_like(x),
            0.488603 * y, 0.488603 * z, 0.488603 * x,
            1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z,
            0.546274 * (x * x - y * y),
        ],
        axis=-1,
    )


_SH_BAND = np.array([np.pi] + [2.0 * np.pi / 3.0] * 3 + [np.pi / 4.0] * 5)


@dataclass
class PreparedEnv:
    """An env map prepared for split-sum shading (in env-local coordinates)."""

    sh_irradiance: np.ndarray  # [9, 3]: Â_l · L_lm, so E(n) = Y(n) @ sh_irradiance
    levels: list  # prefiltered equirect maps, one per PREFILTER_ROUGHNESS entry
    env: np.ndarray  # the map itself (background lookups)


def prepare_env(env: np.ndarray) -> PreparedEnv:
    """SH9 irradiance and the GGX-prefiltered radiance pyramid of an env map."""
    env = np.asarray(env, dtype=np.float64)
    Hs, Ws = _PREFILTER_SRC
    src = resample_env(env.astype(np.float32), Hs, Ws).astype(np.float64)  # area-averaged
    d_src = equirect_directions(Hs, Ws).reshape(-1, 3)
    dw = _solid_angles(Hs, Ws).reshape(-1)
    L = src.reshape(-1, 3)
    sh = (sh9_basis(d_src) * dw[:, None]).T @ L  # [9, 3] radiance coefficients L_lm
    levels = [resample_env(env.astype(np.float32), 64, 128)]
    for rough in PREFILTER_ROUGHNESS[1:]:
        h, w = (32, 64) if rough < 0.3 else (16, 32)
        d_t = equirect_directions(h, w).reshape(-1, 3)
        alpha = rough * rough
        cos = d_t @ d_src.T  # [T, S] r·l
        nol = np.maximum(cos, 0.0)
        noh = np.sqrt(np.clip((1.0 + cos) * 0.5, 0.0, 1.0))  # r·h with h = (r + l)/|r + l|
        wgt = ggx_d(noh, alpha) * nol * dw[None, :]
        pre = (wgt @ L) / np.maximum(wgt.sum(axis=1, keepdims=True), 1e-12)
        levels.append(pre.reshape(h, w, 3).astype(np.float32))
    return PreparedEnv((sh * _SH_BAND[:, None]).astype(np.float64), levels, env.astype(np.float32))


def _prefiltered(prep: PreparedEnv, dirs: np.ndarray, rough: np.ndarray) -> np.ndarray:
    """Radiance prefiltered at per-pixel roughness: linear blend of the two nearest levels."""
    grid = np.asarray(PREFILTER_ROUGHNESS)
    pos = np.interp(rough, grid, np.arange(len(grid)))
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, len(grid) - 1)
    t = (pos - lo)[..., None]
    out = np.zeros(dirs.shape, np.float32)
    for k in np.unique(np.concatenate([lo.ravel(), hi.ravel()])):
        w = np.where(lo == k, 1.0 - t[..., 0], 0.0) + np.where(hi == k, t[..., 0], 0.0)
        m = w > 0
        if np.any(m):
            out[m] += w[m][:, None] * sample_env(prep.levels[k], dirs[m])
    return out


# --------------------------------------------------------------------------- camera rays


# --------------------------------------------------------------------------- shading


@dataclass
class _Surface:
    """Per-pixel shading inputs of one frame, unpremultiplied, in camera and env coordinates."""

    a: np.ndarray  # [H, W, 1] coverage
    base: np.ndarray  # [H, W, 3] base colour
    rough: np.ndarray  # [H, W]
    metal: np.ndarray  # [H, W]
    inv_a: np.ndarray  # [H, W, 1] 1/A on covered pixels, else 0
    n_c: np.ndarray  # [H, W, 3] unit normal, camera space, flipped toward the viewer
    ray_c: np.ndarray  # [H, W, 3] camera ray
    nov: np.ndarray  # [H, W] clamped n·v
    r_c: np.ndarray  # [H, W, 3] mirror direction, camera space
    to_env: np.ndarray  # [3, 3] camera → env-local rotation


def _surface(gbuf: dict, cam_to_world, fov_y_deg: float, env_to_world=None, alpha=None) -> _Surface:
    """Unpack one frame's G-buffers (DESIGN §3.2: premultiplied by A, camera-space normals).

    Missing roughness → 0.5, metallic → 0; coverage from the normal's length if not given.
    """
    albedo = np.asarray(gbuf["albedo"], np.float64)
    H, W = albedo.shape[:2]
    n_c = np.asarray(gbuf["normal"], np.float64)
    if alpha is None:
        alpha = np.clip(np.linalg.norm(n_c, axis=-1, keepdims=True), 0.0, 1.0)
    a = np.asarray(alpha, np.float64)
    inv_a = np.where(a > 1e-4, 1.0 / np.maximum(a, 1e-4), 0.0)
    base = np.clip(albedo * inv_a, 0.0, 1.0)
    rough = np.clip(np.asarray(gbuf.get("roughness", 0.5 * a), np.float64) * inv_a, 0.0, 1.0)[..., 0]
    metal = np.clip(np.asarray(gbuf.get("metallic", 0.0 * a), np.float64) * inv_a, 0.0, 1.0)[..., 0]
    nlen = np.linalg.norm(n_c, axis=-1, keepdims=True)
    n_c = np.where(nlen > 1e-6, n_c / np.maximum(nlen, 1e-6), np.array([0.0, 0.0, 1.0]))
    R_cam = np.asarray(cam_to_world, np.float64)[:3, :3]
    R_env = np.eye(3) if env_to_world is None else np.asarray(env_to_world, np.float64)
    ray_c = camera_rays(H, W, fov_y_deg)
    v_c = -ray_c
    nov = np.sum(n_c * v_c, axis=-1)
    # back-facing normals (estimated buffers): flip toward the viewer, as a renderer would
    n_c = np.where((nov < 0)[..., None], n_c - 2.0 * nov[..., None] * v_c, n_c)
    nov = np.clip(np.abs(nov), 1e-4, 1.0)
    r_c = 2.0 * nov[..., None] * n_c - v_c
    return _Surface(a, base, rough, metal, inv_a, n_c, ray_c, nov, r_c, R_env.T @ R_cam)


def _spec_scale(sf: _Surface) -> np.ndarray:
    """F0·A + B of the split sum, F0 = mix(0.04, base, metallic) (Filament §4.8)."""
    f0 = 0.04 * (1.0 - sf.metal)[..., None] + sf.base * sf.metal[..., None]
    ab = _lut_lookup(dfg_lut(), sf.rough, sf.nov)
    return f0 * ab[..., :1] + ab[..., 1:2]


def _composite(sf: _Surface, prep: PreparedEnv, surface: np.ndarray) -> np.ndarray:
    background = sample_env(prep.env, sf.ray_c @ sf.to_env.T)
    return np.maximum(sf.a * surface + (1.0 - sf.a) * background, 0.0).astype(np.float32)


def _render_clip(frame_fn, gbuffers: dict, env, cameras, env_to_world, alpha, need, what, **kw) -> np.ndarray:
    missing = [b for b in need if b not in gbuffers]
    if missing:
        from diffren.runtime.errors import ClipError

        raise ClipError(f"{what} rendering needs G-buffer(s) {', '.join(missing)}")
    prep = prepare_env(env)
    frames = []
    for f in range(gbuffers["albedo"].shape[0]):
        g = {k: v[f] for k, v in gbuffers.items()}
        e2w = None if env_to_world is None else env_to_world[f]
        a = None if alpha is None else alpha[f]
        frames.append(frame_fn(g, prep, cameras[f].cam_to_world, cameras[f].fov_y_deg, e2w, a, **kw))
    return np.stack(frames)




def splitsum_frame(
    gbuf: dict,
    prep: PreparedEnv,
    cam_to_world: np.ndarray,
    fov_y_deg: float,
    env_to_world: np.ndarray | None = None,
    alpha: np.ndarray | None = None,
) -> np.ndarray:
    """Shade one frame's G-buffers (each ``[H, W, C]``) with split-sum IBL → HDR ``[H, W, 3]``.

    Missing roughness → 0.5, metallic → 0; albedo and normal are required.
    """
    sf = _surface(gbuf, cam_to_world, fov_y_deg, env_to_world, alpha)
    irradiance = sh9_basis(sf.n_c @ sf.to_env.T) @ prep.sh_irradiance  # E(n)
    diffuse = (1.0 - sf.metal)[..., None] * sf.base * np.maximum(irradiance, 0.0) / np.pi
    spec = _prefiltered(prep, sf.r_c @ sf.to_env.T, sf.rough) * _spec_scale(sf)
    return _composite(sf, prep, diffuse + spec)


def render_splitsum(gbuffers: dict, env: np.ndarray, cameras, env_to_world=None, alpha=None) -> np.ndarray:
    """Split-sum render of a clip's G-buffers (each ``[F, H, W, C]``) → HDR ``[F, H, W, 3]``."""
    return _render_clip(splitsum_frame, gbuffers, env, cameras, env_to_world, alpha, ("albedo", "normal"), "split-sum")


# --------------------------------------------------------------------------- SSRT

#: Number of env light samples for shadow rays, indirect rays per pixel, march steps.
SSRT_LIGHTS = 48
SSRT_INDIRECT = 8
SSRT_STEPS = 16


def env_light_samples(env: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Importance-sample ``n`` directions of an env map ∝ luminance·sinθ (stratified, seeded).

    Returns (dirs [n, 3] env-local, weights [n, 3]) with Σ_j w_j f(l_j) ≈ ∫ L(l) f(l) dω.
    """
    Hs, Ws = 32, 64
    src = resample_env(env, Hs, Ws).astype(np.float64)
    dw = _solid_angles(Hs, Ws)
    lum = src @ np.array([0.2126, 0.7152, 0.0722])
    p = (lum + 1e-3 * max(lum.mean(), 1e-12)) * dw
    p = p.ravel() / p.sum()
    cdf = np.cumsum(p)
    rng = np.random.Generator(np.random.PCG64(seed))
    u = (np.arange(n) + rng.random(n)) / n
    idx = np.minimum(np.searchsorted(cdf, u), p.size - 1)
    dirs = equirect_directions(Hs, Ws).reshape(-1, 3)[idx]
    # weight: L·dω / (n · p) — the pmf is over texels, so the estimator integrates each texel
    w = src.reshape(-1, 3)[idx] * dw.ravel()[idx, None] / (n * p[idx, None])
    return dirs, w


def _view_positions(depth: np.ndarray, fov_y_deg: float) -> np.ndarray:
    """View-space positions ``[H, W, 3]`` from view-space depth Z (OpenGL: P.z = −Z)."""
    H, W = depth.shape[:2]
    ray = camera_rays(H, W, fov_y_deg)
    return ray * (depth[..., None] / np.maximum(-ray[..., 2:3], 1e-6))


def _march(P, dirs, depth, fov_y_deg, max_dist, thickness):
    """Screen-space ray march from points P ``[M, 3]`` along dirs ``[M, 3]`` (view space).

    Returns (hit [M] bool, hit pixel (row, col) [M, 2]). A step is a hit where the ray
    point lies behind the depth buffer by less than ``thickness``.
    """
    H, W = depth.shape
    t_fov = np.tan(np.radians(fov_y_deg) / 2.0)
    aspect = W / H
    hit = np.zeros(P.shape[0], bool)
    where = np.zeros((P.shape[0], 2), np.int64)
    ts = max_dist * (np.arange(1, SSRT_STEPS + 1) / SSRT_STEPS) ** 1.5
    for t in ts:
        Q = P + dirs * t
        z = -Q[:, 2]
        ok = (z > 1e-4) & ~hit
        xn = Q[:, 0] / np.maximum(z, 1e-6) / (t_fov * aspect)
        yn = Q[:, 1] / np.maximum(z, 1e-6) / t_fov
        col = np.floor((xn + 1.0) * 0.5 * W).astype(np.int64)
        row = np.floor((1.0 - yn) * 0.5 * H).astype(np.int64)
        ok &= (col >= 0) & (col < W) & (row >= 0) & (row < H)
        zb = np.zeros_like(z)
        zb[ok] = depth[row[ok], col[ok]]
        h = ok & (zb > 0) & (z > zb + 1e-3 * zb) & (z < zb + thickness)
        where[h] = np.stack([row[h], col[h]], -1)
        hit |= h
    return hit, where


def ssrt_frame(
    gbuf: dict,
    prep: PreparedEnv,
    cam_to_world: np.ndarray,
    fov_y_deg: float,
    env_to_world: np.ndarray | None = None,
    alpha: np.ndarray | None = None,
    seed: int = 0,
) -> np.ndarray:
    """Split-sum plus screen-space ray-traced visibility and one indirect bounce → HDR.

    * direct diffuse: SH9 irradiance × the shadowed fraction of ``SSRT_LIGHTS`` env light
      samples (shadow rays marched through the depth buffer — a ratio estimator, so an
      unoccluded pixel gets exactly split-sum's irradiance);
    * one bounce: ``SSRT_INDIRECT`` cosine-distributed rays; a hit gathers the hit pixel's
      direct radiance;
    * specular: the mirror ray is marched; a hit replaces the prefiltered env radiance.
    Needs ``depth`` besides albedo and normal.
    """
    sf = _surface(gbuf, cam_to_world, fov_y_deg, env_to_world, alpha)
    a, base, n_c, to_env = sf.a, sf.base, sf.n_c, sf.to_env
    depth = (np.asarray(gbuf["depth"], np.float64) * sf.inv_a)[..., 0]

    covered = a[..., 0] > 0.5
    zc = depth[covered]
    extent = float(zc.max() - zc.min()) if zc.size else 1.0
    scale = max(extent, 0.1 * float(zc.mean()) if zc.size else 1.0)
    max_dist, thickness = 1.0 * scale, 0.5 * scale
    P = _view_positions(depth, fov_y_deg)
    P_off = P + n_c * (2e-3 * np.maximum(depth, 1e-3))[..., None]  # avoid self-hits
    pix = np.nonzero(covered)
    Pm, nm = P_off[pix], n_c[pix]

    march = dict(depth=depth, fov_y_deg=fov_y_deg, max_dist=max_dist, thickness=thickness)
    shadow = _ssrt_shadow(prep, Pm, nm, to_env, seed, **march)  # direct diffuse: shadow rays toward env lights
    irradiance = np.maximum(sh9_basis(n_c @ to_env.T) @ prep.sh_irradiance, 0.0)
    kd = (1.0 - sf.metal)[..., None] * base
    direct_diffuse = kd * irradiance / np.pi
    direct_diffuse[pix] *= shadow[:, None]

    spec_scale = _spec_scale(sf)
    spec_env = _prefiltered(prep, sf.r_c @ to_env.T, sf.rough)
    direct = direct_diffuse + spec_env * spec_scale  # first pass: what a hit pixel emits

    indirect = _ssrt_indirect(Pm, nm, direct, seed, **march)  # one diffuse bounce

    # specular: marched mirror ray; a hit shows the hit pixel's radiance instead of the env
    hit, where = _march(Pm, sf.r_c[pix], depth, fov_y_deg, max_dist, thickness)
    spec = spec_env.copy()
    hp = (pix[0][hit], pix[1][hit])
    spec[hp] = direct[where[hit, 0], where[hit, 1]]

    surface = direct_diffuse + spec * spec_scale
    surface[pix] += kd[pix] * indirect
    return _composite(sf, prep, surface)


def _ssrt_shadow(prep: PreparedEnv, Pm, nm, to_env, seed: int, depth, fov_y_deg, max_dist, thickness) -> np.ndarray:
    """The shadowed fraction ``[M]`` of ``SSRT_LIGHTS`` env light samples at the covered pixels (ray origins
    ``Pm``, normals ``nm``): shadow rays marched through the depth buffer, weighted by cosine × luminance."""
    l_env, w_env = env_light_samples(prep.env, SSRT_LIGHTS, seed)
    l_cam = l_env @ to_env  # env-local → camera: row form of to_envᵀ l
    cos = np.maximum(nm @ l_cam.T, 0.0)  # [M, L]
    lum_w = w_env @ np.array([0.2126, 0.7152, 0.0722])
    vis = np.ones_like(cos)
    for j in range(SSRT_LIGHTS):
        m = cos[:, j] > 0
        if np.any(m):
            hit, _ = _march(Pm[m], np.broadcast_to(l_cam[j], (int(m.sum()), 3)), depth, fov_y_deg, max_dist, thickness)
            vis[np.nonzero(m)[0][hit], j] = 0.0
    num = (cos * vis) @ lum_w
    den = cos @ lum_w
    return np.where(den > 1e-12, num / np.maximum(den, 1e-12), 1.0)


def _ssrt_indirect(Pm, nm, direct, seed: int, depth, fov_y_deg, max_dist, thickness) -> np.ndarray:
    """One diffuse bounce ``[M, 3]``: ``SSRT_INDIRECT`` cosine-distributed rays from each covered pixel; a
    hit gathers the first-pass radiance ``direct`` of the pixel it hits."""
    rng = np.random.Generator(np.random.PCG64(seed + 1))
    indirect = np.zeros((len(nm), 3))
    t1 = np.where(np.abs(nm[:, 0:1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(nm, t1)
    t1 /= np.linalg.norm(t1, axis=-1, keepdims=True)
    t2 = np.cross(nm, t1)
    for k in range(SSRT_INDIRECT):
        u1 = (k + rng.random(len(nm))) / SSRT_INDIRECT
        u2 = rng.random(len(nm))
        r, ph = np.sqrt(u1), 2 * np.pi * u2
        d = t1 * (r * np.cos(ph))[:, None] + t2 * (r * np.sin(ph))[:, None] + nm * np.sqrt(1 - u1)[:, None]
        hit, where = _march(Pm, d, depth, fov_y_deg, max_dist, thickness)
        indirect[hit] += direct[where[hit, 0], where[hit, 1]]
    return indirect / SSRT_INDIRECT


def render_ssrt(gbuffers: dict, env: np.ndarray, cameras, env_to_world=None, alpha=None, seed: int = 0) -> np.ndarray:
    """SSRT render of a clip's G-buffers (each ``[F, H, W, C]``) → HDR ``[F, H, W, 3]``."""
    return _render_clip(ssrt_frame, gbuffers, env, cameras, env_to_world, alpha, ("albedo", "normal", "depth"), "SSRT",
                        seed=seed)
