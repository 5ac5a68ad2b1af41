"""Edge-aware refinement of the decomposed buffers on the full-resolution frames (issue 12: sharp outlines).

The det. model's buffers come from 8×-downsampled latents: the guided G-buffer decoder restores
texture, but object outlines stay blurred over a few pixels, and that band carries most of the
error. Measured on the stage-9 model (README "Session 12"): on 16 held-out clips, pixels within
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
(README "Session 12"); the guide's pre-blur by looking at the sample clip's normals (it changes the
metrics by < 0.05°).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .encodings import tonemap
from .errors import DiffrenError

#: decompose(..., refine=…): "edges" (this module) or "none".
REFINES = ("edges", "none")
#: The buffers refined (depth is not: module docstring).
REFINE_BUFFERS = ("albedo", "normal", "roughness", "metallic")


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
        refined on frames ``rgb`` ``[F, H, W, 3]``; the others returned as they are. ``threads``:
        frames filtered in parallel (numpy releases the GIL in its loops)."""
        names = [b for b in REFINE_BUFFERS if b in buffers]
        if not names:
            return dict(buffers)
        guide = self.guide(rgb)
        parts, sizes = [], []
        for b in names:
            x = np.asarray(buffers[b], np.float32)
            if x.shape[:3] != guide.shape[:3]:
                raise DiffrenError(f"edge refinement: {b} {x.shape} does not match the frames {guide.shape}")
            c = self.confidence(x, coverage)[..., None]
            parts += [x * c, c]
            sizes.append(x.shape[-1])
        stack = np.concatenate(parts, -1)
        out = np.empty_like(stack)

        def frames(f: int, n: int) -> None:  # a few frames at a time: the window's temporaries stay small
            for g in range(f, min(f + n, F), 2):
                sl = slice(g, min(g + 2, f + n, F))
                out[sl] = self._pass(self._pass(stack[sl], guide[sl], 2), guide[sl], 1)

        F = stack.shape[0]
        workers = max(1, min(int(threads), F))
        if workers > 1:
            from concurrent.futures import ThreadPoolExecutor

            n = -(-F // workers)
            with ThreadPoolExecutor(workers) as ex:
                list(ex.map(lambda f: frames(f, n), range(0, F, n)))
        else:
            frames(0, F)
        res, i = dict(buffers), 0
        for b, n in zip(names, sizes):
            y = out[..., i:i + n] / np.maximum(out[..., i + n:i + n + 1], np.float32(1e-12))
            i += n + 1
            if b == "normal":
                y = y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), np.float32(1e-6))
            res[b] = y.astype(np.float32)
        return res


__all__ = ("REFINES", "REFINE_BUFFERS", "EdgeRefine")
