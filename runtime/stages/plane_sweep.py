"""Depth from known cameras by plane sweeping: a photometric cost over the clip's frames, the best plane
per pixel refined to a fraction of a plane, and a confidence from the frames' geometric agreement.

For each frame i (the reference) and each of its neighbours j (frames i ± k, k = 1 … ``neighbours``):

1. **planes** — ``planes`` depths Z, uniform in 1/Z, from far (1/Z near 0) to the depth at which a point
   on the reference's central ray moves ``max_disparity`` of the frame's width into the nearest neighbour
   (the focal length in pixels × that neighbour's baseline / Z), so the sweep's step is a fixed fraction of
   a pixel of motion whatever the clip's units;
2. **cost** — frame j's luminance (the tone-mapped frames, as the flow stage reads them) sampled where the
   reference pixel's point at depth Z projects (one bilinear lookup per plane), compared with the
   reference over a ``window``² window by zero-mean normalised cross-correlation: cost = 1 − ZNCC in
   [0, 2], insensitive to the exposure and white balance differences of footage; a window that leaves
   frame j has no cost;
3. **aggregation** — per plane, the mean of the neighbours' costs truncated at ``cost_cap`` (a surface
   hidden in some neighbours costs at most the cap there, so the neighbours that see it decide);
4. **depth** — the plane of least aggregated cost, refined by the parabola through it and its two
   neighbours (in 1/Z, where the planes are uniform);
5. **confidence** — each frame's depth is checked against the other frames': the reference pixel's point
   projected into frame j lands on a pixel whose depth puts it within ``agree_rel`` of its own depth in
   j. The confidence is the number of agreeing neighbours over ``min_agree`` (clipped to 1), times the
   photometric gate (the best cost below ``max_cost``: a match, not the least bad of none) and how
   trackable the pixel is (the structure tensor's smaller eigenvalue; flat regions match any plane). The
   depth of a confident pixel is the mean of its own and its agreeing neighbours' estimates.

The parallax of each confident pixel (the angle between the two rays to its point) is returned for the
caller's "too little motion" test.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffren.runtime.geometry import camera_rays_world, project


@dataclass(frozen=True)
class SweepConfig:
    neighbours: int = 3
    planes: int = 48
    max_disparity: float = 0.3  # the nearest plane's motion into the nearest neighbour, × frame width
    window: int = 5
    cost_cap: float = 1.0  # a neighbour's cost counts at most this (ZNCC 0: no correlation)
    max_cost: float = 0.5  # 1 − ZNCC of an accepted match
    agree_rel: float = 0.02
    min_agree: int = 2
    texture_eig: float = 4e-4


def _box(x: np.ndarray, k: int) -> np.ndarray:
    """The mean over a k × k window of each ``[..., H, W]`` image (zero outside), by integral images."""
    r = k // 2
    pad = [(0, 0)] * (x.ndim - 2) + [(r + 1, r), (r + 1, r)]
    c = np.pad(x, pad).cumsum(-2).cumsum(-1)
    s = c[..., k:, k:] - c[..., :-k, k:] - c[..., k:, :-k] + c[..., :-k, :-k]
    return s / np.float32(k * k)


def _neighbours(i: int, F: int, k: int) -> list[int]:
    return [j for d in range(1, k + 1) for j in (i - d, i + d) if 0 <= j < F]


def _inverse_depths(cams, i: int, js: list[int], H: int, W: int, cfg: SweepConfig) -> np.ndarray:
    o_i = np.asarray(cams[i].cam_to_world, np.float64)[:3, 3]
    base = min(float(np.linalg.norm(np.asarray(cams[j].cam_to_world, np.float64)[:3, 3] - o_i)) for j in js)
    f_px = 0.5 * H / np.tan(np.radians(cams[i].fov_y_deg) / 2.0)
    inv_max = cfg.max_disparity * W / max(f_px * base, 1e-12)  # 1/Z of the nearest plane
    return (np.arange(1, cfg.planes + 1, dtype=np.float64) / cfg.planes * inv_max)


def _box2(x: np.ndarray, k: int) -> np.ndarray:
    """:func:`_box` of each ``[D, H, W]`` plane: one OpenCV box filter over the planes stacked with k//2
    zero rows between them (so that no window reaches into the next plane)."""
    import cv2

    D, H, W = x.shape
    r = k // 2
    xp = np.zeros((D, H + 2 * r, W), np.float32)
    xp[:, r:r + H] = x
    out = cv2.boxFilter(xp.reshape(-1, W), -1, (k, k), borderType=cv2.BORDER_CONSTANT)
    return out.reshape(D, H + 2 * r, W)[:, r:r + H]


def _aggregated_cost(gray: list[np.ndarray], cams, i: int, js: list[int], inv_z: np.ndarray,
                     cfg: SweepConfig) -> np.ndarray:
    """``[D, H, W]`` float32: per plane, the mean over the neighbours j with a cost (the whole window lands
    inside frame j) of min(1 − ZNCC, ``cost_cap``) — a surface hidden in a neighbour costs at most the cap
    there, so the neighbours that see it decide; inf where no neighbour has a cost."""
    import cv2

    H, W = gray[i].shape
    D, k = inv_z.size, cfg.window
    ref = gray[i]
    mu_r = _box(ref, k)
    sd_r = np.sqrt(np.maximum(_box(ref * ref, k) - mu_r * mu_r, 0.0))
    o_i, d_i = camera_rays_world(cams[i], H, W)
    total = np.zeros((D, H, W), np.float32)
    count = np.zeros((D, H, W), np.float32)
    Z = (1.0 / inv_z).astype(np.float32)[:, None, None]
    for j in js:
        C = np.asarray(cams[j].cam_to_world, np.float64)
        a = ((o_i - C[:3, 3]) @ C[:3, :3]).astype(np.float32)  # the point o_i + Z·d_i in camera j: a + Z·b
        b = (d_i @ C[:3, :3]).astype(np.float32)
        t = np.float32(np.tan(np.radians(cams[j].fov_y_deg) / 2.0))
        zj = -(a[2] + Z * b[..., 2])  # [D, H, W]
        front = zj > 1e-6
        inv = np.float32(1.0) / np.where(front, zj, np.float32(np.inf))
        x = (a[0] + Z * b[..., 0]) * (inv * np.float32(0.5 * H / t)) + np.float32(0.5 * W - 0.5)
        y = (a[1] + Z * b[..., 1]) * (inv * np.float32(-0.5 * H / t)) + np.float32(0.5 * H - 0.5)
        ok = front & (x > -0.5) & (x < W - 0.5) & (y > -0.5) & (y < H - 0.5)
        x[~ok] = -10.0
        y[~ok] = -10.0
        wj = cv2.remap(gray[j], x.reshape(D * H, W), y.reshape(D * H, W), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0.0).reshape(D, H, W)
        full = _box2(ok.astype(np.float32), k) > 1.0 - 1e-4  # the whole window lands inside frame j
        mu_w = _box2(wj, k)
        sd_w = np.sqrt(np.maximum(_box2(wj * wj, k) - mu_w * mu_w, 0.0))
        cov = _box2(wj * ref, k) - mu_w * mu_r
        cost = 1.0 - cov / np.maximum(sd_w * sd_r, np.float32(1e-5))
        np.minimum(cost, np.float32(cfg.cost_cap), out=cost)
        total += np.where(full, cost, 0.0)
        count += full
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(count > 0, total / count, np.float32(np.inf)).astype(np.float32)


def _best_plane(agg: np.ndarray, inv_z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-cost plane refined by a parabola in 1/Z → (depth ``[H, W]``, its cost)."""
    D = agg.shape[0]
    b = np.argmin(agg, axis=0)
    c0 = np.take_along_axis(agg, b[None], 0)[0]
    lo, hi = np.take_along_axis(agg, np.maximum(b - 1, 0)[None], 0)[0], np.take_along_axis(agg, np.minimum(b + 1, D - 1)[None], 0)[0]
    inner = (b > 0) & (b < D - 1) & np.isfinite(lo) & np.isfinite(hi) & np.isfinite(c0)
    lo, hi, c = (np.where(inner, v, 0.0) for v in (lo, hi, c0))
    den = lo - 2.0 * c + hi
    inner &= den > 1e-9
    off = np.where(inner, 0.5 * (lo - hi) / np.where(inner, den, 1.0), 0.0)
    step = inv_z[1] - inv_z[0] if inv_z.size > 1 else inv_z[0]
    inv = inv_z[b] + np.clip(off, -0.5, 0.5) * step
    return (1.0 / np.maximum(inv, 1e-12)).astype(np.float32), c0


def _texture(gray: np.ndarray, eig: float) -> np.ndarray:
    """runtime/stages/multiview.py ``_texture`` for luminance in [0, 1]."""
    import cv2

    return np.clip(cv2.cornerMinEigenVal(gray.astype(np.float32), 5, 3) / eig, 0.0, 1.0)


def plane_sweep_depth(gray: list[np.ndarray], cams, cfg: SweepConfig = SweepConfig()):
    """Frames' luminance (``[H, W]`` float32 in [0, 1]) and their cameras → (depth ``[F, H, W]``, confidence
    ``[F, H, W]`` in [0, 1], parallax in degrees of the confident pixels ``[N]``) (module docstring)."""
    import cv2

    F = len(gray)
    H, W = gray[0].shape
    depth = np.zeros((F, H, W), np.float32)
    gate = np.zeros((F, H, W), np.float32)
    for i in range(F):
        js = _neighbours(i, F, cfg.neighbours)
        inv_z = _inverse_depths(cams, i, js, H, W, cfg)
        depth[i], cost = _best_plane(_aggregated_cost(gray, cams, i, js, inv_z, cfg), inv_z)
        gate[i] = (cost < cfg.max_cost) * _texture(gray[i], cfg.texture_eig)
    # geometric agreement: frame i's point seen from frame j lies on frame j's depth
    agree = np.zeros((F, H, W), np.float32)
    zsum = depth.astype(np.float64).copy()
    paral = []
    for i in range(F):
        o_i, d_i = camera_rays_world(cams[i], H, W)
        p = o_i + depth[i][..., None].astype(np.float64) * d_i
        for j in _neighbours(i, F, cfg.neighbours):
            x, y, zj = project(cams[j], H, W, p)
            ok = np.isfinite(x) & np.isfinite(y) & (zj > 0)
            dj = cv2.remap(depth[j], np.where(ok, x, -10).astype(np.float32), np.where(ok, y, -10).astype(np.float32),
                           cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            good = ok & (dj > 0) & (np.abs(dj - zj) <= cfg.agree_rel * zj) & (gate[j] > 0)
            agree[i] += good
            # the agreeing neighbour's depth, seen along frame i's ray: Z_i · (its depth / the point's depth in j)
            zsum[i] += np.where(good, depth[i] * dj / np.where(good, zj, 1.0), 0.0)
            o_j = np.asarray(cams[j].cam_to_world, np.float64)[:3, 3]
            ri, rj = p - o_i, p - o_j
            cos = (ri * rj).sum(-1) / np.maximum(np.linalg.norm(ri, axis=-1) * np.linalg.norm(rj, axis=-1), 1e-12)
            paral.append(np.degrees(np.arccos(np.clip(cos[good], -1.0, 1.0))))
    conf = np.clip(agree / cfg.min_agree, 0.0, 1.0) * gate
    fused = (zsum / (1.0 + agree)).astype(np.float32)
    return np.where(conf > 0, fused, depth), conf.astype(np.float32), (np.concatenate(paral) if paral else np.zeros(0))


__all__ = ("SweepConfig", "plane_sweep_depth")
