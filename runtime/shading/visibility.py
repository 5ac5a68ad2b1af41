"""The visibility hint: the share of a pixel's diffuse irradiance that reaches it past the clip's depth buffer.

    V(p) = ∫ v(p, l) L(l) max(0, n·l) dω / ∫ L(l) max(0, n·l) dω,

v(p, l) = 0 where a screen-space shadow ray from p toward l hits the depth buffer. It multiplies the
unshadowed diffuse hint (runtime/shading/hints.py) and is one of the guided decoder's inputs.

The env map is split into two strata, each estimated on its own and weighted by its exact share of
the pixel's unshadowed irradiance (:class:`LightStrata`):

* **bright** — the texels far above the map's mean (a sun, lamps, windows: at most
  :data:`BRIGHT_TEXELS` lights, from a 64×128 area-averaged copy). Their irradiance at the pixel,
  ``D_b(n) = Σ_t E_t max(0, n·l_t)``, is summed exactly; with no more lights than the stratum's rays each
  light gets one ray (V_b exact up to the march), otherwise the rays sample them in proportion to each
  light's term of that sum, per pixel, so every ray of a pixel lands on light that reaches it;
* **sky** — the rest of the map. ``D_s(n)`` from its 9-coefficient SH irradiance; the rays are
  cosine-distributed about the normal and weighted by the sky's luminance along them (a ratio estimator),
  so a pixel in a sun's shadow still sees the sky.

    V = (D_b · V_b + D_s · V_s) / (D_b + D_s).

Each pixel's sample set is stratified and rotated by its own offsets (interleaved gradient noise,
Jimenez 2014: a function of the pixel only, so a static camera's frames do not shimmer); a 3×3
depth- and normal-aware filter (:func:`denoise`) then averages the sky's estimate over neighbours that
share the surface (the bright stratum, a few lights, is left sharp).

Light from below the env map's horizon (GROUND) is not tested: it stands for the ground's bounce, and
a scene's own floor, which would block it in the depth buffer, bounces much the same light back (the
preview has no bounce of its own; counting the floor as a blocker darkened every vertical face).

Shadow rays step along their line on screen (perspective-correct, :func:`march`). A step hits where the
ray point lies behind the buffer by less than the occluder's thickness plus the depth the ray advanced
during the step (so that coarse steps do not pass through what they cross), once it is :data:`START_PX`
pixels from its origin. The thickness is a body's width on screen (:func:`depth_buffers`), at least
:data:`THICKNESS` of its depth: background geometry far behind a ray does not shadow it, and a large
body stops the rays that enter it through a face out of view.

:func:`exhaustive_visibility` marches every texel of the map through the same test — the reference
the estimator converges to (tests/test_visibility.py).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from diffren.runtime.encodings import equirect_directions, sample_env

#: Least thickness of a depth-buffer sample, relative to its depth Z (depth_buffers).
THICKNESS = 0.1
#: Screen distance (pixels, Chebyshev) a shadow ray travels from its origin before a step can hit.
START_PX = 1.5
#: Most lights in the bright stratum (2×2 blocks of bright 64×128 texels, the strongest by energy),
#: and how far above the map's mean luminance a texel must be to count as bright.
BRIGHT_TEXELS = 48
BRIGHT_FACTOR = 12.0
#: The bright stratum's rays take this many times the march steps of the sky's: its shadows are the hard
#: ones, and a sun or lamp gives few distinct rays per pixel (a pixel's repeated rays are marched once).
BRIGHT_STEPS = 2
#: Fewest shadow rays worth a thread of their own in the march (below it, thread start-up costs more).
_RAYS_PER_THREAD = 65536
#: Shadow rays marched together: ~200 bytes each while marched, so ~50 MB a chunk.
_RAYS_PER_CHUNK = 1 << 18
#: The march drops the rays that are done once fewer than this share of its batch is left.
_COMPACT = 0.7
#: Side of the sky's octahedral luminance map (the sky rays' weights).
_SKY_OCT = 32
#: Bright-stratum resolution (area-averaged).
_BRIGHT_RES = (64, 128)
#: A stratum below this share of the map's energy gets no rays.
_MIN_SHARE = 1e-3
_LUMA = np.array([0.2126, 0.7152, 0.0722])


@dataclass(frozen=True)
class LightStrata:
    """An env map split for the visibility estimate (env-local directions)."""

    bright_dirs: np.ndarray  # [B, 3] float32 unit directions of the bright texels
    bright_energy: np.ndarray  # [B] float32 luminance × solid angle of each
    sky_sh: np.ndarray  # [9] float32: the sky's luminance irradiance, D_s(n) = Y(n) @ sky_sh
    sky_lum: np.ndarray  # [32, 32] float32: the sky's luminance (bright texels removed) as an octahedral map
    bright_share: float  # the bright texels' share of the map's energy
    bright_rgb: np.ndarray  # [B, 3] float32 RGB radiance × solid angle of each bright light
    sky_sh_rgb: np.ndarray  # [9, 3] float32: the sky's RGB irradiance, E_s(n) = Y(n) @ sky_sh_rgb

    def irradiance(self, n_env: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unshadowed RGB irradiance of each stratum at env-local unit normals ``n_env`` [..., 3] → (E_b, E_s),
        each [..., 3]: the bright lights summed exactly (a sun's max(0, n·l) has no SH ringing), the sky from
        its 9 SH coefficients."""
        from diffren.runtime.shading.classic import sh9_basis

        e_s = np.maximum(sh9_basis(n_env) @ self.sky_sh_rgb, 0.0).astype(np.float32)
        if self.bright_dirs.shape[0] == 0:
            return np.zeros_like(e_s), e_s
        flat = n_env.reshape(-1, 3).astype(np.float32)
        e_b = (np.maximum(flat @ self.bright_dirs.T, 0.0) @ self.bright_rgb).reshape(e_s.shape)
        return e_b.astype(np.float32), e_s


def light_strata(env: np.ndarray) -> LightStrata:
    """Split ``env`` [H, 2H, 3] into the bright and sky strata. Bright texels are found at 64×128 and
    merged per 2×2 block into one light at their energy-weighted mean direction (a sun keeps its
    direction to the 64×128 texel; a lamp becomes a few lights), the :data:`BRIGHT_TEXELS` strongest kept."""
    import cv2

    from diffren.runtime.shading.classic import _SH_BAND, _solid_angles, sh9_basis

    env = np.maximum(np.nan_to_num(np.asarray(env, np.float32), posinf=0.0), 0.0)
    h, w = _BRIGHT_RES
    src = env if env.shape[:2] == (h, w) else cv2.resize(env, (w, h), interpolation=cv2.INTER_AREA)
    lum = np.maximum(src.astype(np.float64) @ _LUMA, 0.0)
    energy = lum * _solid_angles(h, w)
    total = float(energy.sum())
    dirs = equirect_directions(h, w)
    bright = lum > BRIGHT_FACTOR * total / (4.0 * np.pi) if total > 0 else np.zeros_like(lum, bool)
    # the lights: bright texels per 2×2 block of the 64×128 map, their energy and colour from it, their
    # direction from the map itself (a low sun's elevation to a fraction of a texel: at 5° above the
    # horizon, the 64×128 texel's 1.4° would change its irradiance on the floor by a quarter)
    blocks = lambda a, k: a.reshape(a.shape[0] // k, k, a.shape[1] // k, k, *a.shape[2:]).sum((1, 3))  # noqa: E731
    e_b = np.where(bright, energy, 0.0)
    e_blk = blocks(e_b, 2).ravel()
    rgb_blk = blocks(np.where(bright[..., None], src.astype(np.float64) * _solid_angles(h, w)[..., None], 0.0),
                     2).reshape(-1, 3)
    fine = env if env.shape[0] % h == 0 and env.shape[1] == 2 * env.shape[0] and env.shape[0] >= h else src
    k = fine.shape[0] // (h // 2)
    e_fine = np.maximum(fine.astype(np.float64) @ _LUMA, 0.0) * _solid_angles(*fine.shape[:2])
    in_bright = np.repeat(np.repeat(bright, fine.shape[0] // h, 0), fine.shape[0] // h, 1)
    d_blk = blocks(equirect_directions(*fine.shape[:2]) * np.where(in_bright, e_fine, 0.0)[..., None], k).reshape(-1, 3)
    order = np.argsort(-e_blk, kind="stable")[:BRIGHT_TEXELS]
    order = order[e_blk[order] > 0]
    share = float(e_blk[order].sum() / total) if total > 0 else 0.0
    if share < _MIN_SHARE:
        order, share = order[:0], 0.0
    kept = np.zeros(e_blk.shape, bool)
    kept[order] = True
    removed = bright & np.repeat(np.repeat(kept.reshape(h // 2, w // 2), 2, 0), 2, 1)
    sky = np.where(removed, 0.0, lum)
    basis = sh9_basis(dirs.reshape(-1, 3)) * _solid_angles(h, w).reshape(-1, 1)
    sh = (basis * sky.reshape(-1, 1)).sum(0)
    sh_rgb = basis.T @ np.where(removed[..., None], 0.0, src.astype(np.float64)).reshape(-1, 3)  # [9, 3]
    oct_n = _SKY_OCT  # the sky's luminance at each octahedral texel's centre (bilinear in the 64×128 map)
    c = (np.arange(oct_n) + 0.5) / oct_n * 2.0 - 1.0
    fx, fz = np.meshgrid(c, c)  # row: z, column: x (as _octahedral)
    fy = 1.0 - np.abs(fx) - np.abs(fz)
    ox = np.where(fy < 0, (1.0 - np.abs(fz)) * np.sign(fx), fx)
    oz = np.where(fy < 0, (1.0 - np.abs(fx)) * np.sign(fz), fz)
    od = np.stack([ox, fy, oz], -1)
    od /= np.linalg.norm(od, axis=-1, keepdims=True)
    sky_small = sample_env(np.repeat(sky.astype(np.float32)[..., None], 3, -1), od)[..., 0]
    d = d_blk[order]
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return LightStrata(d.astype(np.float32), e_blk[order].astype(np.float32), (sh * _SH_BAND).astype(np.float32),
                       np.maximum(sky_small, 0.0), share, rgb_blk[order].astype(np.float32),
                       (sh_rgb * _SH_BAND[:, None]).astype(np.float32))


def split_rays(strata: LightStrata, rays: int) -> tuple[int, int]:
    """(bright, sky) rays per pixel out of ``rays``: half each where both strata carry light."""
    rays = int(rays)
    if strata.bright_dirs.shape[0] == 0:
        return 0, rays
    if strata.bright_share > 1.0 - _MIN_SHARE or rays < 2:
        return rays, 0
    kb = rays // 2
    return kb, rays - kb


@lru_cache(maxsize=16)
def pixel_noise(H: int, W: int, salt: int = 0) -> np.ndarray:
    """Interleaved gradient noise in [0, 1) ``[H, W]`` (Jimenez 2014); ``salt`` gives independent fields."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    x, y = x + 5.588238 * salt, y + 7.182813 * salt
    out = np.mod(52.9829189 * np.mod(0.06711056 * x + 0.00583715 * y, 1.0), 1.0).astype(np.float32)
    out.setflags(write=False)
    return out


def _frame_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An orthonormal tangent pair of unit vectors ``n`` [M, 3] (Duff et al. 2017)."""
    s = np.where(n[:, 2] >= 0, 1.0, -1.0).astype(np.float32)
    a = -1.0 / (s + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + s * n[:, 0] ** 2 * a, s * b, -s * n[:, 0]], -1)
    bt = np.stack([b, s + n[:, 1] ** 2 * a, -n[:, 1]], -1)
    return t.astype(np.float32), bt.astype(np.float32)


def bright_texels(n_env: np.ndarray, strata: LightStrata, k: int, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``k`` bright-stratum lights per pixel drawn ∝ E_t max(0, n·l_t), stratified with the pixel's offset
    ``u0`` [M]; returns (light indices [M, k], ascending per pixel; D_b [M])."""
    g = np.maximum(n_env @ strata.bright_dirs.T, 0.0) * strata.bright_energy[None, :]  # [M, B]
    d_b = g.sum(1)
    M, B = g.shape
    cdf = np.cumsum(g, axis=1) / np.maximum(d_b, 1e-30)[:, None]
    cdf[:, -1] = 1.0
    u = (np.arange(k, dtype=np.float32)[None, :] + u0[:, None]) / k  # [M, k] in [0, 1), ascending
    rows = np.arange(M, dtype=np.float64)[:, None]
    idx = np.searchsorted((cdf + rows).ravel(), (u + rows).ravel(), side="right").reshape(M, k) - (rows.astype(np.int64) * B)
    return np.clip(idx, 0, B - 1), d_b


@lru_cache(maxsize=8)
def sky_pattern(H: int, W: int, k: int) -> np.ndarray:
    """Each pixel's ``k`` cosine-distributed directions in its normal's frame ``[H, W, k, 3]`` (x, y
    tangent, z along the normal): stratified in radius, spread in angle by the golden ratio, rotated by
    the pixel's offsets (:func:`pixel_noise`). A function of the pixel only: fixed across frames."""
    u0, u1 = pixel_noise(H, W, 1)[..., None], pixel_noise(H, W, 2)[..., None]
    j = np.arange(k, dtype=np.float32)
    r = np.sqrt((j + u0) / k)
    phi = 2.0 * np.pi * np.mod(j * 0.618034 + u1, 1.0)
    out = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(1.0 - r * r, 0.0))], -1).astype(np.float32)
    out.setflags(write=False)
    return out


def sky_rays(n: np.ndarray, local: np.ndarray) -> np.ndarray:
    """The pattern ``local`` [M, k, 3] (:func:`sky_pattern` at each pixel) about unit normals ``n`` [M, 3]."""
    t, b = _frame_basis(n)
    return np.matmul(local, np.stack([t, b, n.astype(np.float32, copy=False)], 1))  # [M, k, 3] @ rows (t, b, n)


def _octahedral(d: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of unit directions ``d`` [..., 3] in a ``size``² octahedral map (+Y at the centre,
    −Y at the corners; Engelhardt & Dachsbacher 2008): a few multiplies a direction, no trigonometry."""
    inv = np.float32(1.0) / np.maximum(np.abs(d[..., 0]) + np.abs(d[..., 1]) + np.abs(d[..., 2]), np.float32(1e-12))
    x, z = d[..., 0] * inv, d[..., 2] * inv
    low = d[..., 1] < 0
    fx = np.where(low, (1.0 - np.abs(z)) * np.sign(x + 1e-30), x)
    fz = np.where(low, (1.0 - np.abs(x)) * np.sign(z + 1e-30), z)
    half = np.float32(size * 0.5)
    col = np.clip(((fx + 1.0) * half).astype(np.int32), 0, size - 1)
    row = np.clip(((fz + 1.0) * half).astype(np.int32), 0, size - 1)
    return row, col


def sky_radiance(d_env: np.ndarray, strata: LightStrata) -> np.ndarray:
    """The sky stratum's luminance along env-local unit directions ``d_env`` [..., 3]: the texel of its
    octahedral map (bright texels removed) each direction falls in."""
    row, col = _octahedral(d_env.astype(np.float32, copy=False), strata.sky_lum.shape[0])
    return strata.sky_lum[row, col]


def sky_irradiance(n_env: np.ndarray, strata: LightStrata) -> np.ndarray:
    """D_s(n) [M]: the sky stratum's unshadowed luminance irradiance at env-local normals ``n_env``."""
    from diffren.runtime.shading.classic import sh9_basis

    return np.maximum(sh9_basis(n_env) @ strata.sky_sh, 0.0).astype(np.float32)


def depth_buffers(depth: np.ndarray, cover: np.ndarray, fov: np.ndarray) -> np.ndarray:
    """What the march tests against, ``[2, F·H·W]`` float32 per pixel: the depth a ray point must be behind,
    ``lo`` = 1.001·Z + slope (+∞ where there is no occluder), and ``hi`` = Z + thickness, from

    * the view-space depth Z of an occluder (0 off-surface, and 0 on a pixel that straddles a depth edge:
      one whose depth lies between its two neighbours' on an axis where they differ by over 25 %, and
      which is on no plane with them — its depth, the mean over the pixel's footprint, is a blend of the
      near body and the far one, a surface that is not there, and a ray passing behind the body must not
      stop on it);
    * the slope bias — the largest depth change to a 4-neighbour on the same surface (within 5 % of Z,
      or on one plane with the opposite neighbour, linear in 1/Z: a floor seen at a grazing angle changes
      depth by more than 5 % a pixel, and must neither shadow itself nor count as an edge);
    * the thickness of the surface behind it: max(THICKNESS·Z, twice the distance to the nearest depth
      edge, in the scene's units at Z). A body is taken to be about as deep as it is wide on screen, so a
      large box stops the rays that enter it through a face out of view, while the rays that pass behind
      a thin post, or near an object's silhouette, are not stopped by it; the floor and walls, far from any
      edge, are solid.
    """
    import cv2

    F, H, W = depth.shape
    z = np.where(cover, depth, 0.0).astype(np.float32)
    w = np.where(z > 0, 1.0 / np.maximum(z, 1e-30), 0.0).astype(np.float32)  # 1/Z: linear on screen for a plane
    slope = np.zeros_like(z)
    edge = ~cover.copy()
    mixed = np.zeros(z.shape, bool)
    for axis in (1, 2):
        for shift in (1, -1):
            nb = np.roll(z, shift, axis=axis)
            d = np.abs(nb - z)
            w_nb, w_op = np.roll(w, shift, axis=axis), np.roll(w, -shift, axis=axis)
            planar = (w_op > 0) & (np.abs(w_nb - 2.0 * w + w_op) <= 0.1 * np.abs(w_nb - w))
            same = (nb > 0) & (z > 0) & ((d < 0.05 * z) | planar)
            slope = np.maximum(slope, np.where(same, d, 0.0))
            edge |= (z > 0) & ~same & (nb < z)  # the far side of a depth edge: where a body's silhouette ends
        a, b = np.roll(z, 1, axis=axis), np.roll(z, -1, axis=axis)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        w_a, w_b = np.roll(w, 1, axis=axis), np.roll(w, -1, axis=axis)
        on_plane = np.abs(w_a - 2.0 * w + w_b) <= 0.1 * np.maximum(np.abs(w_a - w), np.abs(w_b - w))
        mixed |= (lo > 0) & (z > 0) & (hi > 1.25 * lo) & (z > 1.05 * lo) & (1.05 * z < hi) & ~on_plane
    px_per_unit = 0.5 * H / np.tan(np.radians(np.asarray(fov, np.float64)) / 2.0)  # [F], at Z = 1
    thick = np.empty_like(z)
    for f in range(F):
        # a frame with no silhouette at all (a wall filling it) has no distance: cap it at the frame's size
        dist = np.minimum(cv2.distanceTransform((~edge[f]).astype(np.uint8), cv2.DIST_L2, 3), np.float32(H + W))
        thick[f] = np.maximum(THICKNESS * z[f], 2.0 * dist * z[f] / np.float32(px_per_unit[f]))
    z = np.where(mixed, np.float32(0.0), z)
    # what the march compares a ray point's depth q with: it hits where lo < q < hi + (the step's advance)
    lo = np.where(z > 0, z * np.float32(1.001) + slope, np.float32(np.inf))
    return np.stack([lo.reshape(-1), (z + thick).reshape(-1)]).astype(np.float32, copy=False)


def march(state: tuple, steps: int, flat_depth: np.ndarray, H: int, W: int, occluded: np.ndarray) -> None:
    """March one batch of shadow rays through the depth buffers in screen space; sets ``occluded[rid]`` on
    a hit.

    ``state`` = (nine ``[N]`` arrays E, G, K, c0, r0, ux, uy, S, q; base; rid), per ray: its origin's view-space
    depth E, the depth's rate along the ray G (−z(t) = E + G·t), and its screen line — origin offsets
    (c0, r0) from the frame's centre in pixels, unit direction (ux, uy), length S in pixels; K the rate that
    makes the screen distance s = K·t/(E + G·t) (the pinhole projection of the ray), so the depth at screen
    distance s is q = E·K/(K − s·G) (perspective-correct, one division a step); q the previous step's depth.
    Steps fall at s = S·(i/steps)^1.5, denser near the origin, so every ray takes ``steps`` steps along
    what it crosses on screen whatever its direction (a ray toward the camera no longer jumps over an
    object in one step). ``flat_depth``: :func:`depth_buffers` of the clip; ``base``: the offset of the ray's
    frame in it; ``rid``: the flat
    (pixel, ray) index into ``occluded``. A step hits where the ray point is behind the buffer's depth Z (by
    more than the depth's change across the pixel: a slope-scaled bias, so that a plane seen at a grazing
    angle does not shadow itself) and by less than the surface's thickness (:func:`depth_buffers`) plus
    the step's own depth advance, once it
    is :data:`START_PX` pixels from its
    origin (within them the buffer is the origin's own surface, and a grazing surface would shadow
    itself). Rays leave the batch as they hit or leave the frame."""
    fs, base, rid = state
    half_w, half_h, start = np.float32(W * 0.5), np.float32(H * 0.5), np.float32(START_PX)
    lo_buf, hi_buf = flat_depth
    E, G, K, c0, r0, ux, uy, S, q_prev = fs
    # per ray, once: the depth's numerator E·K, the origin's pixel offsets from the frame's corner
    EK, cx, cy, uy = E * K, half_w + c0, half_h - r0, -uy
    live = [EK, G, K, cx, cy, ux, uy, S, q_prev, base, rid]
    for i in range(1, int(steps) + 1):
        if rid.size == 0:
            break
        s = S * np.float32((i / steps) ** 1.5)
        qz = EK / (K - s * G)
        col = np.floor(cx + s * ux).astype(np.int32)
        row = np.floor(cy + s * uy).astype(np.int32)
        inside = (col.view(np.uint32) < W) & (row.view(np.uint32) < H)  # < 0 wraps past W
        # a point outside the frame reads some other texel (clipped to the buffer), and ``inside`` drops it;
        # np.take, not fancy indexing: it lets go of the GIL, so threads march in parallel
        at = base + row * W + col
        hit = (inside & (s >= start) & (qz > np.take(lo_buf, at, mode="clip"))
               & (qz < np.take(hi_buf, at, mode="clip") + np.abs(qz - q_prev)))
        occluded[rid[hit]] = True
        q_prev = live[8] = qz
        keep = inside & ~hit
        # a ray that left the frame stays out (the frustum is convex) and one that hit is already
        # marked, so dropping them is only worth its gathers once enough of the batch is done
        if np.count_nonzero(keep) < _COMPACT * keep.size:
            idx = np.flatnonzero(keep)
            live = [np.take(a, idx) for a in live]
            EK, G, K, cx, cy, ux, uy, S, q_prev, base, rid = live


def occluded_rays(fi: np.ndarray, P: np.ndarray, dirs: np.ndarray, sx: np.ndarray, sy: np.ndarray,
                  flat_depth: np.ndarray, steps: int, max_dist: float, H: int, W: int) -> np.ndarray:
    """Which of ``K`` shadow rays per pixel hit the depth buffer: pixels of frame ``fi`` [M] at view-space
    origins ``P`` [M, 3] with pixel scales ``sx``, ``sy`` [M], camera-space directions ``dirs`` [M, K, 3],
    each marched ``steps`` steps along its screen line out to ``max_dist`` along the ray (or the frame's
    border, or near the camera plane) → ``[M, K]`` bool (rays with dirs·n ≤ 0 are the caller's to mask)."""
    M, R = dirs.shape[:2]
    occluded = np.zeros(M * R, bool)
    L = dirs.astype(np.float32, copy=False)
    P = P.astype(np.float32, copy=False)
    E = np.broadcast_to(-P[:, 2:3], (M, R))  # per pixel, broadcast over its rays
    A, C = (P[:, 0] * sx)[:, None], (P[:, 1] * sy)[:, None]
    G, B, D = -L[..., 2], L[..., 0] * sx[:, None], L[..., 1] * sy[:, None]
    vx, vy = B * E - A * G, D * E - C * G  # d(screen offset)/dt at t = 0, times E²
    vn = np.sqrt(vx * vx + vy * vy)
    moves = vn > 1e-6 * E * E  # a ray along its pixel's line of sight stays on its pixel: nothing to hit
    vn = np.where(moves, vn, np.float32(1.0))
    K = vn / E
    t_end = np.where(G < 0, np.minimum(np.float32(max_dist), 0.95 * E / np.maximum(-G, 1e-12)), np.float32(max_dist))
    S = np.minimum(t_end * K / (E + G * t_end), np.float32(W + H))
    rows = [E, G, K, A / E[:, :1], C / E[:, :1], vx / vn, vy / vn, S]
    base = (fi * (H * W)).astype(np.int32)[:, None]
    if moves.all():
        keep = np.arange(M * R)
        flat = lambda a: np.ascontiguousarray(np.broadcast_to(a, (M, R)), np.float32).reshape(-1)  # noqa: E731
    else:
        keep = np.flatnonzero(moves.reshape(-1))
        flat = lambda a: np.ascontiguousarray(np.broadcast_to(a, (M, R))[moves], np.float32)  # noqa: E731
    state = [flat(a) for a in rows]
    state.append(state[0])  # the previous step's depth: the origin's at first
    base = np.ascontiguousarray(np.broadcast_to(base, (M, R)).reshape(-1)[keep])
    del A, B, C, D, G, vx, vy, vn, K, t_end, S, L, rows
    march((state, base, keep), steps, flat_depth, H, W, occluded)
    return occluded.reshape(M, R)


def _rotate(fi: np.ndarray, v: np.ndarray, mats: np.ndarray, inverse: bool) -> np.ndarray:
    """``mats[fi] @ v`` (``inverse``: ``mats[fi]ᵀ @ v``) for vectors ``v`` [M, ..., 3] of frames ``fi`` [M]
    (ascending, as np.nonzero gives them): one matrix product per frame."""
    out = np.empty_like(v, dtype=np.float32)
    cuts = np.flatnonzero(np.diff(fi)) + 1
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, fi.size]):
        if hi == lo:  # no vectors at all (e.g. no pixel faces the one light)
            continue
        R = mats[fi[lo]]
        # rows: (Rᵀ d)ᵀ = d·R, (R d)ᵀ = d·Rᵀ; as one [m·k, 3] product (a 3-d operand is m small ones)
        out[lo:hi] = (v[lo:hi].reshape(-1, 3) @ (R if inverse else R.T)).reshape(v[lo:hi].shape)
    return out


def visibility_chunk(fi, yi, xi, n, P, sx, sy, to_env, strata: LightStrata, rays: int, flat_depth, steps: int,
                     max_dist: float, H: int, W: int) -> np.ndarray:
    """The two strata's estimates (module docstring) for ``M`` covered pixels (frame ``fi``, row ``yi``,
    column ``xi``, camera-space normal ``n``, ray origin ``P``, pixel scales ``sx``, ``sy``) →
    ``[4, M]``: D_b, V_b, D_s, V_s (a stratum without rays: D = 0, V = 1). ``steps``: the sky rays' march
    steps (the bright ones take :data:`BRIGHT_STEPS` × as many), out to ``max_dist``."""
    kb, ks = split_rays(strata, rays)
    n_env = _rotate(fi, n, to_env, inverse=False)
    out = np.zeros((4, n.shape[0]), np.float32)
    out[1] = out[3] = 1.0
    B = strata.bright_dirs.shape[0]
    if kb and B <= kb:  # as few lights as rays (a sun, a lamp): each marched once, weighted exactly
        g = np.maximum(n_env @ strata.bright_dirs.T, 0.0) * strata.bright_energy[None, :]  # [M, B]
        out[0] = g.sum(1)
        m, j = np.nonzero(g > 0)
        d_cam = _rotate(fi[m], strata.bright_dirs[j], to_env, inverse=True)  # env-local → camera
        seen = np.zeros(g.shape, np.float32)
        seen[m, j] = (strata.bright_dirs[j, 1] < 0) | ~occluded_rays(  # below the env's horizon: not tested
            fi[m], P[m], d_cam[:, None], sx[m], sy[m], flat_depth, BRIGHT_STEPS * steps, max_dist, H, W)[:, 0]
        out[1] = np.where(out[0] > 0, (g * seen).sum(1) / np.maximum(out[0], 1e-30), 1.0)
    elif kb:
        idx, out[0] = bright_texels(n_env, strata, kb, pixel_noise(H, W, 0)[yi, xi])
        first = np.ones(idx.shape, bool)  # idx is sorted per pixel: march each distinct light once
        first[:, 1:] = idx[:, 1:] != idx[:, :-1]
        m, j = np.nonzero(first)
        d_cam = _rotate(fi[m], strata.bright_dirs[idx[m, j]], to_env, inverse=True)  # env-local → camera
        ok = np.einsum("mi,mi->m", d_cam, n[m]) > 0
        ground = strata.bright_dirs[idx[m, j], 1] < 0  # below the env's horizon: never tested (module docstring)
        seen = np.zeros(idx.shape, np.float32)
        seen[m, j] = (ground | ~occluded_rays(fi[m], P[m], d_cam[:, None], sx[m], sy[m], flat_depth,
                                              BRIGHT_STEPS * steps, max_dist, H, W)[:, 0]) & ok
        rep = np.maximum.accumulate(np.where(first, np.arange(kb)[None, :], 0), axis=1)
        out[1] = np.take_along_axis(seen, rep, 1).mean(1)
    if ks:
        d_cam = sky_rays(n, np.take(sky_pattern(H, W, ks).reshape(H * W, ks, 3), yi * W + xi, axis=0))
        d_env = _rotate(fi, d_cam, to_env, inverse=False)  # [M, K, 3] env-local
        w = sky_radiance(d_env, strata)
        occ = occluded_rays(fi, P, d_cam, sx, sy, flat_depth, steps, max_dist, H, W) & (d_env[..., 1] >= 0)
        sw = w.sum(1)
        out[3] = np.where(sw > 0, (w * ~occ).sum(1) / np.maximum(sw, 1e-30), 1.0)
        out[2] = sky_irradiance(n_env, strata)
    return out


def exhaustive_visibility(fi, n, P, sx, sy, to_env, env: np.ndarray, flat_depth, steps: int, max_dist: float,
                          H: int, W: int,
                          res: tuple[int, int] = _BRIGHT_RES) -> np.ndarray:
    """The reference: every texel of ``env`` (area-averaged to ``res``) marched through the same test,
    weighted by L·dω·max(0, n·l) → ``[M]``. Cost ∝ texels: for tests and evaluation, not rendering."""
    import cv2

    from diffren.runtime.shading.classic import _solid_angles

    h, w = res
    src = np.asarray(env, np.float32)
    src = src if src.shape[:2] == (h, w) else cv2.resize(src, (w, h), interpolation=cv2.INTER_AREA)
    e = ((src.astype(np.float64) @ _LUMA) * _solid_angles(h, w)).ravel()
    keep = e > 0
    dirs, e = equirect_directions(h, w).reshape(-1, 3)[keep].astype(np.float32), e[keep]
    out = np.ones(n.shape[0], np.float32)
    for m in range(n.shape[0]):
        d_cam = (dirs @ to_env[fi[m]])  # env-local → camera: rows d @ R = (Rᵀ d)ᵀ
        cos = d_cam @ n[m]
        up = cos > 0
        if not up.any():
            continue
        occ = occluded_rays(fi[m:m + 1], P[m:m + 1], d_cam[up][None], sx[m:m + 1], sy[m:m + 1], flat_depth,
                            steps, max_dist, H, W)[0] & (dirs[up, 1] >= 0)
        wt = e[up] * cos[up]
        out[m] = float((wt * ~occ).sum() / wt.sum())
    return out


def denoise(vis: np.ndarray, cover: np.ndarray, depth: np.ndarray, n_c: np.ndarray, radius: int = 1) -> np.ndarray:
    """A (2·radius+1)² cross-bilateral average of ``vis`` [F, H, W] over covered neighbours on the same
    surface: weights exp(−(ΔZ / 0.02Z)²) · max(0, n·n')⁸ (depth and camera-space normal ``n_c``)."""
    F, H, W = vis.shape
    pad = ((0, 0), (radius, radius), (radius, radius))
    v_p = np.pad(np.where(cover, vis, 0.0).astype(np.float32), pad)
    z_p = np.pad(np.where(cover, depth, 0.0).astype(np.float32), pad)
    c_p = np.pad(cover, pad)
    n_p = [np.pad(n_c[..., c].astype(np.float32), pad) for c in range(3)]  # one plane per axis: a dot is 3 products
    num = np.zeros((F, H, W), np.float32)
    den = np.zeros((F, H, W), np.float32)
    zs = np.maximum(0.02 * depth, 1e-6).astype(np.float32)
    depth, n_c = depth.astype(np.float32), n_c.astype(np.float32)
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            sl = (slice(None), slice(dy, dy + H), slice(dx, dx + W))
            wz = np.exp(-np.square((z_p[sl] - depth) / zs))
            dot = n_p[0][sl] * n_c[..., 0] + n_p[1][sl] * n_c[..., 1] + n_p[2][sl] * n_c[..., 2]
            wn = np.square(np.square(np.square(np.maximum(dot, 0.0))))
            wgt = wz * wn * c_p[sl]
            num += wgt * v_p[sl]
            den += wgt
    return np.where(cover & (den > 0), num / np.maximum(den, 1e-12), vis).astype(np.float32)


@dataclass(frozen=True)
class RayOrigins:
    """The covered pixels of a clip as shadow-ray origins (flat, ``[M]`` / ``[M, 3]``)."""

    fi: np.ndarray  # frame
    yi: np.ndarray  # row
    xi: np.ndarray  # column
    n: np.ndarray  # camera-space unit normal
    P: np.ndarray  # view-space origin (P.z = −Z), nudged off the surface along n
    sx: np.ndarray  # pixels per unit of x/z
    sy: np.ndarray  # pixels per unit of y/z
    max_dist: float  # how far along a ray the march goes (the clip's depth extent)


def ray_origins(depth: np.ndarray, cover: np.ndarray, n_c: np.ndarray, fov: np.ndarray) -> RayOrigins:
    """Shadow-ray origins of the ``cover``ed pixels of view-space depth ``depth`` [F, H, W] with camera-space
    unit normals ``n_c`` [F, H, W, 3] and vertical fields of view ``fov`` [F] (degrees); rays are marched
    out to the clip's depth extent (at least a tenth of its mean depth)."""
    F, H, W = depth.shape
    fi, yi, xi = np.nonzero(cover)
    tan_y = np.tan(np.radians(np.asarray(fov, np.float64)) / 2.0).astype(np.float32)
    sx, sy = (0.5 * W / (tan_y * (W / H)))[fi], (0.5 * H / tan_y)[fi]
    z = depth[fi, yi, xi].astype(np.float32)
    ray = np.stack([((xi + 0.5) / W * 2 - 1) / (2 * sx / W), (1 - (yi + 0.5) / H * 2) / (2 * sy / H),
                    -np.ones_like(z)], -1).astype(np.float32)
    n = n_c[fi, yi, xi].astype(np.float32)
    P = ray * z[:, None] + n * (2e-3 * z)[:, None]
    scale = max(float(z.max() - z.min()), 0.1 * float(z.mean())) if z.size else 1.0
    return RayOrigins(fi, yi, xi, n, P, sx.astype(np.float32), sy.astype(np.float32), scale)


def estimate_visibility(depth: np.ndarray, cover: np.ndarray, n_c: np.ndarray, to_env: np.ndarray, fov: np.ndarray,
                        strata: LightStrata, rays: int, steps: int, threads: int = 1, filtered: bool = True,
                        strata_maps: bool = False):
    """The visibility hint ``[F, H, W]`` (1 off-surface): the two-stratum estimate (module docstring)
    with ``rays`` shadow rays per ``cover``ed pixel, each marched in ``steps`` steps through its frame's
    depth buffer; ``to_env`` [F, 3, 3] camera → env-local; ``filtered``: the sky's estimate then
    :func:`denoise`d. ``strata_maps``: also each stratum's own visibility, (V, V_b, V_s), so that a caller
    can shadow each stratum's irradiance in colour.

    The covered pixels are taken in chunks of about :data:`_RAYS_PER_CHUNK` rays, ``threads`` chunks
    marched in parallel (numpy releases the GIL in its loops). Every ray is independent, so the result
    depends neither on ``threads`` nor on the chunks, and the memory is that of ``threads`` chunks,
    whatever the clip's length, size or ray count (all rays at once held ~200 bytes a ray: 2.9 GB for
    12 frames of 171×128 at 48 rays).
    """
    F, H, W = depth.shape
    o = ray_origins(depth, cover, n_c, fov)
    if o.fi.size == 0:
        one = np.ones((F, H, W), np.float32)
        return (one, one, one) if strata_maps else one
    parts = np.zeros((4, F, H, W), np.float32)  # D_b, V_b, D_s, V_s
    parts[1] = parts[3] = 1.0
    common = dict(to_env=np.asarray(to_env, np.float32), strata=strata, rays=int(rays), flat_depth=depth_buffers(depth, cover, fov),
                  steps=int(steps), max_dist=o.max_dist, H=H, W=W)
    per = max(1, _RAYS_PER_CHUNK // max(1, int(rays)))  # pixels per chunk
    chunks = [slice(s, s + per) for s in range(0, o.fi.size, per)]

    def run(sl: slice) -> None:  # disjoint pixels: no two chunks write one element of parts
        parts[:, o.fi[sl], o.yi[sl], o.xi[sl]] = visibility_chunk(o.fi[sl], o.yi[sl], o.xi[sl], o.n[sl], o.P[sl], o.sx[sl],
                                                             o.sy[sl], **common)

    workers = max(1, min(int(threads), len(chunks), o.fi.size * int(rays) // _RAYS_PER_THREAD + 1))
    if workers == 1:
        for sl in chunks:
            run(sl)
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(run, chunks))
    d_b, v_b, d_s, v_s = parts
    if filtered:  # the sky's estimate is the noisy one; a few bright lights give (nearly) hard shadows
        v_s = denoise(v_s, cover, depth, n_c)
    den = d_b + d_s
    vis = np.where(cover & (den > 0), (d_b * v_b + d_s * v_s) / np.maximum(den, 1e-30), 1.0).astype(np.float32)
    return (vis, v_b, v_s) if strata_maps else vis


def reference_visibility(depth: np.ndarray, cover: np.ndarray, n_c: np.ndarray, to_env: np.ndarray, fov: np.ndarray,
                         env: np.ndarray, steps: int) -> np.ndarray:
    """:func:`exhaustive_visibility` of every covered pixel, as ``[F, H, W]`` (1 off-surface), marched
    as the bright stratum's rays are (``BRIGHT_STEPS · steps`` steps)."""
    F, H, W = depth.shape
    vis = np.ones((F, H, W), np.float32)
    o = ray_origins(depth, cover, n_c, fov)
    vis[o.fi, o.yi, o.xi] = exhaustive_visibility(o.fi, o.n, o.P, o.sx, o.sy, np.asarray(to_env, np.float32), env,
                                                  depth_buffers(depth, cover, fov), BRIGHT_STEPS * int(steps), o.max_dist, H, W)
    return vis
