"""Previews people can watch (``--preview mp4|png|none``, issue 13 part 4).

``png``: the contact sheet ``preview.png`` (runtime/preview.py), the default. ``mp4``: the
contact sheet, plus one tone-mapped mp4 per contact-sheet row (``preview_rgb.mp4`` for the
input, ``preview_albedo.mp4``, ``preview_normal.mp4``, …, ``preview_relit.mp4``) and
``preview_side_by_side.mp4`` (every row side by side, labelled), at the clip's fps, with
``previews.json`` naming the codec and files, and per mp4 a PNG of its first frame
(``<name>.poster.png``, the gallery's poster image, runtime/gallery.py). The display transforms are those of the
contact sheet (:func:`runtime.preview.to_display`). ``none``: no preview files.

Videos are written in the first of these that works, each checked by reading the file back
with ``cv2.VideoCapture`` (frame count and size), one codec for every file of an output:

1. ``avc1``: H.264 through ``cv2.VideoWriter``, where the OpenCV build has an H.264 encoder
   (the opencv-python wheels do not);
2. ``libx264``: H.264 through the ffmpeg binary of the ``imageio-ffmpeg`` package
   (``pip install 'diffren[video]'``; raw RGB frames piped in, yuv420p BT.709,
   ``-movflags +faststart``);
3. ``vp09``: VP9 in MP4 through ``cv2.VideoWriter`` (the opencv-python wheels ship libvpx),
   constant quality (CRF 20);
4. ``mp4v``: MPEG-4 part 2 through ``cv2.VideoWriter``: the fallback; ffmpeg / ffprobe and OpenCV
   read it, browsers do not play it.

H.264 plays in every browser and VP9-in-MP4 in Chromium, Firefox and Edge. tests/test_gallery.py
plays both in headless Chromium, and shows that Chromium refuses ``mp4v``. ``previews.json``
records the codec (``codec``, ``codec_name``), the ``encoder`` and ``browser_playable``.
Every file is ``.mp4`` whatever the codec. Odd frame sizes are padded by one black pixel
(yuv420p needs even width and height).
"""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Sequence

import numpy as np

PREVIEW_MODES = ("mp4", "png", "none")
#: (codec id written to previews.json, codec name as ffmpeg / ffprobe report it), tried in order:
#: H.264 (OpenCV), H.264 (imageio-ffmpeg's libx264), VP9 in MP4 (OpenCV), MPEG-4 part 2 (OpenCV).
#: ids other than ``libx264`` are OpenCV fourccs.
CODECS = (("avc1", "h264"), ("libx264", "h264"), ("vp09", "vp9"), ("mp4v", "mpeg4"))
#: codec names that browsers play in an .mp4 (H.264 everywhere; VP9 in Chromium, Firefox, Edge)
BROWSER_CODECS = ("h264", "vp9")
FFMPEG_CODEC = "libx264"
#: the libx264 settings: visually lossless-ish, small files, browser-safe pixel format and colour tags
_X264_ARGS = ("-an", "-c:v", "libx264", "-preset", "medium", "-crf", "18",
              "-vf", "scale=out_color_matrix=bt709:out_range=tv,format=yuv420p,"
                     "setparams=range=tv:color_primaries=bt709:color_trc=bt709:colorspace=bt709",
              "-movflags", "+faststart", "-f", "mp4")
SIDE_BY_SIDE = "preview_side_by_side.mp4"
SIDE_BY_SIDE_POSTER = "preview_side_by_side.poster.png"
_LABEL_H = 16


def _muted():
    """Silence fds 1 and 2 while FFmpeg probes encoders (a missing H.264 encoder prints errors)."""
    from diffren.runtime.io.formats import c_output_muted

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
    from diffren.runtime.outputs.preview import to_display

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


def ffmpeg_exe() -> str | None:
    """The ffmpeg binary of the ``imageio-ffmpeg`` package (or ``IMAGEIO_FFMPEG_EXE``), None without it."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # not installed, or no binary for this platform
        return None


def encoder_of(codec: str) -> str:
    """Which library wrote ``codec`` (for previews.json and the gallery)."""
    if codec == FFMPEG_CODEC:
        try:
            import imageio_ffmpeg

            return f"imageio-ffmpeg {imageio_ffmpeg.__version__}, ffmpeg {imageio_ffmpeg.get_ffmpeg_version()}"
        except Exception:
            return "imageio-ffmpeg"
    import cv2

    return f"OpenCV {cv2.__version__} cv2.VideoWriter"


def _write_ffmpeg(path: Path, frames: np.ndarray, fps: float) -> bool:
    """H.264 through imageio-ffmpeg's ffmpeg: raw RGB frames piped to its stdin."""
    exe = ffmpeg_exe()
    if exe is None:
        return False
    F, H, W, _ = frames.shape
    cmd = [exe, "-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{W}x{H}", "-r", f"{fps:.6g}", "-i", "pipe:0", *_X264_ARGS, str(path)]
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:
        return False
    try:
        for f in frames:
            proc.stdin.write(np.ascontiguousarray(f).data)
        proc.stdin.close()
        rc = proc.wait(timeout=60 + F * H * W / 2e5)  # generous: libx264 medium runs >>5 Mpx/s
    except (OSError, ValueError, subprocess.TimeoutExpired):  # it died (broken pipe) or hung
        proc.kill()
        proc.wait()
        return False
    return rc == 0


def _write_opencv(path: Path, frames: np.ndarray, fps: float, fourcc: str) -> bool:
    import cv2

    F, H, W, _ = frames.shape
    # VP9: constant quality (OpenCV's default bitrate starves small, busy clips); builds without
    # the property open the writer without it
    crf = getattr(cv2, "VIDEOWRITER_PROP_CRF", None) if fourcc == "vp09" else None
    with _muted():
        wr = None
        if crf is not None:
            wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (W, H), [crf, 20])
        if wr is None or not wr.isOpened():
            wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (W, H))
        try:
            if not wr.isOpened():
                return False
            for f in frames:
                wr.write(np.ascontiguousarray(f[..., ::-1]))  # OpenCV writes BGR
        finally:
            wr.release()
    return True


def _write_with(path: Path, frames: np.ndarray, fps: float, codec: str) -> bool:
    F, H, W, _ = frames.shape
    if codec == FFMPEG_CODEC:
        ok = _write_ffmpeg(path, frames, fps)
    else:
        ok = _write_opencv(path, frames, fps, codec)
    if not ok or not path.is_file():
        return False
    with _muted():
        n, w, h = read_back(path)
    return n == F and (w, h) == (W, H)


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float, codecs=CODECS) -> str:
    """RGB uint8 ``[F, H, W, 3]`` → an mp4 at ``path``; returns the codec id (:data:`CODECS`) of
    the first writer whose file reads back with every frame at the right size."""
    path = Path(path)
    frames = _even(np.asarray(frames, np.uint8))
    for codec, _ in codecs:
        if _write_with(path, frames, fps, codec):
            return codec
        if path.exists():
            path.unlink()
    raise OSError(f"{path}: could not write an mp4 with any of {', '.join(c for c, _ in codecs)}")


def write_poster(path: str | os.PathLike, frame: np.ndarray) -> None:
    """A video's first frame (RGB uint8 ``[H, W, 3]``, already in memory) → a PNG poster image
    (the gallery's ``<video poster=...>``), written with ``cv2.imencode`` and an atomic rename."""
    from diffren.runtime.outputs.preview import encode_png
    from diffren.runtime.io.formats import atomic_write_bytes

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
    name = dict(CODECS).get(codec, codec)
    rec = {"codec": codec, "codec_name": name, "encoder": encoder_of(codec),
           "browser_playable": name in BROWSER_CODECS, "fps": fps, "files": files,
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
