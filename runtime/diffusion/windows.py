"""Frame geometry of the pipeline: spatial padding to the bundle's multiple, temporal windows.

Padding: the VAE and the UNets need H and W to be multiples of the bundle's
``pad_multiple``; frames are reflect-padded evenly before encoding and the decoded frames
are cropped back (:func:`pad_frames`, :func:`crop_frames`).

Long videos (DESIGN §5, "chunk long videos into overlapping windows"): the denoisers see
at most ``window`` frames at a time (manifest ``train_frames``, the clip length the UNets
were trained on). A clip of F > window frames is covered by windows of exactly ``window``
frames, consecutive windows sharing ``overlap`` frames (the last window is aligned to the
clip's end, so it may share more) (:func:`temporal_windows`); the windows' outputs are
blended frame by frame with linear ramps over the shared frames, weights summing to 1
(:func:`window_weights`; how the blend is used: :mod:`runtime.denoiser`).
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.errors import DiffrenError

# --------------------------------------------------------------------------- padding


def pad_amounts(size: int, multiple: int) -> tuple[int, int]:
    """(before, after) padding that brings ``size`` to the next multiple, split evenly."""
    total = (-size) % multiple
    return total // 2, total - total // 2


def pad_frames(x: np.ndarray, multiple: int) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Reflect-pad ``[N, H, W, C]`` so H and W are multiples of ``multiple``.

    Returns the padded array and (top, bottom, left, right). Reflection keeps image
    statistics at the border (no black frame for the VAE to encode); an axis of size 1
    is edge-padded.
    """
    N, H, W, C = x.shape
    (t, b), (l, r) = pad_amounts(H, multiple), pad_amounts(W, multiple)
    if t == b == l == r == 0:
        return x, (0, 0, 0, 0)
    for axis, (p0, p1) in ((1, (t, b)), (2, (l, r))):
        if p0 or p1:
            widths = [(0, 0)] * 4
            widths[axis] = (p0, p1)
            x = np.pad(x, widths, mode="reflect" if x.shape[axis] > 1 else "edge")
    return x, (t, b, l, r)


def crop_frames(x: np.ndarray, pads: tuple[int, int, int, int]) -> np.ndarray:
    t, b, l, r = pads
    H, W = x.shape[1], x.shape[2]
    return x[:, t:H - b, l:W - r]


def frame_pads(height: int, width: int, multiple: int) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) that :func:`pad_frames` applies to ``height × width`` frames."""
    return pad_amounts(height, multiple) + pad_amounts(width, multiple)


# --------------------------------------------------------------------------- temporal windows


def temporal_windows(frames: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """Frame ranges ``[(start, end), …]`` covering ``frames`` with windows of ``window`` frames.

    Consecutive windows share ``overlap`` frames (stride window − overlap); the last one is
    aligned to the end so every window is full (the UNets were trained on ``window``
    frames). A clip no longer than a window is one window.
    """
    window, overlap = int(window), int(overlap)
    if window < 1:
        raise DiffrenError(f"window must be ≥ 1 frame, got {window}")
    if not 0 <= overlap < window:
        raise DiffrenError(f"overlap must be in [0, window − 1] = [0, {window - 1}], got {overlap}")
    if frames <= window:
        return [(0, frames)]
    starts = list(range(0, frames - window + 1, window - overlap))
    if starts[-1] + window < frames:
        starts.append(frames - window)
    return [(s, s + window) for s in starts]


def window_weights(windows: list[tuple[int, int]]) -> list[np.ndarray]:
    """Per window, blend weights of its frames, summing to 1 over the windows holding a frame.

    Linear ramps over the frames shared with the previous / next window: frame j of an
    L-frame overlap gets (j+1)/(L+1) in the later window and (L−j)/(L+1) in the earlier
    (they sum to 1, and a window's edge frame — the one with the least temporal context —
    weighs least), 1 elsewhere; then normalised per frame (which matters only when an
    overlap ≥ window/2 puts a frame in three windows).
    """
    raw = []
    for i, (s, e) in enumerate(windows):
        w = np.ones(e - s)
        if i > 0 and (L := windows[i - 1][1] - s) > 0:
            w[:L] = np.minimum(w[:L], (np.arange(L) + 1.0) / (L + 1.0))
        if i + 1 < len(windows) and (L := e - windows[i + 1][0]) > 0:
            w[-L:] = np.minimum(w[-L:], (L - np.arange(L)) / (L + 1.0))
        raw.append(w)
    total = np.zeros(windows[-1][1])
    for (s, e), w in zip(windows, raw):
        total[s:e] += w
    return [w / total[s:e] for (s, e), w in zip(windows, raw)]


__all__ = ("pad_amounts", "pad_frames", "crop_frames", "frame_pads", "temporal_windows", "window_weights")
