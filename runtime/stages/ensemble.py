"""Test-time ensembles of the inverse renderer: the same frames seen another way, the estimates averaged.

``mirror``: the clip is also decomposed mirrored left-right, and that estimate mirrored back and
averaged with the direct one (twice the networks' cost). A mirrored clip is a clip the same renderer
could have made (a mirrored scene under a mirrored env map), so both estimates answer the same
question; their errors are partly independent, and the mean of two estimates has a lower expected
squared error than their average one (Jensen). Measured in results/ensemble_refine.md.

The mirror convention lives here, once: every buffer is mirrored along its width, and the normal,
in OpenGL camera space (x right, DESIGN §3.2), has its x negated. Training's augmentation
(train/e2e_inverse.py ``mirror_target``) imports it.
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.stages.base import split_alpha, with_alpha

#: decompose(..., ensemble=…): "auto" (the default: "mirror" for the one-pass full-resolution network, "none"
#: for the latent model, whose sampled pass it would double; :func:`resolve_ensemble`), "none" (one pass) or
#: "mirror" (two passes, averaged).
ENSEMBLES = ("auto", "none", "mirror")
#: The camera-space axis a left-right mirror negates (OpenGL: x right).
MIRROR_NORMAL_AXIS = 0


def resolve_ensemble(mode: str, estimator: str) -> str:
    """What ``ensemble=mode`` runs with the (resolved) ``estimator``: "auto" is "mirror" for "pixel" (chosen on
    the two tuning splits with the step-44000 network, object normals −0.4° / −0.2°, albedo si-PSNR +0.32 /
    +0.04 dB, relighting +0.08 dB on v3; 17 % more decompose time on the sample clip, one thread:
    docs/results.md, "The mirror ensemble") and "none" for the latent model."""
    if mode != "auto":
        return mode
    return "mirror" if estimator == "pixel" else "none"


def mirror_frames(x: np.ndarray) -> np.ndarray:
    """Frames ``[F, H, W, C]`` (or per-pixel maps ``[F, H, W]``) mirrored left-right (a contiguous copy)."""
    return np.ascontiguousarray(np.asarray(x)[:, :, ::-1])


def mirror_normals(n: np.ndarray) -> np.ndarray:
    """Camera-space normals ``[..., H, W, 3]`` of the mirrored image: mirrored along the width, x negated."""
    out = np.array(np.asarray(n)[..., ::-1, :], np.float32)
    out[..., MIRROR_NORMAL_AXIS] *= -1.0
    return out


def mirror_buffer(name: str, x: np.ndarray) -> np.ndarray:
    """Buffer ``name`` ``[F, H, W, C]`` of the mirrored image (its own inverse)."""
    return mirror_normals(x) if name == "normal" else mirror_frames(x)


def mean_estimates(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The mean of two estimates of the same buffers (the clip convention, before coverage): the
    normal's mean direction (unit; where the two cancel exactly, the first's); the others the mean."""
    out = {}
    for k, v in a.items():
        m = (np.asarray(v, np.float32) + np.asarray(b[k], np.float32)) / 2
        if k == "normal":
            length = np.linalg.norm(m, axis=-1, keepdims=True)
            m = np.where(length > 1e-6, m / np.maximum(length, 1e-6), v)
        out[k] = m.astype(np.float32)
    return out


def mean_coverage(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two estimated coverages ``[F, H, W, 1]`` (binary) → one: covered where either estimate says so
    (mean ≥ ½), so no surface one pass found is dropped."""
    return ((np.asarray(a, np.float32) + np.asarray(b, np.float32)) / 2 >= 0.5).astype(np.float32)


class MirrorEnsemble:
    """The mirror ensemble as a post-stage, ``stage(buffers, ctx) -> (buffers, None)`` (runtime/stages/base.py):
    with ``ctx.options.ensemble == "mirror"``, the networks' pass (``ctx.estimate``) runs again on the
    mirrored frames, and its estimate, mirrored back, is averaged with ``buffers`` (an estimated coverage
    too; a given one is the mirrored pass's input). The pixel network's geometry hint (a depth map and its
    confidence) is mirrored with the frames: the mirrored scene's depth is the mirrored depth. Its option is
    its record."""

    key = "ensemble"

    def __call__(self, buffers: dict, ctx) -> tuple[dict, None]:
        est, alpha = split_alpha(buffers)
        if ctx.options.ensemble != "mirror" or not est:
            return buffers, None
        hint = None if ctx.hint is None else tuple(mirror_frames(c) for c in ctx.hint)
        out_m, alpha_m = ctx.estimate(mirror_frames(ctx.rgb), mirror_frames(alpha) if ctx.alpha_given else None, hint)
        with ctx.timer.stage("mirror ensemble"):
            est = mean_estimates(est, {b: mirror_buffer(b, v) for b, v in out_m.items()})
            if alpha is not None and not ctx.alpha_given:
                alpha = mean_coverage(alpha, mirror_frames(alpha_m))
        return with_alpha(est, alpha), None


__all__ = ("ENSEMBLES", "MIRROR_NORMAL_AXIS", "mirror_frames", "mirror_normals", "mirror_buffer",
           "mean_estimates", "mean_coverage", "MirrorEnsemble")
