"""Previews people can watch (``--preview mp4|png|none``, issue 13 part 4).

``png``: the contact sheet ``preview.png`` (runtime/preview.py), the default. ``mp4``: the
contact sheet, plus one tone-mapped mp4 per contact-sheet row (``preview_rgb.mp4`` for the
input, ``preview_albedo.mp4``, ``preview_normal.mp4``, …, ``preview_relit.mp4``) and
``preview_side_by_side.mp4`` (every row side by side, labelled), at the clip's fps, with
``previews.json`` naming the codec and files, and per mp4 a PNG of its first frame
(``<name>.poster.png``, the gallery's poster image, runtime/gallery.py). The display transforms are those of the
contact sheet (:func:`runtime.preview.to_display`). ``none``: no preview files.

Videos are written with OpenCV's ``cv2.VideoWriter``: H.264 (``avc1``) first, checked by
reading the file back with ``cv2.VideoCapture``; where this OpenCV build cannot write
H.264, MPEG-4 part 2 (``mp4v``, which ffmpeg / ffprobe read; browsers may not play it).
Odd frame sizes are padded by one black pixel (mp4 needs even width and height).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

PREVIEW_MODES = ("mp4", "png", "none")
#: fourccs tried in order: H.264, then MPEG-4 part 2
CODECS = (("avc1", "h264"), ("mp4v", "mpeg4"))
SIDE_BY_SIDE = "preview_side_by_side.mp4"
SIDE_BY_SIDE_POSTER = "preview_side_by_side.poster.png"
_LABEL_H = 16


def _muted():
    """Silence fds 1 and 2 while FFmpeg probes encoders (a missing H.264 encoder prints errors)."""
    from .formats import c_output_muted

    return c_output_muted()


def slug(label: str) -> str:
    s = "".join(c if c.isalnum() else "_" for c in label.lower())
    while "__" in s:
        s = s.replace("__", "_")
    return s.strip("_") or "buffer"


def _even(frames: np.ndarray) -> np.ndarray:
    """``[F, H, W, 3]`` uint8 → padded (bottom / right, black) to even H and W."""
    F, H, W, _ = frames.shape
    ph, pw = H % 2, W % 2
    if ph or pw:
        frames = np.pad(frames, ((0, 0), (0, ph), (0, pw), (0, 0)))
    return frames


def display_u8(kind: str, frames: np.ndarray) -> np.ndarray:
    """A buffer ``[F, H, W, C]`` → display RGB uint8 ``[F, H, W, 3]`` (the contact sheet's transforms)."""
    from .preview import to_display

    return (to_display(kind, frames) * 255.0 + 0.5).astype(np.uint8)


def side_by_side(rows: Sequence[tuple[str, np.ndarray]]) -> np.ndarray:
    """(label, display uint8 ``[F, H, W, 3]``) rows → one ``[F, H', ΣW, 3]`` video, tiles at the first
    row's height with a label strip above each."""
    import cv2

    F = min(r[1].shape[0] for r in rows)
    th = rows[0][1].shape[1]
    tiles = []
    for label, v in rows:
        h, w = v.shape[1:3]
        tw = max(1, int(round(w * th / h)))
        if (h, w) != (th, tw):
            v = np.stack([cv2.resize(f, (tw, th), interpolation=cv2.INTER_AREA if h > th else cv2.INTER_NEAREST)
                          for f in v[:F]])
        strip = np.full((_LABEL_H, tw, 3), 24, np.uint8)
        if tw >= 24:
            cv2.putText(strip, label[: max(1, tw // 7)], (2, _LABEL_H - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (235, 235, 235), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([np.broadcast_to(strip, (F, *strip.shape)), v[:F]], axis=1))
        tiles.append(np.full((F, th + _LABEL_H, 2, 3), 0, np.uint8))  # a 2-px gap
    return np.ascontiguousarray(np.concatenate(tiles[:-1], axis=2))


def read_back(path: str | os.PathLike) -> tuple[int, int, int]:
    """(frames decoded, width, height) of a video, read with ``cv2.VideoCapture``."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    n, w, h = 0, 0, 0
    try:
        while cap.isOpened():
            ok, f = cap.read()
            if not ok:
                break
            n += 1
            h, w = f.shape[:2]
    finally:
        cap.release()
    return n, w, h


def _write_with(path: Path, frames: np.ndarray, fps: float, fourcc: str) -> bool:
    import cv2

    F, H, W, _ = frames.shape
    with _muted():
        wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (W, H))
        try:
            if not wr.isOpened():
                return False
            for f in frames:
                wr.write(np.ascontiguousarray(f[..., ::-1]))  # OpenCV writes BGR
        finally:
            wr.release()
        n, w, h = read_back(path) if path.is_file() else (0, 0, 0)
    return n > 0 and (w, h) == (W, H)


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float, codecs=CODECS) -> str:
    """RGB uint8 ``[F, H, W, 3]`` → an mp4 at ``path``; returns the fourcc that worked (read back)."""
    path = Path(path)
    frames = _even(np.asarray(frames, np.uint8))
    for fourcc, _ in codecs:
        if _write_with(path, frames, fps, fourcc):
            return fourcc
        if path.exists():
            path.unlink()
    raise OSError(f"{path}: OpenCV could not write an mp4 with any of {', '.join(c for c, _ in codecs)}")


def write_poster(path: str | os.PathLike, frame: np.ndarray) -> None:
    """A video's first frame (RGB uint8 ``[H, W, 3]``, already in memory) → a PNG poster image
    (the gallery's ``<video poster=...>``), written with ``cv2.imencode`` and an atomic rename."""
    from .preview import encode_png
    from .formats import atomic_write_bytes

    atomic_write_bytes(path, encode_png(_even(np.asarray(frame, np.uint8)[None])[0]))


def write_previews(staged: str | os.PathLike, rows: Sequence[tuple[str, str, np.ndarray]], fps: float,
                   note: str | None = None) -> dict:
    """Write ``preview_<label>.mp4`` per row, ``preview_side_by_side.mp4`` and ``previews.json``
    into the (staged) output directory ``staged``; returns the previews.json record."""
    staged = Path(staged)
    fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else 8.0
    disp, files, used, codec = [], [], set(), None
    codecs = CODECS
    for label, kind, frames in rows:
        name = base = f"preview_{slug(label)}"
        k = 2
        while name in used:
            name, k = f"{base}_{k}", k + 1
        used.add(name)
        v = display_u8(kind, np.asarray(frames))
        disp.append((label, v))
        codec = write_video(staged / f"{name}.mp4", v, fps, codecs)
        codecs = tuple(c for c in CODECS if c[0] == codec)  # one codec for every file
        write_poster(staged / f"{name}.poster.png", v[0])
        files.append({"file": f"{name}.mp4", "poster": f"{name}.poster.png", "label": label, "display": kind,
                      "frames": int(v.shape[0]),
                      "width": int(v.shape[2] + v.shape[2] % 2), "height": int(v.shape[1] + v.shape[1] % 2)})
    sbs = _even(side_by_side(disp))
    codec = write_video(staged / SIDE_BY_SIDE, sbs, fps, codecs)
    write_poster(staged / SIDE_BY_SIDE_POSTER, sbs[0])
    files.append({"file": SIDE_BY_SIDE, "poster": SIDE_BY_SIDE_POSTER, "label": " | ".join(lab for lab, _ in disp),
                  "display": "side by side",
                  "frames": int(sbs.shape[0]), "width": int(sbs.shape[2]), "height": int(sbs.shape[1])})
    rec = {"codec": codec, "codec_name": dict(CODECS)[codec], "fps": fps, "files": files,
           "display": "runtime/preview.py to_display: radiance tone-mapped (sRGB of Reinhard), albedo sRGB, "
                      "normal n*0.5+0.5, depth normalised (near bright), scalars grey"}
    if note:
        rec["note"] = note
    (staged / "previews.json").write_text(json.dumps(rec, indent=1))
    return rec


def drop_exr(staged: str | os.PathLike) -> int:
    """Remove the ``frame_*.exr`` files of a staged output (``--no-exr``); returns how many."""
    n = 0
    for p in sorted(Path(staged).glob("frame_*.exr")):
        p.unlink()
        n += 1
    return n
