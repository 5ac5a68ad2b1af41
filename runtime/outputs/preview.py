"""PNG contact sheets of clips: rows = buffers (or relit versions), columns = frames.

Display transforms: radiance → :func:`runtime.encodings.tonemap` (sRGB of Reinhard);
albedo → sRGB; normal → n·0.5 + 0.5 (background stays black); depth → normalised
over the covered pixels, near bright, background black; roughness / metallic / coverage
→ grey. Rows are labelled with ``cv2.putText``; PNGs are written through a temporary
file and a rename.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from diffren.runtime.encodings import srgb_encode, tonemap
from diffren.runtime.io.formats import atomic_write_bytes

_LABEL_W = 110  # pixels of the label column
_HEADER_H = 18  # pixels of the frame-number row


def to_display(name: str, frames: np.ndarray) -> np.ndarray:
    """A buffer ``[F, H, W, C]`` (clip convention; ``rgb`` = HDR radiance) → display RGB in [0, 1]."""
    a = np.asarray(frames, np.float32)
    if name == "rgb":
        out = tonemap(a)
    elif name == "albedo":
        out = srgb_encode(np.clip(a, 0.0, 1.0))
    elif name == "normal":
        covered = np.linalg.norm(a, axis=-1, keepdims=True) > 1e-6
        out = np.where(covered, np.clip(a, -1.0, 1.0) * 0.5 + 0.5, 0.0)
    elif name == "depth":
        z = a[..., :1]
        cov = z > 0
        if np.any(cov):
            near, far = float(z[cov].min()), float(z[cov].max())
            t = np.where(cov, 1.0 - (z - near) / max(far - near, 1e-6) * 0.8, 0.0)  # near = 1, far = 0.2
        else:
            t = np.zeros_like(z)
        out = np.repeat(t, 3, axis=-1)
    else:  # roughness, metallic, alpha and any scalar buffer
        out = np.repeat(np.clip(a[..., :1], 0.0, 1.0), 3, axis=-1) if a.shape[-1] == 1 else np.clip(a, 0.0, 1.0)
    return np.clip(np.nan_to_num(out), 0.0, 1.0).astype(np.float32)


def contact_sheet(rows: Sequence[tuple[str, str, np.ndarray]], max_frames: int = 8, tile: int | None = None) -> np.ndarray:
    """Rows of (label, kind, frames ``[F, H, W, C]``) → one RGB uint8 image.

    ``kind`` picks the display transform (a buffer name, or ``rgb`` for radiance).
    ``max_frames``: at most this many columns, evenly spaced over the clip.
    ``tile``: resize every frame to this height (keeps aspect); default: the first row's,
    at least 96 px (small frames are enlarged, nearest-neighbour) and at most 256.
    """
    import cv2

    if not rows:
        raise ValueError("contact_sheet needs at least one row")
    F = min(np.asarray(r[2]).shape[0] for r in rows)
    cols = np.unique(np.linspace(0, F - 1, min(F, max_frames)).round().astype(int))
    H0, W0 = np.asarray(rows[0][2]).shape[1:3]
    th = int(tile or min(max(H0, 96), 256))
    tw = max(1, int(round(W0 * th / H0)))
    sheet = np.full((_HEADER_H + len(rows) * (th + 2), _LABEL_W + len(cols) * (tw + 2), 3), 24, np.uint8)
    for j, f in enumerate(cols):
        cv2.putText(sheet, f"frame {f}" if tw >= 60 else str(f), (_LABEL_W + j * (tw + 2) + 2, _HEADER_H - 5),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (220, 220, 220), 1, cv2.LINE_AA)
    for i, (label, kind, frames) in enumerate(rows):
        disp = to_display(kind, np.asarray(frames)[cols])
        y = _HEADER_H + i * (th + 2)
        for j in range(len(cols)):
            img = (disp[j] * 255.0 + 0.5).astype(np.uint8)
            if img.shape[:2] != (th, tw):
                img = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA if img.shape[0] > th else cv2.INTER_NEAREST)
            x = _LABEL_W + j * (tw + 2)
            sheet[y:y + th, x:x + tw] = img
        for k, part in enumerate(_wrap(label, 14)[:3]):
            cv2.putText(sheet, part, (4, y + 14 + 13 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (240, 240, 240), 1, cv2.LINE_AA)
    return sheet


def _wrap(text: str, width: int) -> list[str]:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if cur and len(cur) + 1 + len(w) > width:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    return lines + ([cur] if cur else [])


def encode_png(rgb_u8: np.ndarray) -> bytes:
    """RGB uint8 image → PNG bytes (OpenCV writes BGR, so channels are swapped here)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb_u8[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_png(path: str | os.PathLike, rgb_u8: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG through a temporary name and a rename."""
    atomic_write_bytes(path, encode_png(rgb_u8))


def buffer_rows(buffers: dict[str, np.ndarray], prefix: str = "") -> list[tuple[str, str, np.ndarray]]:
    """Contact-sheet rows for the buffers of a clip, in the clip's canonical order."""
    from diffren.runtime.io.formats import BUFFER_CHANNELS

    order = [b for b in BUFFER_CHANNELS if b != "alpha"] + ["alpha"]
    return [(f"{prefix}{b}", b, buffers[b]) for b in order if b in buffers]
