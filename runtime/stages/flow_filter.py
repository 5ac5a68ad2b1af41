"""Temporal filtering of the estimate along the frames' own motion: the flicker out, the motion kept.

A network run on windows of frames gives estimates that change from frame to frame where the frames
themselves do not (a pan across one photograph: results/photos/photos.md). :class:`FlowFilter` replaces
each frame's estimate by a weighted mean of its own and its neighbours' (frames t ± 1 … t ± ``radius``),
each carried to frame t's pixels by the optical flow between the frames:

1. **correspondence** — DIS flow between neighbouring frames' tone-mapped 8-bit luminance in both
   directions (runtime/stages/multiview.py ``_flow``, at ``upsample``× the frame size); a farther frame
   is reached by composing them (``chain``: t → t+1 → … → j, each step's flow sampled where the
   previous one lands, so the clip costs 2(F − 1) flows whatever the radius) or, without ``chain``, by
   flow between the two frames themselves; kept where it is forward–backward consistent within
   ``fb_tolerance`` pixels;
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

from dataclasses import asdict, dataclass, replace

import numpy as np

from diffren.runtime.stages.base import split_alpha, with_alpha
from diffren.runtime.stages.multiview import ClipFlows, fb_check

#: DecomposeOptions.temporal: "flow" — this filter over clips of more than one frame; "off" — per window.
TEMPORAL_MODES = ("flow", "off")
#: The buffers it filters (depth is left alone: see the module docstring).
FILTERED = ("albedo", "normal", "roughness", "metallic")


#: Frames either side a frame is averaged with (DecomposeOptions.temporal_radius).
RADIUS = 6


@dataclass(frozen=True)
class FlowFilterConfig:
    radius: int = RADIUS
    chain: bool = True  # farther frames through the neighbours' composed flows (module docstring, step 1)
    upsample: int = 2
    fb_tolerance: float = 1.0  # pixels (frame resolution)
    sigma: float = 0.04  # luminance difference (tone-mapped, [0, 1]) at which a match counts e⁻¹
    guide_sigma: float = 0.15  # the same for the guide's (``guide``: in the display space the metrics use)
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

    def with_radius(self, radius: int) -> "FlowFilter":
        """This filter, reaching ``radius`` frames either side."""
        return self if int(radius) == self.config.radius else FlowFilter(replace(self.config, radius=int(radius)))

    def __call__(self, est: dict, alpha: np.ndarray | None, rgb: np.ndarray, cameras=None,
                 filter_coverage: bool = False, names: tuple | None = None, guide: np.ndarray | None = None,
                 in_place: bool = False, exposure: float = 1.0):
        """``names``: the buffers of ``est`` to filter (default: those of :data:`FILTERED` it has);
        ``guide`` ``[F, H, W, 3]``: HDR frames whose own tone-mapped luminance difference to the warped
        neighbour's also gates each match, with ``exp(−(ΔI / guide_sigma)²)`` — what the filtered values are
        themselves, where they may change where the input does not (a highlight under another light); ΔI in
        the display transform PSNR is measured in (runtime/encodings.py ``tonemap``), so differences the
        metrics barely see are averaged and those they do see are kept. ``in_place``: the filtered
        frames are written over ``est``'s own float32 arrays (the caller's, changed), each frame's original
        kept only while a later frame may still read it (±radius): a clip's copy less. ``exposure``: the factor
        that brings ``rgb`` to the exposure the networks saw (Decompose.exposure_factor), so that the weights
        do not depend on the camera's."""
        cfg = self.config
        F, H, W = rgb.shape[:3]
        frames = _Frames(rgb, alpha, guide, exposure)
        names = [b for b in (FILTERED if names is None else names) if b in est]
        rot = None
        if cameras is not None and len(cameras) == F:
            rot = np.stack([np.asarray(c.cam_to_world, np.float64)[:3, :3] for c in cameras]).astype(np.float32)
        out = dict(est)
        for b in names:
            out[b] = est[b] if in_place and est[b].dtype == np.float32 else np.empty(est[b].shape, np.float32)
        originals: dict[tuple[str, int], np.ndarray] = {}  # (buffer, frame) → as estimated, where out is est
        vote = alpha is not None and filter_coverage  # an estimated coverage: a weighted vote along the flow
        new_alpha = np.empty_like(alpha) if vote else alpha
        n_strong = n_cov = 0
        flow = ClipFlows(frames.gray8, cfg.upsample, cfg.chain)
        for t in range(F):  # one frame's sums at a time: the working set does not grow with the clip
            flow.forget_before(t - cfg.radius)
            frames.forget_before(t - cfg.radius)
            sums = {b: est[b][t].astype(np.float32).copy() for b in names}
            wsum = np.ones((H, W), np.float32)
            a_sum, a_w = (frames.cov(t).astype(np.float32), np.ones((H, W), np.float32)) if vote else (None, None)
            strong = np.zeros((H, W), bool)
            for j in range(max(0, t - cfg.radius), min(F, t + cfg.radius + 1)):
                if j == t:
                    continue
                (x, y), w, wa, cj = self._match(frames, flow, t, j)
                if vote:  # the coverage's vote counts every consistent match, covered or not
                    a_sum += wa * np.nan_to_num(cj)
                    a_w += wa
                w = np.where(frames.cov(t) & (np.nan_to_num(cj) > 0.99), w, 0.0).astype(np.float32)
                for b in names:
                    v = _warp(originals.get((b, j), est[b][j]), x, y)
                    if b == "normal" and rot is not None:  # neighbour j's camera space → frame t's
                        v = v @ (rot[t].T @ rot[j]).T
                    sums[b] += w[..., None] * np.nan_to_num(v)
                wsum += w
                strong |= w >= 0.5
            n_strong, n_cov = n_strong + int((strong & frames.cov(t)).sum()), n_cov + int(frames.cov(t).sum())
            for b in names:
                v = sums[b] / wsum[..., None]
                if b == "normal":
                    v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-6)
                if out[b] is est[b]:  # frames t + 1 … t + radius still read frame t as estimated
                    originals[(b, t)] = est[b][t].copy()
                    originals.pop((b, t - cfg.radius), None)
                out[b][t] = v
            if vote:
                new_alpha[t] = (a_sum / a_w >= 0.5)[..., None].astype(new_alpha.dtype)
        fraction = n_strong / n_cov if n_cov else 0.0
        return (out, fraction, new_alpha) if filter_coverage else (out, fraction)

    def _match(self, frames: "_Frames", flow: ClipFlows, t: int, j: int):
        """Frame t's pixels in frame j: (x, y) where they land, the match weight w of step 2 where the flow is
        consistent (0 elsewhere), the same before the coverage test (``wa``, for the vote) and frame j's
        coverage warped there (``cj``)."""
        cfg = self.config
        x, y, ok = fb_check(flow(t, j), flow(j, t), cfg.fb_tolerance)
        gt = frames.gray(t)
        gj = _warp(frames.gray(j)[..., None], x, y)[..., 0]
        cj = _warp(frames.cov(j).astype(np.float32)[..., None], x, y)[..., 0]
        w = np.exp(-((np.nan_to_num(gj, nan=9.0) - gt) / cfg.sigma) ** 2) * _patch_agreement(gt, frames.stats(t, cfg), gj, cfg)
        if frames.guided:
            yj = _warp(frames.guide(j)[..., None], x, y)[..., 0]
            w = w * np.exp(-((np.nan_to_num(yj, nan=9.0) - frames.guide(t)) / cfg.guide_sigma) ** 2)
        w = np.where(ok, w, 0.0).astype(np.float32)
        return (x, y), w, np.where(np.isfinite(cj), w, 0.0).astype(np.float32), cj


class _Frames:
    """A clip's per-frame views for the filter — luminance (float and 8-bit), the guide's, the coverage,
    frame t's window statistics — made when first asked for and dropped once out of reach, so that the
    filter holds a radius of them, not the clip (and the display transform's temporaries are a frame's)."""

    def __init__(self, rgb: np.ndarray, alpha: np.ndarray | None, guide: np.ndarray | None, exposure: float = 1.0):
        self.rgb, self.alpha, self.guide_rgb, self.k = rgb, alpha, guide, np.float32(exposure)
        self.shape = rgb.shape[1:3]
        self.guided = guide is not None
        self._cache: dict[tuple[str, int], np.ndarray] = {}

    def _get(self, kind: str, f: int, make):
        if (kind, f) not in self._cache:
            self._cache[(kind, f)] = make()
        return self._cache[(kind, f)]

    def gray(self, f: int) -> np.ndarray:
        from diffren.runtime.stages.multiview import _luminance

        return self._get("gray", f, lambda: _luminance(self.rgb[f] * self.k if self.k != 1 else self.rgb[f])
                         .astype(np.float32))

    def gray8(self, f: int) -> np.ndarray:
        from diffren.runtime.stages.multiview import _to8

        return self._get("gray8", f, lambda: _to8(self.gray(f)))

    def guide(self, f: int) -> np.ndarray:
        from diffren.runtime.stages.multiview import _luminance

        return self._get("guide", f, lambda: _luminance(self.guide_rgb[f]).astype(np.float32))

    def cov(self, f: int) -> np.ndarray:
        return self._get("cov", f, lambda: (np.ones(self.shape, bool) if self.alpha is None
                                            else self.alpha[f, ..., 0] > 0.5))

    def stats(self, f: int, cfg: FlowFilterConfig):
        return self._get("stats", f, lambda: _patch_stats(self.gray(f), cfg))

    def forget_before(self, frame: int) -> None:
        for key in [k for k in self._cache if k[1] < frame]:
            del self._cache[key]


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
        part = self.part.with_radius(getattr(ctx.options, "temporal_radius", self.part.config.radius))
        with ctx.timer.stage("temporal filter"):
            if ctx.alpha_given:  # the frames' own coverage: as given
                est, fraction = part(est, alpha, ctx.rgb, ctx.cameras)
            else:  # an estimated coverage is voted on along the flow too
                est, fraction, alpha = part(est, alpha, ctx.rgb, ctx.cameras, filter_coverage=True)
        return with_alpha(est, alpha), FlowFilterRecord(fraction, asdict(part.config))


@dataclass
class RelitFilterRecord:
    """What :func:`filter_relit` did, for clip.json (``diffren.relit_temporal_filter``)."""

    fraction: float
    config: dict

    def to_json(self) -> dict:
        return {"neighbour_weighted_pixels": round(self.fraction, 4), "how": "runtime/stages/flow_filter.py filter_relit",
                "config": self.config}


def filter_relit(relit: np.ndarray, rgb: np.ndarray, alpha: np.ndarray | None, cameras, radius: int = RADIUS,
                 part: FlowFilter | None = None, in_place: bool = False,
                 exposure: float = 1.0) -> tuple[np.ndarray, RelitFilterRecord]:
    """Relit frames ``relit`` [F, H, W, 3] filtered along the input frames' ``rgb`` own flow, as the estimate
    they were rendered from was (the same correspondence and gates), each match also gated by the relit
    frames' own tone-mapped luminance difference (``guide_sigma``: a highlight of the new light that moves over a
    surface keeps its place) and only on covered pixels (``alpha``: the background is the env map, exact).
    The forward renderer's own flicker (a pan across one photograph: 10.6 % → 2.5 % frame to frame,
    results/photos/photos.md) goes with it. ``in_place``: ``relit`` (float32) is overwritten; ``exposure``: as
    for FlowFilter (the input frames' weights those the decomposition's filter had)."""
    part = (part if part is not None else FlowFilter()).with_radius(radius)
    out, fraction = part({"rgb": relit}, alpha, rgb, cameras, names=("rgb",), guide=relit, in_place=in_place,
                         exposure=exposure)
    return out["rgb"], RelitFilterRecord(fraction, asdict(part.config))


__all__ = ("TEMPORAL_MODES", "FILTERED", "RADIUS", "RelitFilterRecord", "filter_relit", "FlowFilterConfig", "FlowFilter", "FlowFilterRecord", "FlowFilterStage")
