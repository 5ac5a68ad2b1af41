"""Test-time ensembles of the inverse renderer: the same frames seen another way, the estimates averaged.

``mirror``: the clip is also decomposed mirrored left-right, and that estimate mirrored back and
averaged with the direct one (twice the networks' cost). A mirrored clip is a clip the same renderer
could have made (a mirrored scene under a mirrored env map), so both estimates answer the same
question; their errors are partly independent, and the mean of two estimates has a lower expected
squared error than their average one (Jensen). Measured in results/HISTORY.md "Session 11".

The mirror convention lives here, once: every buffer is mirrored along its width, and the normal,
in OpenGL camera space (x right, DESIGN §3.2), has its x negated. Training's augmentation
(train/e2e_inverse.py ``mirror_target``) imports it.
"""
from __future__ import annotations

import numpy as np

#: decompose(..., ensemble=…): "none" (one pass) or "mirror" (two passes, averaged).
ENSEMBLES = ("none", "mirror")
#: The camera-space axis a left-right mirror negates (OpenGL: x right).
MIRROR_NORMAL_AXIS = 0


def mirror_frames(x: np.ndarray) -> np.ndarray:
    """Frames ``[F, H, W, C]`` mirrored left-right (a contiguous copy)."""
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


__all__ = ("ENSEMBLES", "MIRROR_NORMAL_AXIS", "mirror_frames", "mirror_normals", "mirror_buffer",
           "mean_estimates", "mean_coverage")
