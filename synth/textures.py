"""Texture tiles (pure numpy, pure functions of a Generator): scalar patterns in [0, 1] and
linear base-colour tiles built from them.

Procedural patterns are tileable (periodic on the unit square): checker, stripes, smooth
Fourier noise, Voronoi (cell ids, F1 distance and F2 − F1 cracks, Worley 1996), dots,
marble (noise-warped sines, Perlin 1985), wood rings and grid lines. Photographic patterns
are the grey-level textures that scikit-image ships (``skimage.data.brick``, ``grass``,
``gravel``; no download), cropped at random and shown with mirrored wrapping (no seams).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

TEX_SIZE = 128
PROCEDURAL: tuple[str, ...] = ("checker", "stripes", "noise", "voronoi", "cracks", "dots", "marble", "wood", "grid")
PHOTOS: tuple[str, ...] = ("brick", "grass", "gravel")
#: Base colours never exceed this (linear): principled (Disney) diffuse with base colour 1
#: reflects ~5 % more than it receives in a furnace; at 0.9 every material used reflects ≤ L.
MAX_BASE_COLOR = 0.9


def _uv(size: int):
    y, x = (np.mgrid[0:size, 0:size] + 0.5) / size
    return x, y


def _fourier_noise(rng: np.random.Generator, x, y, terms: int = 10, fmax: int = 5) -> np.ndarray:
    """Periodic smooth noise in [−1, 1]: random integer-frequency plane waves, 1/f weighted."""
    t = np.zeros_like(x)
    for _ in range(terms):
        fx, fy = rng.integers(-fmax, fmax + 1, size=2)
        t += np.sin(2 * np.pi * (fx * x + fy * y) + rng.random() * 2 * np.pi) / max(1.0, float(np.hypot(fx, fy)))
    return t / max(np.abs(t).max(), 1e-6)


def _voronoi(rng: np.random.Generator, x, y, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Periodic Voronoi of ``n`` random sites: (cell id, F1, F2) per texel (Worley 1996)."""
    sites = rng.random((n, 2))
    dx = np.abs(x[..., None] - sites[:, 0])
    dy = np.abs(y[..., None] - sites[:, 1])
    dx, dy = np.minimum(dx, 1 - dx), np.minimum(dy, 1 - dy)  # torus distance: tileable
    d = np.hypot(dx, dy)
    order = np.argsort(d, axis=-1)
    f = np.take_along_axis(d, order[..., :2], -1)
    return order[..., 0], f[..., 0], f[..., 1]


def pattern(rng: np.random.Generator, kind: str, size: int = TEX_SIZE) -> np.ndarray:
    """A tileable scalar pattern ``[size, size]`` in [0, 1]."""
    x, y = _uv(size)
    if kind == "checker":
        n = int(rng.choice([2, 4, 8]))
        t = (np.floor(x * n) + np.floor(y * n)) % 2
    elif kind == "stripes":
        n = int(rng.integers(2, 9))
        fx, fy = (1, 0) if rng.random() < 0.5 else (1, 1)
        t = 0.5 + 0.5 * np.sin(2 * np.pi * n * (fx * x + fy * y))
        if rng.random() < 0.6:
            t = (t > rng.uniform(0.3, 0.7)).astype(float)
    elif kind == "noise":
        t = 0.5 + 0.5 * _fourier_noise(rng, x, y) * rng.uniform(1.0, 2.0)
    elif kind in ("voronoi", "cracks"):
        n = int(rng.integers(6, 40))
        cell, f1, f2 = _voronoi(rng, x, y, n)
        if kind == "voronoi":
            t = rng.random(n)[cell] if rng.random() < 0.6 else f1 * np.sqrt(n) / 0.8
        else:
            t = 1.0 - np.clip((f2 - f1) * np.sqrt(n) / rng.uniform(0.05, 0.3), 0.0, 1.0)
    elif kind == "dots":
        n = int(rng.choice([3, 4, 6, 8]))
        fx, fy = (x * n) % 1.0 - 0.5, (y * n) % 1.0 - 0.5
        t = (np.hypot(fx, fy) < rng.uniform(0.15, 0.4)).astype(float)
    elif kind == "marble":
        n = int(rng.integers(1, 5))
        t = 0.5 + 0.5 * np.sin(2 * np.pi * (n * x + rng.uniform(1.0, 3.0) * _fourier_noise(rng, x, y)))
    elif kind == "wood":
        cx, cy = rng.random(2)
        dx, dy = np.minimum(np.abs(x - cx), 1 - np.abs(x - cx)), np.minimum(np.abs(y - cy), 1 - np.abs(y - cy))
        r = np.hypot(dx, dy * rng.uniform(0.2, 1.0)) * rng.uniform(6, 16) + 0.4 * _fourier_noise(rng, x, y)
        t = (r % 1.0) ** rng.uniform(0.5, 3.0)
    elif kind == "grid":
        n = int(rng.choice([2, 4, 8]))
        w = rng.uniform(0.04, 0.15)
        t = (((x * n) % 1.0 < w) | ((y * n) % 1.0 < w)).astype(float)
    elif kind in PHOTOS:
        t = photo_pattern(rng, kind, size)
    else:
        raise ValueError(f"unknown texture pattern '{kind}'")
    return np.clip(t, 0.0, 1.0).astype(np.float32)


@lru_cache(maxsize=None)
def _photo(name: str) -> np.ndarray:
    import skimage.data

    img = np.asarray(getattr(skimage.data, name)(), dtype=np.float64) / 255.0
    if img.ndim == 3:
        img = img[..., :3].mean(-1)
    return np.where(img <= 0.04045, img / 12.92, ((img + 0.055) / 1.055) ** 2.4)  # sRGB → linear


def photo_pattern(rng: np.random.Generator, name: str, size: int = TEX_SIZE) -> np.ndarray:
    """A random crop of a photographic grey texture, contrast-normalised to [0, 1]."""
    import cv2

    img = _photo(name)
    H, W = img.shape
    c = int(rng.integers(min(H, W) // 4, min(H, W) + 1))
    j, i = int(rng.integers(0, H - c + 1)), int(rng.integers(0, W - c + 1))
    crop = cv2.resize(img[j:j + c, i:i + c].astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    lo, hi = np.percentile(crop, [1, 99])
    return np.clip((crop - lo) / max(hi - lo, 1e-6), 0.0, 1.0).astype(np.float32)


def color_tile(rng: np.random.Generator, kind: str, c1: np.ndarray, c2: np.ndarray, size: int = TEX_SIZE) -> np.ndarray:
    """Linear base-colour tile ``[size, size, 3]``: the pattern blends c1 (t = 1) and c2."""
    t = pattern(rng, kind, size)[..., None]
    return np.clip(c1 * t + c2 * (1.0 - t), 0.0, MAX_BASE_COLOR).astype(np.float32)
