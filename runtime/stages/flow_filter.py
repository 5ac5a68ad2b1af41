"""Temporal filtering of the estimate along the frames' own motion: the flicker out, the motion kept.

A network run on windows of frames gives estimates that change from frame to frame where the frames
themselves do not (a pan across one photograph: results/photos/photos.md). :class:`FlowFilter` replaces
each frame's estimate by a weighted mean of its own and its neighbours' (frames t ± 1 … t ± ``radius``),
each carried to frame t's pixels by the optical flow between the frames:

1. **correspondence** — DIS flow between the frames' tone-mapped 8-bit luminance in both directions
   (runtime/stages/multiview.py ``_flow``, at ``upsample``× the frame size), kept where it is
   forward–backward consistent within ``fb_tolerance`` pixels;
2. **weights** — a consistent match counts with ``exp(−(ΔI / sigma)²)``, ΔI the luminance difference
   between frame t and the warped neighbour (occlusions, specular changes and lighting keep their own
   value), times how well the two agree as patches: the zero-mean normalised cross-correlation over
   ``window``² pixels, mapped linearly from ``zncc_low`` (weight 0) to ``zncc_high`` (1) — flow between
   unrelated frames matches single luminances, not patches — except in flat patches (luminance std below
   ``flat_std`` in both), where there is no texture to correlate; and only where both pixels are covered.
   Frame t's own value has weight 1;
3. **the mean** — albedo, roughness and metallic averaged; normals (camera space, DESIGN §3) averaged
   after rotating the neighbour's into frame t's camera where the clip's cameras are known (by
   R_tᵀ R_j, R the camera-to-world rotations), then renormalised; depth is left as estimated (relative per frame,
   it changes with the camera's motion). An estimated coverage (none was given with the frames) becomes the
   weighted vote of the frame's own call and its consistent matches' (weight as above, whether covered or
   not): covered where the vote reaches ½, so that a pixel does not flip between covered and uncovered from
   frame to frame; a given coverage is left as it is.

The filter is linear in each buffer with weights from the frames alone, so it is exposure-invariant
(the luminance is the exposure-normalised frames' the networks saw) and a constant estimate stays
constant.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from diffren.runtime.stages.base import split_alpha, with_alpha

#: DecomposeOptions.temporal: "flow" — this filter over clips of more than one frame; "off" — per window.
TEMPORAL_MODES = ("flow", "off")
#: The buffers it filters (depth is left alone: see the module docstring).
FILTERED = ("albedo", "normal", "roughness", "metallic")


@dataclass(frozen=True)
class FlowFilterConfig:
    radius: int = 2
    upsample: int = 2
    fb_tolerance: float = 1.0  # pixels (frame resolution)
    sigma: float = 0.04  # luminance difference (tone-mapped, [0, 1]) at which a match counts e⁻¹
    window: int = 7
    zncc_low: float = 0.8
    zncc_high: float = 0.97
    flat_std: float = 0.01


def _box(x: np.ndarray, cfg: FlowFilterConfig) -> np.ndarray:
    import cv2

    return cv2.boxFilter(x, -1, (cfg.window, cfg.window), borderType=cv2.BORDER_REFLECT)


def _patch_stats(a: np.ndarray, cfg: FlowFilterConfig) -> tuple[np.ndarray, np.ndarray]:
    """A frame's window means and variances of its luminance ``a`` ``[H, W]`` (once per frame)."""
    ma = _box(a, cfg)
    return ma, np.maximum(_box(a * a, cfg) - ma * ma, 0.0)


def _patch_agreement(a: np.ndarray, stats_a, b: np.ndarray, cfg: FlowFilterConfig) -> np.ndarray:
    """The ZNCC weight of step 2 between luminances ``a`` (its :func:`_patch_stats` ``stats_a``) and ``b``
    ``[H, W]`` (b warped; NaN outside)."""
    ok = np.isfinite(b)
    b = np.where(ok, b, a)
    (ma, va), mb = stats_a, _box(b, cfg)
    vb = np.maximum(_box(b * b, cfg) - mb * mb, 0.0)
    z = (_box(a * b, cfg) - ma * mb) / np.sqrt(np.maximum(va * vb, 1e-12))
    w = np.clip((z - cfg.zncc_low) / (cfg.zncc_high - cfg.zncc_low), 0.0, 1.0)
    flat = (np.sqrt(va) < cfg.flat_std) & (np.sqrt(vb) < cfg.flat_std)
    return np.where(ok, np.where(flat, 1.0, w), 0.0).astype(np.float32)


def _warp(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``img [H, W, C]`` sampled at ``x``, ``y`` (runtime/stages/multiview.py ``_sample``: bilinear, NaN
    outside), its channel axis kept where C = 1."""
    from diffren.runtime.stages.multiview import _sample

    return _sample(np.ascontiguousarray(img, np.float32), x, y).reshape(img.shape)


class FlowFilter:
    """``(buffers, alpha, rgb, cameras) -> (buffers, fraction)``: the filtered estimate and the fraction of
    covered pixels that took a neighbour's value with weight ≥ ½ (module docstring)."""

    def __init__(self, config: FlowFilterConfig = FlowFilterConfig()):
        self.config = config

    def __call__(self, est: dict, alpha: np.ndarray | None, rgb: np.ndarray, cameras=None,
                 filter_coverage: bool = False):
        from diffren.runtime.stages.multiview import _flow, _luminance

        cfg = self.config
        F, H, W = rgb.shape[:3]
        gray = _luminance(rgb).astype(np.float32)
        g8 = [np.clip(np.round(g * 255.0), 0, 255).astype(np.uint8) for g in gray]
        cov = np.ones((F, H, W), bool) if alpha is None else alpha[..., 0] > 0.5
        names = [b for b in FILTERED if b in est]
        rot = None
        if cameras is not None and len(cameras) == F:
            rot = np.stack([np.asarray(c.cam_to_world, np.float64)[:3, :3] for c in cameras]).astype(np.float32)
        out = dict(est)
        for b in names:
            out[b] = np.empty(est[b].shape, np.float32)
        vote = alpha is not None and filter_coverage  # an estimated coverage: a weighted vote along the flow
        new_alpha = np.empty_like(alpha) if vote else alpha
        strong = np.zeros((F, H, W), bool)
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        flows: dict[tuple[int, int], np.ndarray] = {}  # (a, b) → flow a → b, for the frames within reach

        def flow(a: int, b: int) -> np.ndarray:
            if (a, b) not in flows:
                flows[(a, b)] = _flow(g8[a], g8[b], cfg.upsample)
            return flows[(a, b)]

        for t in range(F):  # one frame's sums at a time: the working set does not grow with the clip
            for key in [k for k in flows if min(k) < t - cfg.radius]:
                del flows[key]
            stats_t = _patch_stats(gray[t], cfg)
            sums = {b: est[b][t].astype(np.float32).copy() for b in names}
            wsum = np.ones((H, W), np.float32)
            a_sum, a_w = (cov[t].astype(np.float32), np.ones((H, W), np.float32)) if vote else (None, None)
            for j in range(max(0, t - cfg.radius), min(F, t + cfg.radius + 1)):
                if j == t:
                    continue
                fw = flow(t, j)
                x, y = xx + fw[..., 0], yy + fw[..., 1]
                back = _warp(flow(j, t), x, y)  # forward–backward consistent within fb_tolerance
                ok = np.isfinite(back).all(-1) & (np.linalg.norm(fw + np.nan_to_num(back), axis=-1) < cfg.fb_tolerance)
                gj = _warp(gray[j][..., None], x, y)[..., 0]
                cj = _warp(cov[j].astype(np.float32)[..., None], x, y)[..., 0]
                w = (np.exp(-((np.nan_to_num(gj, nan=9.0) - gray[t]) / cfg.sigma) ** 2)
                     * _patch_agreement(gray[t], stats_t, gj, cfg))
                if vote:  # the coverage's vote counts every consistent match, covered or not
                    wa = np.where(ok & np.isfinite(cj), w, 0.0).astype(np.float32)
                    a_sum += wa * np.nan_to_num(cj)
                    a_w += wa
                w = np.where(ok & cov[t] & (np.nan_to_num(cj) > 0.99), w, 0.0).astype(np.float32)
                for b in names:
                    v = _warp(est[b][j], x, y)
                    if b == "normal" and rot is not None:  # neighbour j's camera space → frame t's
                        v = v @ (rot[t].T @ rot[j]).T
                    sums[b] += w[..., None] * np.nan_to_num(v)
                wsum += w
                strong[t] |= w >= 0.5
            for b in names:
                v = sums[b] / wsum[..., None]
                if b == "normal":
                    v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-6)
                out[b][t] = v
            if vote:
                new_alpha[t] = (a_sum / a_w >= 0.5)[..., None].astype(new_alpha.dtype)
        fraction = float(strong[cov].mean()) if cov.any() else 0.0
        return (out, fraction, new_alpha) if filter_coverage else (out, fraction)


@dataclass
class FlowFilterRecord:
    key = "temporal_filter"
    fraction: float
    config: dict

    def to_json(self) -> dict:
        return {"filtered": list(FILTERED), "neighbour_weighted_pixels": round(self.fraction, 4),
                "how": "runtime/stages/flow_filter.py", "config": self.config}


class FlowFilterStage:
    """The filter as a post-stage, ``stage(buffers, ctx) -> (buffers, record)`` (runtime/stages/base.py):
    with ``ctx.options.temporal`` "flow", on a clip of more than one frame."""

    key = "temporal_filter"

    def __init__(self, part: FlowFilter | None = None):
        self.part = part if part is not None else FlowFilter()

    def __call__(self, buffers: dict, ctx) -> tuple[dict, FlowFilterRecord | None]:
        est, alpha = split_alpha(buffers)
        if getattr(ctx.options, "temporal", "off") != "flow" or ctx.n_frames < 2 or not any(b in est for b in FILTERED):
            return buffers, None
        with ctx.timer.stage("temporal filter"):
            if ctx.alpha_given:  # the frames' own coverage: as given
                est, fraction = self.part(est, alpha, ctx.rgb, ctx.cameras)
            else:  # an estimated coverage is voted on along the flow too
                est, fraction, alpha = self.part(est, alpha, ctx.rgb, ctx.cameras, filter_coverage=True)
        return with_alpha(est, alpha), FlowFilterRecord(fraction, asdict(self.part.config))


__all__ = ("TEMPORAL_MODES", "FILTERED", "FlowFilterConfig", "FlowFilter", "FlowFilterRecord", "FlowFilterStage")
