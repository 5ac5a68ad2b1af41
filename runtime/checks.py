"""Checks shared by the pipeline's parts: input arrays in the clip convention, finite model outputs."""
from __future__ import annotations

import numpy as np

from diffren.runtime.errors import DiffrenError


def check_frames(name: str, a: np.ndarray, channels: int | None = None) -> np.ndarray:
    """``a`` as float32 frames ``[F, H, W, C]`` (``C = channels`` if given), non-empty and
    finite, else a :class:`DiffrenError` naming ``name``."""
    a = np.asarray(a)
    if a.ndim != 4 or (channels is not None and a.shape[-1] != channels):
        want = f"[F, H, W, {channels}]" if channels else "[F, H, W, C]"
        raise DiffrenError(f"{name}: expected an array {want}, got shape {a.shape}")
    if a.shape[0] < 1 or a.shape[1] < 1 or a.shape[2] < 1:
        raise DiffrenError(f"{name}: empty array of shape {a.shape}")
    a = a.astype(np.float32, copy=False)
    if not np.all(np.isfinite(a)):
        raise DiffrenError(f"{name}: holds NaN/Inf values")
    return a


def finite(stage: str, a: np.ndarray) -> np.ndarray:
    """``a`` itself, or a :class:`DiffrenError` if the model produced NaN/Inf in ``stage``."""
    if not np.all(np.isfinite(a)):
        raise DiffrenError(f"{stage}: the model produced NaN/Inf values (bundle or input out of range)")
    return a


__all__ = ("check_frames", "finite")
