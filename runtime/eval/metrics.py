"""Evaluation metrics (DESIGN §6), numpy only.

Conventions:
* HDR frames are compared after :func:`runtime.encodings.tonemap` (sRGB of Reinhard
  x/(1+x)), i.e. on display values in [0, 1]; G-buffers in their clip convention.
* "covered" metrics use a boolean mask ``[..., H, W]`` (ground-truth coverage A > 0.5),
  after dividing premultiplied buffers by A where the caller says so.
* PSNR with peak 1; SSIM is Wang et al. 2004 (Gaussian σ = 1.5, 11×11 window, K1 = 0.01,
  K2 = 0.03, data range 1), averaged over channels — tested against scikit-image.
* si-PSNR (albedo): the prediction scaled per channel by the least-squares factor that
  best matches the target over covered pixels (the paper's scale-invariant PSNR).
* Temporal flicker: mean absolute frame-to-frame change of the prediction minus that of
  the target (lower is better; 0 = as stable as ground truth), on display values.

LPIPS needs pretrained network weights that cannot be fetched here; none ship.
"""
from __future__ import annotations

import numpy as np


def _mask(shape, mask):
    if mask is None:
        return np.ones(shape[:-1], bool)
    return np.broadcast_to(np.asarray(mask, bool), shape[:-1])


def mse(pred: np.ndarray, target: np.ndarray, mask=None) -> float:
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    m = _mask(pred.shape, mask)
    if not m.any():
        return float("nan")
    return float(np.mean((pred[m] - target[m]) ** 2))


def psnr(pred: np.ndarray, target: np.ndarray, mask=None, peak: float = 1.0) -> float:
    """PSNR in dB of ``[..., C]`` arrays (over masked pixels); capped at 100 dB for equality."""
    e = mse(pred, target, mask)
    if np.isnan(e):
        return float("nan")
    return float(min(100.0, 10.0 * np.log10(peak * peak / max(e, 1e-20))))


def si_psnr(pred: np.ndarray, target: np.ndarray, mask=None) -> float:
    """Scale-invariant PSNR: per-channel least-squares scale of ``pred`` onto ``target``."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    m = _mask(pred.shape, mask)
    p, t = pred[m], target[m]  # [M, C]
    s = (p * t).sum(0) / np.maximum((p * p).sum(0), 1e-12)
    return psnr(np.clip(p * s, 0.0, 1.0), t)


def rmse(pred: np.ndarray, target: np.ndarray, mask=None) -> float:
    return float(np.sqrt(mse(pred, target, mask)))


def angular_error_deg(pred: np.ndarray, target: np.ndarray, mask=None) -> float:
    """Mean angle in degrees between normal maps ``[..., 3]`` over masked pixels."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    m = _mask(pred.shape, mask)
    p, t = pred[m], target[m]
    p = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-12)
    t = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    return float(np.degrees(np.arccos(np.clip((p * t).sum(-1), -1.0, 1.0))).mean())


def _gaussian_filter(img: np.ndarray, sigma: float = 1.5, size: int = 11) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(img, (size, size), sigma, borderType=cv2.BORDER_REFLECT)


def ssim(pred: np.ndarray, target: np.ndarray, data_range: float = 1.0) -> float:
    """Mean SSIM (Wang et al. 2004) of one image ``[H, W, C]`` or a stack ``[F, H, W, C]``."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.ndim == 4:
        return float(np.mean([ssim(p, t, data_range) for p, t in zip(pred, target)]))
    C1, C2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    vals = []
    for c in range(pred.shape[-1]):
        x, y = pred[..., c], target[..., c]
        mx, my = _gaussian_filter(x), _gaussian_filter(y)
        sxx = _gaussian_filter(x * x) - mx * mx
        syy = _gaussian_filter(y * y) - my * my
        sxy = _gaussian_filter(x * y) - mx * my
        s = ((2 * mx * my + C1) * (2 * sxy + C2)) / ((mx * mx + my * my + C1) * (sxx + syy + C2))
        pad = 5  # drop the border where the window leaves the image (as scikit-image does)
        vals.append(s[pad:-pad, pad:-pad].mean() if min(x.shape) > 2 * pad else s.mean())
    return float(np.mean(vals))


def temporal_flicker(pred: np.ndarray, target: np.ndarray) -> float:
    """Mean |frame-to-frame change| of ``pred`` minus that of ``target`` (``[F, H, W, C]``)."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.shape[0] < 2:
        return 0.0
    dp = np.abs(np.diff(pred, axis=0)).mean()
    dt = np.abs(np.diff(target, axis=0)).mean()
    return float(dp - dt)
