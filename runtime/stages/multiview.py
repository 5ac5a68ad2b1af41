"""Depth from the clip's own motion: depth with the clip's cameras, a per-pixel confidence, and edge-aware
filling.

The depth comes from one of two estimators (``MultiViewConfig.method``): ``"flow"`` (the default), dense
correspondence and triangulation, below; or ``"sweep"``, plane sweeping with a photometric cost over the
neighbouring frames and a confidence from their geometric agreement (runtime/stages/plane_sweep.py). On the
held-out v3 split the flow is the better one (abs-rel 0.100 at 26 % of the pixels against the sweep's 0.159 at
15 %, results/multiview.md); the sweep wins on the textured constructed scenes of tests/test_multiview.py.

The flow estimator:

For each frame i and each of its neighbours j (frames i ± ``stride``·k, k = 1 … ``neighbours``):

1. **correspondence** — OpenCV's DIS optical flow between the frames' tone-mapped 8-bit luminance at one
   metered exposure (the clip scaled so that its median lit luminance is ``exposure_reference``, the
   networks' reference: the hint does not depend on the input's exposure; a dark clip tone-mapped as it
   came left DIS no texture), with 6-px patches every 2 px and 20 refinement iterations
   (:data:`DEPTH_DIS`),
   computed at ``upsample``× the frame size (the frames are small; DIS's patches need texture at
   their scale), forward (i → j) and backward (j → i), each pair's once (:class:`ClipFlows`); with
   ``chain`` (the default) only between neighbouring frames, a farther partner reached by composing them
   (DIS loses large motions: the whole 8-frame clip as partners, composed, gave abs-rel 0.095 at 13 %
   against 0.102 at 12 %, on the frames at their rendered exposure, for three partners each side by their own DIS, at the same time: 1.55 s for six
   held-out clips on one thread, where computing each pair's flows anew for both its frames took 2.3 s);
2. **consistency** — a match survives where the backward flow at its end point returns within
   ``fb_tolerance`` pixels of where it started;
3. **triangulation** — the two rays (the pixel's in camera i, its match's in camera j) meet, in the
   least-squares sense, at a point whose view-space depth along camera i is the estimate (the rays'
   forward components are 1, runtime/geometry.py camera_rays_world, so the ray parameter is Z);
   matches behind either camera are dropped;
4. **weights** — each estimate is weighted by its parallax (the rays' angle at the point, saturating
   at ``full_parallax_deg``), its reprojection error into camera j (Gaussian, ``reproj_sigma`` px) and
   how trackable the pixel is (the structure tensor's smaller eigenvalue: flat regions and straight
   edges match anywhere along them).

Per pixel the estimates of all neighbours are fused by their weighted median; the confidence is the
total weight times the agreement of the estimates (the weighted fraction within ``agree_rel`` of the
median), in [0, 1]. Then the **cross-frame check** of multi-view stereo fusion
(:func:`geometric_consistency`): a pixel's point, projected into the other frames, must land where their own
fused depth agrees within ``consistency_rel`` in at least ``consistent_views`` of them, or its confidence is
scaled down by the fraction that do — the flows of one frame's partners can agree on a wrong match (the far
floor, a surface occluded in the partners), another frame's own estimate seldom repeats it. Chosen on the v3
tuning split (experiments/multiview_consistency.py, results/multiview_consistency.md): 4 views within 2 %
keep 17.6 % of the covered pixels at abs-rel 0.048 (per-frame scale + shift), where no check kept 28.1 % at
0.078 — the setting that keeps the most pixels at ≤ 0.05. Where the confidence is low the depth is filled
edge-aware: a normalised
convolution of log depth under the frame's guided filter (cv2.ximgproc), so that filled depth follows
the frame's edges.

The stage returns None (no hint) when the clip's cameras are unknown, fewer than two, or move too
little: the median parallax of the matched pixels below ``min_parallax_deg`` — a tripod shot, a pure
rotation (every ray pair meets at infinity) or a single image. The record says which and the
threshold.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from diffren.runtime.geometry import camera_rays_world, cameras_have_baseline, project
from diffren.runtime.pixel_inverse import EXPOSURE_REFERENCE
from diffren.runtime.stages.plane_sweep import SweepConfig, plane_sweep_depth


@dataclass(frozen=True)
class DisParams:
    """DIS settings over OpenCV's MEDIUM preset (the defaults here are the preset's: 8-px patches every 3 px,
    5 variational refinement iterations)."""
    patch: int = 8
    stride: int = 3
    refine_iters: int = 5


#: The depth stage's DIS: small, dense patches and more variational refinement (chosen on the v3 tuning
#: split, 23 moving clips: abs-rel 0.094 at 28 % of the pixels with the preset → 0.078 at 26 %, 1.3× the time).
DEPTH_DIS = DisParams(patch=6, stride=2, refine_iters=20)


@dataclass(frozen=True)
class MultiViewConfig:
    method: str = "flow"  # "flow": correspondence + triangulation; "sweep": runtime/stages/plane_sweep.py
    sweep: SweepConfig = SweepConfig()
    neighbours: int = 7
    chain: bool = True  # farther partners through the neighbours' composed flows (ClipFlows), not their own DIS
    stride: int = 1
    upsample: int = 2
    fb_tolerance: float = 1.0  # pixels (frame resolution)
    full_parallax_deg: float = 4.0
    min_parallax_deg: float = 0.75
    reproj_sigma: float = 1.0  # pixels
    agree_rel: float = 0.05
    texture_eig: float = 4e-4  # structure-tensor min eigenvalue (gray in [0, 1]) of a fully trackable pixel
    fill_radius: int = 4
    fill_eps: float = 1e-3
    exposure_reference: float = EXPOSURE_REFERENCE  # median lit luminance the frames are scaled to
    dis: DisParams | None = DEPTH_DIS  # None: OpenCV's MEDIUM preset
    consistent_views: int = 4  # other frames whose own fused depth must agree with a pixel's point (0: off)
    consistency_rel: float = 0.02  # their agreement: |Z_j(x_j) − Z_j(p)| ≤ consistency_rel · Z_j(p)


@dataclass
class DepthHint:
    depth: np.ndarray  # [F, H, W] view-space depth (the cameras' units); filled where confidence is low
    confidence: np.ndarray  # [F, H, W] in [0, 1]
    record: dict

    def network_hint(self) -> tuple[np.ndarray, np.ndarray]:
        """The inverse network's hint channels (runtime/pixel_inverse.py): log depth relative to each
        frame's confidence-weighted median, and the confidence."""
        logz = np.log(np.maximum(self.depth, 1e-6))
        out = np.zeros_like(logz)
        for f in range(len(logz)):
            w = self.confidence[f]
            med = _weighted_median_1d(logz[f].ravel(), w.ravel()) if w.sum() > 0 else float(np.median(logz[f]))
            out[f] = logz[f] - med
        return out.astype(np.float32), self.confidence.astype(np.float32)


def _luminance(rgb: np.ndarray) -> np.ndarray:
    """The frames' tone-mapped luminance in [0, 1] (float32), what correspondence is computed on."""
    from diffren.runtime.encodings import tonemap

    return tonemap(rgb) @ np.array([0.2126, 0.7152, 0.0722], np.float32)


def _to8(y: np.ndarray) -> np.ndarray:
    """Luminance in [0, 1] → the 8-bit image DIS reads."""
    return np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)


def _gray8(rgb: np.ndarray) -> np.ndarray:
    return _to8(_luminance(rgb))


def metered_gray8(rgb: np.ndarray, reference: float = EXPOSURE_REFERENCE) -> list[np.ndarray]:
    """The frames ``[F, H, W, 3]``' 8-bit tone-mapped luminance at one metered exposure (the clip scaled so
    that its median lit luminance is ``reference``), frame by frame (no scaled copy of the clip)."""
    from diffren.runtime.shading.hints import frame_exposure_scale

    k = np.float32(reference / frame_exposure_scale(rgb))
    return [_gray8(f * k) for f in rgb]


def _flow(a: np.ndarray, b: np.ndarray, up: int, dis_params: DisParams | None = None) -> np.ndarray:
    """DIS flow a → b in frame pixels ``[H, W, 2]`` (computed at ``up``× the size; ``dis_params``: None
    for OpenCV's MEDIUM preset)."""
    import cv2

    H, W = a.shape
    if up > 1:
        a = cv2.resize(a, (W * up, H * up), interpolation=cv2.INTER_CUBIC)
        b = cv2.resize(b, (W * up, H * up), interpolation=cv2.INTER_CUBIC)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    if dis_params is not None:
        dis.setPatchSize(dis_params.patch)
        dis.setPatchStride(dis_params.stride)
        dis.setVariationalRefinementIterations(dis_params.refine_iters)
    f = dis.calc(a, b, None)
    if up > 1:
        f = cv2.resize(f, (W, H), interpolation=cv2.INTER_AREA) / up
    return f.astype(np.float32)


class ClipFlows:
    """``flows(a, b)`` → the flow from frame a to frame b ``[H, W, 2]`` (NaN where it leaves the frame):
    DIS between neighbours (:func:`_flow`, at ``upsample``× the size), each pair once; farther frames composed
    through them (``chain``: a → a+1 → … → b, each step's flow sampled where the previous one lands; a few
    warps of the flow field, redone after :meth:`forget_before` rather than kept) or, without ``chain``, DIS
    between the two (kept). Shared by the temporal filter (runtime/stages/flow_filter.py) and this stage."""

    def __init__(self, gray8, upsample: int, chain: bool = True, dis_params: DisParams | None = None):
        self.gray8 = gray8  # gray8(f): frame f's 8-bit luminance
        self.upsample, self.chain, self.dis_params = int(upsample), bool(chain), dis_params
        self.flows: dict[tuple[int, int], np.ndarray] = {}  # DIS flows
        self.composed: dict[tuple[int, int], np.ndarray] = {}  # chained, for the current frame
        H, W = gray8(0).shape
        self.yy, self.xx = np.mgrid[0:H, 0:W].astype(np.float32)

    def __call__(self, a: int, b: int) -> np.ndarray:
        if self.chain and abs(b - a) > 1:  # a → (b ∓ 1), then that frame's step to b where it lands
            if (a, b) not in self.composed:
                m = b - 1 if b > a else b + 1
                f1 = self(a, m)
                x1 = self.xx + np.nan_to_num(f1[..., 0], nan=-1e6)  # NaN: the chain left the frame, and stays out
                step = _sample(self(m, b), x1, self.yy + np.nan_to_num(f1[..., 1])).reshape(f1.shape)
                self.composed[(a, b)] = f1 + step
            return self.composed[(a, b)]
        if (a, b) not in self.flows:
            self.flows[(a, b)] = _flow(self.gray8(a), self.gray8(b), self.upsample, self.dis_params)
        return self.flows[(a, b)]

    def forget_before(self, frame: int) -> None:
        """A new frame: drop the DIS flows of pairs with a frame before ``frame`` (out of reach from here
        on) and every composed flow (the working set stays that of one frame's reach, whatever the clip)."""
        for key in [k for k in self.flows if min(k) < frame]:
            del self.flows[key]
        self.composed.clear()


def _texture(gray: np.ndarray, eig: float) -> np.ndarray:
    """How trackable each pixel is, in [0, 1]: the structure tensor's smaller eigenvalue (5×5 window)
    over ``eig`` — flat regions and straight edges (the aperture problem) get little weight."""
    import cv2

    lam = cv2.cornerMinEigenVal(gray.astype(np.float32) / 255.0, 5, 3)
    return np.clip(lam / eig, 0.0, 1.0)


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)


def pixel_to_ray(camera, H: int, W: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """World rays (unit forward component) through continuous pixel positions ``x``, ``y`` (pixel
    centres at integer + 0.5 … here integer indices are centres, as the flow's grid)."""
    C = np.asarray(camera.cam_to_world, np.float64)
    t = np.tan(np.radians(camera.fov_y_deg) / 2.0)
    u = ((x + 0.5) / W * 2.0 - 1.0) * t * (W / H)
    v = (1.0 - (y + 0.5) / H * 2.0) * t
    d = np.stack([u, v, -np.ones_like(u)], -1)
    return d @ C[:3, :3].T


def triangulate(o_i, d_i, o_j, d_j) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares meeting point of rays o_i + s·d_i and o_j + u·d_j: (s, u), per pixel."""
    a = (d_i * d_i).sum(-1)
    b = (d_i * d_j).sum(-1)
    c = (d_j * d_j).sum(-1)
    w = o_i - o_j
    d = (d_i * w).sum(-1)
    e = (d_j * w).sum(-1)
    den = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - c * d) / den
        u = (a * e - b * d) / den
    return s, u


def fb_check(fw: np.ndarray, bw: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where flow ``fw`` (a → b, ``[H, W, 2]``, NaN where it leaves the frame) lands, (x, y), and where it
    is forward–backward consistent: the backward flow ``bw`` (b → a) at its end point returns within
    ``tolerance`` pixels of where it started ``[H, W]``."""
    H, W = fw.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    x, y = xx + np.nan_to_num(fw[..., 0], nan=-1e6), yy + np.nan_to_num(fw[..., 1])  # NaN: off the frame
    back = np.stack([_sample(bw[..., 0], x, y), _sample(bw[..., 1], x, y)], -1)
    fb = np.linalg.norm(fw + back, axis=-1)
    return x, y, np.isfinite(fb) & (fb < tolerance)


def consistent_flow(a: np.ndarray, b: np.ndarray, up: int, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Flow a → b ``[H, W, 2]`` (:func:`_flow`) and where it is forward–backward consistent (:func:`fb_check`)."""
    fw = _flow(a, b, up)
    return fw, fb_check(fw, _flow(b, a, up), tolerance)[2]


def _pair_estimates(gray, cameras, i: int, j: int, cfg: MultiViewConfig, flows: ClipFlows):
    """Depth estimates of frame i's pixels from frame j, their weights and parallax (degrees); ``flows``
    the clip's (each pair's flow computed once, for both frames' estimates)."""
    H, W = gray[i].shape
    xj, yj, ok = fb_check(flows(i, j), flows(j, i), cfg.fb_tolerance)
    o_i, d_i = camera_rays_world(cameras[i], H, W)
    d_j = pixel_to_ray(cameras[j], H, W, xj.astype(np.float64), yj.astype(np.float64))
    o_j = np.asarray(cameras[j].cam_to_world, np.float64)[:3, 3]
    s, u = triangulate(o_i[None, None], d_i, o_j[None, None], d_j)
    ok &= np.isfinite(s) & (s > 1e-6) & np.isfinite(u) & (u > 1e-6)
    p = o_i + d_i * np.where(ok, s, 1.0)[..., None]
    ri, rj = p - o_i, p - o_j
    cosang = (ri * rj).sum(-1) / np.maximum(np.linalg.norm(ri, axis=-1) * np.linalg.norm(rj, axis=-1), 1e-12)
    parallax = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    px, py, _ = project(cameras[j], H, W, p)
    reproj = np.hypot(px - xj, py - yj)
    w = np.minimum(parallax / cfg.full_parallax_deg, 1.0) * np.exp(-0.5 * (reproj / cfg.reproj_sigma) ** 2)
    w = w * _texture(gray[i], cfg.texture_eig)
    w = np.where(ok & np.isfinite(w), w, 0.0)
    return np.where(ok, s, np.nan), w, np.where(ok, parallax, np.nan)


def _weighted_median_1d(v: np.ndarray, w: np.ndarray) -> float:
    o = np.argsort(v)
    c = np.cumsum(w[o])
    return float(v[o][np.searchsorted(c, 0.5 * c[-1])])


def _fuse(est: np.ndarray, w: np.ndarray, agree_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel weighted median over the neighbour axis 0 and the confidence."""
    n = est.shape[0]
    v = np.where(w > 0, est, np.inf)
    o = np.argsort(v, axis=0)
    vs = np.take_along_axis(v, o, 0)
    ws = np.take_along_axis(np.where(w > 0, w, 0.0), o, 0)
    c = np.cumsum(ws, 0)
    total = c[-1]
    k = np.minimum((c < 0.5 * total[None]).sum(0), n - 1)
    med = np.take_along_axis(vs, k[None], 0)[0]
    med = np.where(total > 0, med, np.nan)
    agree = (np.where(np.abs(est - med[None]) <= agree_rel * med[None], w, 0.0)).sum(0)
    conf = np.where(total > 0, np.minimum(total / max(1, n) * 2.0, 1.0) * agree / np.maximum(total, 1e-12), 0.0)
    return med, np.clip(conf, 0.0, 1.0)


def geometric_consistency(depth: np.ndarray, conf: np.ndarray, cameras, need: int, rel: float,
                          reach: int | None = None) -> np.ndarray:
    """How far each pixel's fused depth is confirmed by the other frames' own fused depth, in [0, 1]
    ``[F, H, W]``: the pixel's point projected into frame j (``reach``: only frames within that many of it,
    the fusion's partners; None: all) lands where frame j's depth (its confident pixels, bilinear; NaN
    elsewhere) is within ``rel`` of the point's depth in camera j; the count of such frames over ``need``,
    saturating at 1 (the fusion check of multi-view stereo: an error that the neighbours' flows share, an
    occlusion or a repeated texture, is seldom repeated by another frame's own estimate). A frame with fewer
    partners than ``need`` (a short clip) needs all of them."""
    F, H, W = depth.shape
    ok_d = np.where(conf >= 0.5, depth, np.nan).astype(np.float32)
    out = np.zeros((F, H, W), np.float32)
    for i in range(F):
        o_i, d_i = camera_rays_world(cameras[i], H, W)
        p = o_i + d_i * np.nan_to_num(depth[i], nan=1.0)[..., None]
        partners = [j for j in range(F) if j != i and (reach is None or abs(j - i) <= reach)]
        count = np.zeros((H, W), np.float32)
        for j in partners:
            x, y, z = project(cameras[j], H, W, p)
            zj = _sample(ok_d[j], np.nan_to_num(x, nan=-1e6), np.nan_to_num(y, nan=-1e6))
            with np.errstate(invalid="ignore"):
                count += (np.abs(zj - z) <= rel * z) & (z > 0)
        n = max(1, min(need, len(partners)))
        out[i] = np.where(np.isfinite(depth[i]), np.minimum(count / n, 1.0), 0.0)
    return out


def fill_edge_aware(depth: np.ndarray, conf: np.ndarray, guide: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """Log depth filled where the confidence is low: a confidence-weighted guided filter of log depth
    over the frame (normalised convolution); confident pixels keep their value."""
    import cv2

    g = guide.astype(np.float32) / 255.0 if guide.dtype == np.uint8 else guide.astype(np.float32)
    logz = np.where(np.isfinite(depth) & (depth > 0), np.log(np.maximum(depth, 1e-9)), 0.0).astype(np.float32)
    c = np.where(np.isfinite(depth) & (depth > 0), conf, 0.0).astype(np.float32)
    num = cv2.ximgproc.guidedFilter(g, logz * c, radius, eps)
    den = cv2.ximgproc.guidedFilter(g, c, radius, eps)
    filled = num / np.maximum(den, 1e-6)
    if (den <= 1e-6).any():  # nothing confident nearby: the frame's confident median
        filled = np.where(den > 1e-6, filled, float(np.median(logz[c > 0])) if (c > 0).any() else 0.0)
    lo, hi = (float(logz[c > 0].min()), float(logz[c > 0].max())) if (c > 0).any() else (0.0, 0.0)
    return np.exp(np.where(c >= 0.5, logz, np.clip(filled, lo, hi))).astype(np.float32)


class MultiViewDepth:
    """``(rgb [F, H, W, 3], cameras) -> (DepthHint | None, record)`` (module docstring)."""

    def __init__(self, config: MultiViewConfig = MultiViewConfig()):
        if config.method not in ("sweep", "flow"):
            raise ValueError(f"MultiViewConfig.method: 'sweep' or 'flow', not {config.method!r}")
        self.config = config

    def __call__(self, rgb: np.ndarray, cameras) -> tuple[DepthHint | None, dict]:
        cfg = self.config
        F = len(rgb)
        record = {"config": asdict(cfg)}
        if cameras is None or len(cameras) != F or F < 2:
            return None, dict(record, hint=False, why="no cameras" if cameras is None else "fewer than two frames")
        if not cameras_have_baseline(cameras):
            return None, dict(record, hint=False, why="the camera does not move (no baseline)")
        gray = metered_gray8(rgb, cfg.exposure_reference)
        H, W = gray[0].shape
        depth = np.zeros((F, H, W), np.float32)
        conf = np.zeros((F, H, W), np.float32)
        parallaxes = []
        if cfg.method == "sweep":
            raw, conf, par = plane_sweep_depth([g.astype(np.float32) / 255.0 for g in gray], cameras, cfg.sweep)
            depth = np.stack([fill_edge_aware(raw[i], conf[i], gray[i], cfg.fill_radius, cfg.fill_eps) for i in range(F)])
            parallaxes.append(par)
        flows = ClipFlows(lambda f: gray[f], cfg.upsample, cfg.chain, cfg.dis)
        fused = np.full((F, H, W), np.nan, np.float32)  # the flow's per-frame fused depth, before filling
        for i in range(F if cfg.method == "flow" else 0):
            flows.forget_before(i - cfg.neighbours * cfg.stride)
            js = [i + s * k * cfg.stride for k in range(1, cfg.neighbours + 1) for s in (-1, 1)]
            js = [j for j in js if 0 <= j < F]
            est, wts = [], []
            for j in js:
                e, w, par = _pair_estimates(gray, cameras, i, j, cfg, flows)
                est.append(e)
                wts.append(w)
                parallaxes.append(par[np.isfinite(par)])
            med, c = _fuse(np.stack(est), np.stack(wts), cfg.agree_rel)
            fused[i], conf[i] = med, c
        if cfg.method == "flow":
            if cfg.consistent_views > 0:
                conf = conf * geometric_consistency(fused, conf, cameras, cfg.consistent_views, cfg.consistency_rel,
                                                    cfg.neighbours * cfg.stride)
            for i in range(F):
                depth[i] = fill_edge_aware(fused[i], conf[i], gray[i], cfg.fill_radius, cfg.fill_eps)
        par = np.concatenate(parallaxes) if parallaxes else np.zeros(0)
        median_par = float(np.median(par)) if par.size else 0.0
        record.update(median_parallax_deg=median_par, min_parallax_deg=cfg.min_parallax_deg,
                      confident_fraction=float((conf >= 0.5).mean()))
        if median_par < cfg.min_parallax_deg:
            return None, dict(record, hint=False,
                              why=f"too little parallax (median {median_par:.2f}° < {cfg.min_parallax_deg}°)")
        record["hint"] = True
        return DepthHint(depth, conf, record), record
