"""Edge-aware refinement of the decomposed buffers on the full-resolution frames (issue 12: sharp outlines).

The det. model's buffers come from 8×-downsampled latents: the guided G-buffer decoder restores
texture, but object outlines stay blurred over a few pixels, and that band carries most of the
error. Measured on the stage-9 model (2026-12-20, experiments/normal_error_regions.py): on 16 held-out clips, pixels within
4 px of a true silhouette or crease are 31 % of the surface and carry 60 % of the normals' summed
angular error (22° mean there, 4° further away). The frames have those edges sharp.

The refinement is a **confidence-weighted joint bilateral filter** (normalised convolution, Knutsson
& Westin 1993; the joint bilateral filter, Petschnigg et al. / Kopf et al. 2004): each pixel p of
buffer x becomes

    x'(p) = Σ_q w_s(p − q) · w_r(I(p) − I(q)) · c(q) · x(q)  /  Σ_q w_s · w_r · c(q)

with I the frame's display encoding (the guide: pixels of one surface look alike), w_s a Gaussian of
the offset (σ_space), w_r a Gaussian of the guide difference (σ_range), and c the estimate's own
confidence: low where the estimate changes fast (exp(−(|∇x| / conf_scale)²)), i.e. in the blurred
transitions, so that those pixels take the values of the confident pixels on their side of the
frame's edge, times the coverage (pixels with no surface give nothing). The filter is applied
separably (a horizontal pass, then a vertical pass on its sums: the usual separable approximation of
the bilateral kernel, Pham & van Vliet 2005), reading every ``step``-th offset of the window, so its
cost is 2·(2r/step + 1) offsets, not (2r+1)².

It runs on the exposure-normalised frames (the networks' input), so the result keeps decompose's
exposure invariance. Normals are renormalised after filtering. Depth is not refined (its discontinuities
are where the estimate must not be averaged across, and measured it got worse).

The parameters were chosen on the tuning split (seed 700000) and confirmed on the held-out split
(results/ensemble_refine.md); the guide's pre-blur by looking at the sample clip's normals (it changes the
metrics by < 0.05°).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from diffren.runtime.encodings import tonemap
from diffren.runtime.errors import DiffrenError
from diffren.runtime.stages.base import split_alpha, with_alpha

#: decompose(..., refine=…): "edges" (this module) or "none".
REFINES = ("edges", "none")
#: The buffers refined (depth is not: module docstring).
REFINE_BUFFERS = ("albedo", "normal", "roughness", "metallic")
#: Frames filtered together (the window's temporaries are ~0.2 MB a frame and channel at 128²).
CHUNK = 2


@dataclass(frozen=True)
class EdgeRefine:
    radius: int = 12  # pixels each side, per axis
    step: int = 2  # every step-th offset of the window is read (2: half the cost, measured 0.02–0.05° of normals)
    sigma_space: float = 8.0  # pixels
    sigma_range: float = 0.03  # guide (display encoding in [0, 1]) difference
    conf_scale: float = 0.1  # gradient of the estimate (per pixel) at which confidence is 1/e
    guide_sigma: float = 0.7  # pixels: the guide's pre-blur (0: none), against speckle from the frames' noise

    def __post_init__(self):
        if (int(self.radius) < 1 or not 1 <= int(self.step) <= int(self.radius) or self.sigma_space <= 0
                or self.sigma_range <= 0 or self.conf_scale <= 0 or self.guide_sigma < 0):
            raise DiffrenError(f"edge refinement: radius ≥ 1, 1 ≤ step ≤ radius and positive sigmas required, "
                               f"got {self}")

    def guide(self, rgb: np.ndarray) -> np.ndarray:
        """The guide of HDR frames ``[F, H, W, 3]`` (exposure-normalised): their display encoding, blurred
        by a Gaussian of ``guide_sigma`` px (less than a pixel: the frames' noise would otherwise pick
        each pixel's neighbours at random, a speckle the metrics hardly see and the pictures do)."""
        g = np.clip(tonemap(np.asarray(rgb, np.float32)), 0.0, 1.0).astype(np.float32)
        if self.guide_sigma > 0:
            import cv2

            g = np.stack([cv2.GaussianBlur(f, (0, 0), float(self.guide_sigma), borderType=cv2.BORDER_REPLICATE)
                          for f in g]).astype(np.float32)
        return g

    def confidence(self, x: np.ndarray, coverage: np.ndarray | None = None) -> np.ndarray:
        """``[F, H, W]``: exp(−(|∇x| / conf_scale)²) (central differences over the channels) plus a floor
        of 1e-3, so that every pixel has some weight, times the coverage where given (a pixel with no
        surface gives nothing)."""
        x = np.asarray(x, np.float32)
        g2 = np.zeros(x.shape[:3], np.float32)
        g2[:, 1:-1] += (((x[:, 2:] - x[:, :-2]) * 0.5) ** 2).sum(-1)
        g2[:, :, 1:-1] += (((x[:, :, 2:] - x[:, :, :-2]) * 0.5) ** 2).sum(-1)
        c = np.exp(-g2 / np.float32(self.conf_scale ** 2)) + np.float32(1e-3)
        if coverage is not None:
            c = c * (np.asarray(coverage, np.float32)[..., 0] > 0.5)
        return c

    def _pass(self, stack: np.ndarray, guide: np.ndarray, axis: int) -> np.ndarray:
        """One axis of the separable filter: ``stack [F, H, W, C]`` of weighted sums → the same."""
        r, k = int(self.radius), int(self.step)
        pad = [(0, 0)] * 4
        pad[axis] = (r, r)
        gv = sliding_window_view(np.pad(guide, pad, mode="edge"), 2 * r + 1, axis=axis)[..., ::k]  # [F, H, W, 3, K]
        sv = sliding_window_view(np.pad(stack, pad, mode="edge"), 2 * r + 1, axis=axis)[..., ::k]  # [F, H, W, C, K]
        d = gv - guide[..., None]
        o = np.arange(-r, r + 1, k, dtype=np.float32)
        logw = (np.einsum("fhwck,fhwck->fhwk", d, d) * np.float32(-0.5 / self.sigma_range ** 2)
                - o * o * np.float32(0.5 / self.sigma_space ** 2))
        return np.einsum("fhwk,fhwck->fhwc", np.exp(logw), sv)

    def __call__(self, buffers: dict[str, np.ndarray], rgb: np.ndarray,
                 coverage: np.ndarray | None = None, threads: int = 1) -> dict[str, np.ndarray]:
        """``buffers`` (the clip convention, before coverage) with :data:`REFINE_BUFFERS` among them
        refined on frames ``rgb`` ``[F, H, W, 3]``; the others returned as they are. Frames are
        filtered :data:`CHUNK` at a time (every step is within a frame), so the working set does not
        grow with the clip; ``threads``: chunks filtered in parallel (numpy releases the GIL)."""
        names = [b for b in REFINE_BUFFERS if b in buffers]
        if not names:
            return dict(buffers)
        rgb = np.asarray(rgb, np.float32)
        F = rgb.shape[0]
        xs = {b: np.asarray(buffers[b], np.float32) for b in names}
        for b, x in xs.items():
            if x.shape[:3] != rgb.shape[:3]:
                raise DiffrenError(f"edge refinement: {b} {x.shape} does not match the frames {rgb.shape}")
        res = dict(buffers)
        out = {b: np.empty_like(x) for b, x in xs.items()}
        res.update(out)

        def chunk(f0: int) -> None:
            sl = slice(f0, min(f0 + CHUNK, F))
            guide = self.guide(rgb[sl])
            cov = None if coverage is None else coverage[sl]
            parts = []
            for b in names:
                c = self.confidence(xs[b][sl], cov)[..., None]
                parts += [xs[b][sl] * c, c]
            s = self._pass(self._pass(np.concatenate(parts, -1), guide, 2), guide, 1)
            i = 0
            for b in names:
                n = xs[b].shape[-1]
                y = s[..., i:i + n] / np.maximum(s[..., i + n:i + n + 1], np.float32(1e-12))
                i += n + 1
                if b == "normal":
                    y = y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), np.float32(1e-6))
                out[b][sl] = y

        starts = range(0, F, CHUNK)
        workers = max(1, min(int(threads), len(starts)))
        if workers > 1:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(workers) as ex:
                list(ex.map(chunk, starts))
        else:
            for f0 in starts:
                chunk(f0)
        return res


class EdgeRefineStage:
    """The edge refinement as a post-stage, ``stage(buffers, ctx) -> (buffers, None)`` (runtime/stages/base.py):
    with ``ctx.options.refine == "edges"``, :class:`EdgeRefine` (``part``) on the frames ``ctx.rgb`` and
    the coverage; its option is its record."""

    key = "refine"

    def __init__(self, part: EdgeRefine | None = None):
        self.part = part if part is not None else EdgeRefine()

    def __call__(self, buffers: dict, ctx) -> tuple[dict, None]:
        est, alpha = split_alpha(buffers)
        if ctx.options.refine != "edges" or not est:
            return buffers, None
        with ctx.timer.stage("edge refinement"):
            est = self.part(est, ctx.rgb, alpha, threads=ctx.threads)
        return with_alpha(est, alpha), None


__all__ = ("REFINES", "REFINE_BUFFERS", "EdgeRefine", "EdgeRefineStage")
