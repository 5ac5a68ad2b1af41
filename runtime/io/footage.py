"""Footage in (issue 13): video files, image sequences and single images, at any resolution.

Inputs (wherever a command takes CLIP, except ``render``, which needs G-buffers)
------------------------------------------------------------------------------------
* a video file (``.mp4 .mov .avi .mkv .m4v .webm``), decoded by OpenCV (``cv2.VideoCapture``,
  8-bit);
* a folder of frames (``.png .jpg .jpeg .tif .tiff .exr``; a folder without ``clip.json``),
  or a glob pattern (``'shots/a_*.png'``), frames in natural name order (``f2`` before
  ``f10``; zero-padded names sort the same either way); hidden files are skipped, and a
  folder mixing several frame types is refused (give a glob);
* one image.

Values: 8- and 16-bit frames are decoded from sRGB to linear (colour-science through
:func:`runtime.encodings.srgb_decode`, as a lookup table per bit depth), float frames (EXR,
float TIFF) are taken as linear; ``--input-transfer srgb|linear`` overrides both.
``--exposure EV`` multiplies the linear frames by 2^EV. Grayscale frames are replicated to
RGB; an alpha channel is dropped (footage is treated as opaque; a note says so).
``--frames START:STOP[:STEP]`` selects source frames (Python slice rules, no negatives;
STOP may be left out), ``--max-frames N`` keeps the first N of the selection. Without
``--max-frames`` a selection of more than :data:`DEFAULT_MAX_FRAMES` frames is refused
before any frame is decoded (a video's frame count comes from its container), so a very
long video is never read, let alone held in memory.

No camera is known: every frame gets the identity camera (fov_y 40°, so the env map is in
camera space: +Y up, the camera looking down −Z), and the output clip.json says so
(``"source": {..., "camera": "identity (unknown)"}``).

Resolution
----------
The models run at their trained size (bundle manifest ``train_resolution``, 128²). A frame
of another size is resized aspect-preservingly (area filter) so that its short side is the
trained size (``--work-res N`` picks another short side, ``native`` keeps the frame as it
is), and then either

* ``--fit pad`` (default): the runtime reflect-pads the resized frames to its multiple (the
  bundle's ``pad_multiple``, 32 for the shipped bundle) and crops the results back, so the
  whole frame is processed and the output has the input's size; or
* ``--fit crop``: the resized long side is cut to a multiple of ``pad_multiple`` (centred),
  the matching region of the input is cropped, and the output has the size of that region
  (a portrait crop changes fov_y, which the cameras record).

Both are recorded in clip.json (``"resize"``). Clip directories keep their size unless their
short side exceeds twice the trained size (then they are resized the same way) or
``--work-res`` asks for it.

Back to the input's resolution: every result is upsampled *guided by the full-resolution
input frame* (``--upsample``; results/upsampling.md measures them, experiments/measure_upsampling.py):

* ``jbu`` (default): joint bilateral upsampling (Kopf et al. 2007): each full-resolution
  pixel is a weighted mean of the 2×2 nearest model-resolution samples (``JBU_RADIUS``),
  weight = Gaussian of the distance (σ :data:`JBU_SIGMA_S` low-res pixels) × Gaussian of the
  difference between the pixel's colour in the input frame and the sample's colour in the
  downscaled frame (σ :data:`JBU_SIGMA_R`). A convex combination of the model's own values:
  edges snap to the input's, nothing of the input's texture is copied into smooth buffers.
  Upsampling 128² ground truth to 512² it is the best of the four on every G-buffer metric,
  on the tuning seed and on a held-out one (+1.2 to +2.3 dB albedo over bilinear, normals
  0.54° vs 0.65°, at edges 2.7° vs 3.5°); on the current model's output all four are within
  0.1 dB / 0.3° (the model's own error dominates). ~0.08 s per 512² frame, ~0.3 s per
  1280×720 frame for all buffers on 2 busy cores.
* ``guided``: the fast guided filter (He & Sun 2015) as a joint upsampler: each output
  channel fitted at low resolution as a local affine function of the input's colour,
  q = A·I + b (He et al. 2013, colour guide, radius :data:`GUIDED_RADIUS`, ε
  :data:`GUIDED_EPS`), A and b upsampled bilinearly and applied to the full-resolution
  frame. Sharp albedo, but it copies input texture into normals and roughness.
* ``jbf``: bilinear upsampling, then OpenCV's joint bilateral filter
  (``cv2.ximgproc.jointBilateralFilter``) with the input frame as the guide (slowest).
* ``bilinear``: no guide (the naive baseline).

The guide is the input frame in display space (:func:`display`, sRGB of Reinhard x/(1+x),
the runtime's tone map). G-buffers and coverage are upsampled premultiplied, as stored,
then clamped (albedo, roughness, metallic to [0, A]; Z ≥ 0), normals renormalised to
length A, everything 0 where A = 0 (a clip directory's own full-resolution A is kept).
Relit / rendered radiance is upsampled as a *ratio image*: relit_hr = (input_hr + ε) ·
U((relit_lr + ε) / (input_lr + ε)) − ε with U the chosen upsampler and ε 1 % of the mean
input: the input's fine texture and edges are carried over at the new light, and where the
input is black it falls back to upsampling the relit frame (:func:`upsample_radiance`).
Measured against upsampling the relit frame directly (``mode="direct"``): higher SSIM on
both seeds, for the model's relighting (+0.05 to +0.11) and for ground truth; PSNR within
0.3 dB on the model's output and mixed on ground truth (+0.9 dB on one seed, −0.8 dB on the
other: the input's fine shading of the old light is carried over too).

Streaming: only the model-resolution clip is held in memory; the full-resolution frames are
read twice (once to downscale, once as the upsampling guide) and every output frame is
written as soon as it is upsampled, so memory stays flat and time grows linearly with the
number of frames.
"""
from __future__ import annotations

import contextlib
import glob as _glob
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from diffren.runtime.errors import ClipError, DiffrenError
from diffren.runtime.io.formats import BUFFER_CHANNELS, GBUFFERS, Camera, Clip

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr")
#: Frames a command takes from footage unless --max-frames says otherwise.
DEFAULT_MAX_FRAMES = 240
#: Smallest side of a footage frame (pixels).
MIN_SIDE = 16
#: Largest long-side / short-side ratio.
MAX_ASPECT = 8.0
#: Largest input frame (pixels) read: 8K UHD is 33 Mpixel.
MAX_INPUT_PIXELS = 64 * 1024 * 1024
#: The identity camera of footage.
IDENTITY_FOV_DEG = 40.0
#: Frame rate recorded for image sequences (none is known).
IMAGE_SEQUENCE_FPS = 24.0
UPSAMPLERS = ("jbu", "guided", "jbf", "bilinear")
FITS = ("pad", "crop")
#: Fast guided upsampling: window radius at the model's resolution and regulariser (display space).
GUIDED_RADIUS = 1
GUIDED_EPS = 1e-3
#: Joint bilateral upsampling: taps 2·radius per axis, spatial σ (low-res pixels), range σ (display units).
JBU_RADIUS = 1
JBU_SIGMA_S = 0.5
JBU_SIGMA_R = 0.05
#: Largest display value decoded back to radiance (as runtime/encodings.py rgb_decode).
_Y_MAX = 1.0 - 1.0 / 1024.0

Mute = Callable[[], contextlib.AbstractContextManager]


# --------------------------------------------------------------------------- what is footage


def _has_glob(s: str) -> bool:
    return any(c in s for c in "*?[")


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def _image_files(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir()
            if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_SUFFIXES]


def _kind(p: Path) -> str:
    return {".jpeg": ".jpg", ".tiff": ".tif"}.get(p.suffix.lower(), p.suffix.lower())


def is_footage(path) -> bool:
    """True for a video file, an image file, a glob pattern, or a folder of image frames that
    is not a clip directory (no clip.json); also for a missing file named like a video or an
    image (so that the error says so)."""
    p = Path(path)
    s = str(path)
    if p.is_dir():
        return not (p / "clip.json").exists() and bool(_image_files(p))
    suffix = p.suffix.lower()
    if suffix in VIDEO_SUFFIXES or suffix in IMAGE_SUFFIXES:
        return True
    return _has_glob(s) and not p.exists()


def parse_frame_range(s: str) -> tuple[int, int | None, int]:
    """``START:STOP[:STEP]`` (``START:`` and ``:STOP`` allowed) → (start, stop or None, step)."""
    parts = str(s).split(":")
    if len(parts) not in (2, 3):
        raise ValueError(f"expected START:STOP[:STEP], got '{s}'")
    try:
        start = int(parts[0]) if parts[0].strip() else 0
        stop = int(parts[1]) if parts[1].strip() else None
        step = int(parts[2]) if len(parts) == 3 and parts[2].strip() else 1
    except ValueError:
        raise ValueError(f"expected integers START:STOP[:STEP], got '{s}'") from None
    if start < 0 or (stop is not None and stop < 0) or step < 1:
        raise ValueError(f"expected START, STOP ≥ 0 and STEP ≥ 1, got '{s}'")
    if stop is not None and stop <= start:
        raise ValueError(f"STOP must be greater than START, got '{s}'")
    return start, stop, step


# --------------------------------------------------------------------------- colour


@dataclass(frozen=True)
class _LUTs:
    u8: np.ndarray
    u16: np.ndarray


_LUT_CACHE: list[_LUTs] = []


def _luts() -> _LUTs:
    """sRGB → linear of every 8- and 16-bit code, by colour-science (runtime.encodings.srgb_decode)."""
    if not _LUT_CACHE:
        from diffren.runtime.encodings import srgb_decode

        _LUT_CACHE.append(_LUTs(srgb_decode(np.arange(256, dtype=np.float64) / 255.0).astype(np.float32),
                                srgb_decode(np.arange(65536, dtype=np.float64) / 65535.0).astype(np.float32)))
    return _LUT_CACHE[0]


def display(radiance: np.ndarray) -> np.ndarray:
    """Linear HDR → display [0, 1): sRGB(x / (1 + x)), the runtime's tone map
    (runtime/encodings.py ``tonemap``), in float32 numpy (no colour-science call per frame)."""
    x = np.maximum(np.asarray(radiance, np.float32), 0.0)
    y = x / (1.0 + x)
    return np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1.0 / 2.4, dtype=np.float32) - 0.055).astype(np.float32)


def undisplay(d: np.ndarray) -> np.ndarray:
    """The inverse of :func:`display` (saturating at ~1023, like ``rgb_decode``)."""
    d = np.clip(np.asarray(d, np.float32), 0.0, 1.0)
    y = np.where(d <= 0.04045, d / 12.92, np.power((d + 0.055) / 1.055, 2.4, dtype=np.float32))
    y = np.clip(y, 0.0, _Y_MAX)
    return (y / (1.0 - y)).astype(np.float32)


# --------------------------------------------------------------------------- sources


class FootageSource:
    """A lazily read video / image sequence / image. ``open`` checks it (first frame, size,
    frame count, the frame limit) without decoding more than one frame; :meth:`frames` yields
    the selected frames, linear float32 ``[H, W, 3]``, one at a time (each call reads again).

    ``frames``: (start, stop or None, step); ``max_frames``: keep the first N selected;
    ``limit``: refuse a selection above this many frames when ``max_frames`` is None;
    ``transfer``: "srgb" / "linear" / None (by bit depth); ``exposure``: EV;
    ``mute``: a context-manager factory wrapped around every decoder call (the CLI passes
    one that silences what C libraries print to fds 1 and 2).
    """

    def __init__(self, path, frames: tuple | None = None, max_frames: int | None = None, transfer: str | None = None,
                 exposure: float = 0.0, limit: int = DEFAULT_MAX_FRAMES, mute: Mute | None = None):
        self.path = Path(path)
        self.label = str(path)
        self.range = tuple(frames) if frames is not None else (0, None, 1)
        self.max_frames = max_frames
        self.transfer = transfer
        self.exposure = float(exposure or 0.0)
        self.limit = int(limit)
        self.mute = mute or contextlib.nullcontext
        self.notes: list[str] = []
        self._noted: set[str] = set()
        self.files: list[Path] = []
        self.kind = ""
        self.fps = IMAGE_SEQUENCE_FPS
        self.source_frames: int | None = None  # frames in the source (a video's container count)
        self.indices: list[int] | None = None  # selected source frames (None: a video of unknown length)
        self.transfer_used = ""
        self._open()

    # ------------------------------------------------------------ opening

    def _open(self) -> None:
        p, s = self.path, self.label
        if p.is_dir():
            files = _image_files(p)
            kinds = sorted({_kind(f) for f in files})
            if len(kinds) > 1:
                counts = ", ".join(f"{sum(1 for f in files if _kind(f) == k)} {k}" for k in kinds)
                raise ClipError(f"{p}: the folder holds frames of several types ({counts}); "
                                f"pass a glob such as '{p / ('*' + kinds[0])}'")
            self.kind, self.files = "images", sorted(files, key=_natural_key)
        elif p.suffix.lower() in VIDEO_SUFFIXES and not _has_glob(s):
            self.kind = "video"
        elif _has_glob(s) and not p.exists():
            files = [Path(f) for f in _glob.glob(s) if Path(f).suffix.lower() in IMAGE_SUFFIXES and Path(f).is_file()]
            if not files:
                raise ClipError(f"{s}: the pattern matches no image frames ({', '.join(IMAGE_SUFFIXES)})")
            self.kind, self.files = "images", sorted(files, key=_natural_key)
        else:
            if not p.is_file():
                raise ClipError(f"{p}: file not found")
            self.kind, self.files = "image", [p]
        if self.kind == "video":
            self._open_video()
        else:
            self.source_frames = len(self.files)
            self._select(len(self.files))
            first = self._read_image(self.files[self.indices[0]])
            self.height, self.width = first.shape[:2]
        self._check_size()

    def _select(self, count: int | None) -> None:
        start, stop, step = self.range
        if count is not None:
            stop_eff = count if stop is None else min(stop, count)
            idx = list(range(start, stop_eff, step))
            if not idx:
                what = "" if self.range == (0, None, 1) else f" --frames {start}:{'' if stop is None else stop}:{step}"
                raise ClipError(f"{self.label}: selects no frame{what} of the {count} there")
            if self.max_frames is not None:
                if len(idx) > self.max_frames:
                    self._note(f"taking the first {self.max_frames} of {len(idx)} selected frames (--max-frames)")
                idx = idx[: self.max_frames]
            elif len(idx) > self.limit:
                raise ClipError(f"{self.label}: {len(idx)} frames selected, more than the limit of {self.limit} for "
                                f"footage; give --max-frames N (all of them: --max-frames {len(idx)}) or "
                                f"--frames START:STOP[:STEP]")
            self.indices = idx
        else:
            self.indices = None

    def _open_video(self) -> None:
        import cv2

        p = self.path
        if not p.is_file():
            raise ClipError(f"{p}: video file not found")
        with self.mute():
            cap = cv2.VideoCapture(str(p))
            try:
                if not cap.isOpened():
                    raise ClipError(f"{p}: not a readable video (OpenCV cannot open it)")
                n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
                fps = cap.get(cv2.CAP_PROP_FPS)
                ok, frame = cap.read()
            finally:
                cap.release()
        if not ok or frame is None:
            raise ClipError(f"{p}: the video holds no readable frame")
        count = int(n) if n and n > 0 and math.isfinite(n) else None
        self.source_frames = count
        self.fps = float(fps) if fps and math.isfinite(fps) and 0 < fps < 1000 else 24.0
        self._select(count)
        self.height, self.width = frame.shape[:2]

    def _check_size(self) -> None:
        w, h = self.width, self.height
        if min(w, h) < MIN_SIDE:
            raise ClipError(f"{self.label}: frames of {w}x{h} are too small (footage needs at least {MIN_SIDE} "
                            f"pixels a side)")
        if max(w, h) / min(w, h) > MAX_ASPECT:
            raise ClipError(f"{self.label}: frames of {w}x{h} have an aspect ratio beyond {MAX_ASPECT:g}:1")
        if w * h > MAX_INPUT_PIXELS:
            raise ClipError(f"{self.label}: frames of {w}x{h} ({w * h / 1e6:.0f} Mpixel) exceed the footage limit of "
                            f"{MAX_INPUT_PIXELS / 1e6:.0f} Mpixel")

    def _note(self, msg: str) -> None:
        if msg not in self._noted:
            self._noted.add(msg)
            self.notes.append(msg)

    # ------------------------------------------------------------ decoding

    def _to_linear(self, img: np.ndarray, where: Path) -> np.ndarray:
        """Decoded pixels (uint8 / uint16 / float, RGB) → linear float32 with exposure."""
        transfer = self.transfer
        if img.dtype == np.uint8 or img.dtype == np.uint16:
            transfer = transfer or "srgb"
            if transfer == "srgb":
                lut = _luts().u8 if img.dtype == np.uint8 else _luts().u16
                out = lut[img]
            else:
                out = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else 65535.0)
        elif np.issubdtype(img.dtype, np.floating):
            transfer = transfer or "linear"
            out = img.astype(np.float32)
            if not np.all(np.isfinite(out)):
                raise ClipError(f"{where}: holds NaN/Inf values")
            if transfer == "srgb":
                from diffren.runtime.encodings import srgb_decode

                out = srgb_decode(out)
            out = np.maximum(out, 0.0)
        else:
            raise ClipError(f"{where}: pixels of type {img.dtype} are not supported (8/16-bit or float)")
        self.transfer_used = self.transfer_used or transfer
        if self.transfer_used != transfer:
            self.transfer_used = "mixed"
        if self.exposure:
            out = out * np.float32(2.0 ** self.exposure)
        return np.ascontiguousarray(out, dtype=np.float32)

    def _channels(self, img: np.ndarray, where: Path, bgr: bool) -> np.ndarray:
        """Grey → RGB (replicated), alpha dropped (noted), BGR → RGB."""
        if img.ndim == 2:
            img = img[..., None]
        c = img.shape[-1]
        if c in (1, 2):
            self._note("grayscale frames replicated to RGB")
            if c == 2:
                self._note("alpha channel dropped (footage is treated as opaque)")
            return np.repeat(img[..., :1], 3, axis=-1)
        if c == 4:
            self._note("alpha channel dropped (footage is treated as opaque)")
        elif c != 3:
            raise ClipError(f"{where}: {c} channels; expected grey, RGB or RGBA")
        return img[..., 2::-1] if bgr else img[..., :3]

    def _read_image(self, f: Path) -> np.ndarray:
        if f.suffix.lower() == ".exr":
            from diffren.runtime.io.formats import read_exr

            with self.mute():
                ch = read_exr(f)
            if all(c in ch for c in "RGB"):
                img = np.stack([ch["R"], ch["G"], ch["B"]], -1)
            elif "Y" in ch:
                img = ch["Y"][..., None]
            else:
                raise ClipError(f"{f}: an EXR frame needs channels R,G,B (or Y); found {','.join(sorted(ch))}")
            if "A" in ch:
                self._note("alpha channel dropped (footage is treated as opaque)")
            return self._to_linear(self._channels(img, f, bgr=False), f)
        import cv2

        if not f.is_file():
            raise ClipError(f"{f}: file not found")
        with self.mute():
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ClipError(f"{f}: not a readable image")
        return self._to_linear(self._channels(img, f, bgr=True), f)

    def _check_frame(self, frame: np.ndarray, where: str) -> np.ndarray:
        h, w = frame.shape[:2]
        if (w, h) != (self.width, self.height):
            raise ClipError(f"{where}: frame is {w}x{h}, the first frame is {self.width}x{self.height}; "
                            f"all frames must have one size")
        return frame

    def frames(self) -> Iterator[np.ndarray]:
        """The selected frames in order, linear float32 ``[H, W, 3]``."""
        if self.kind != "video":
            for i in self.indices:
                yield self._check_frame(self._read_image(self.files[i]), str(self.files[i]))
            return
        yield from self._video_frames()

    def _video_frames(self) -> Iterator[np.ndarray]:
        import cv2

        start, stop, step = self.range
        with self.mute():
            cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise ClipError(f"{self.path}: not a readable video (OpenCV cannot open it)")
            wanted = None if self.indices is None else set(self.indices)
            last = None if self.indices is None else self.indices[-1]
            taken = 0
            i = 0
            while True:
                if last is not None and i > last:
                    break
                if stop is not None and i >= stop:
                    break
                selected = i >= start and (i - start) % step == 0 and (wanted is None or i in wanted)
                with self.mute():
                    ok = cap.grab()
                    frame = cap.retrieve()[1] if ok and selected else None
                if not ok:
                    break
                if selected:
                    if frame is None:
                        raise ClipError(f"{self.path}: frame {i} cannot be decoded")
                    if self.indices is None:  # unknown length: the limit is enforced while streaming
                        if self.max_frames is not None and taken >= self.max_frames:
                            break
                        if self.max_frames is None and taken >= self.limit:
                            raise ClipError(f"{self.path}: more than the limit of {self.limit} frames for footage; "
                                            f"give --max-frames N or --frames START:STOP[:STEP]")
                    taken += 1
                    yield self._check_frame(self._to_linear(self._channels(frame, self.path, bgr=True), self.path),
                                            f"{self.path} frame {i}")
                i += 1
            if self.indices is not None and taken != len(self.indices):
                raise ClipError(f"{self.path}: only {taken} of the {len(self.indices)} selected frames could be "
                                f"decoded (the container claims {self.source_frames})")
            if taken == 0:
                raise ClipError(f"{self.path}: the selection holds no decodable frame")
        finally:
            cap.release()

    # ------------------------------------------------------------ description

    def describe(self, frames_read: int) -> dict:
        start, stop, step = self.range
        d = {"kind": self.kind, "path": self.label, "width": self.width, "height": self.height,
             "frames": {"start": start, "stop": stop, "step": step, "count": frames_read,
                        "source_frames": self.source_frames},
             "fps": self.fps, "transfer": self.transfer_used or self.transfer or "srgb",
             "exposure_ev": self.exposure,
             "camera": f"identity (unknown): fov_y {IDENTITY_FOV_DEG:g} deg, env map in camera space"}
        if self.max_frames is not None:
            d["frames"]["max_frames"] = self.max_frames
        if self.kind != "video":
            d["files"] = [str(self.files[i]) for i in self.indices[:3]] + (["..."] if len(self.indices) > 3 else [])
        if self.notes:
            d["notes"] = list(self.notes)
        return d


class ArraySource:
    """Full-resolution frames already in memory (a clip directory): the same interface as
    :class:`FootageSource` for the upsampler."""

    def __init__(self, rgb: np.ndarray, label: str, alpha: np.ndarray | None = None):
        self.rgb, self.alpha, self.label = rgb, alpha, label
        self.height, self.width = rgb.shape[1:3]
        self.notes: list[str] = []

    def frames(self) -> Iterator[np.ndarray]:
        yield from self.rgb


# --------------------------------------------------------------------------- geometry


@dataclass
class Geometry:
    """Input frame → the frames the models see. ``crop`` (top, bottom, left, right) is cut
    from the input first (``fit`` crop), the rest is resized to ``work_w × work_h``."""

    in_w: int
    in_h: int
    work_w: int
    work_h: int
    fit: str = "none"
    crop: tuple[int, int, int, int] = (0, 0, 0, 0)
    multiple: int = 1

    @property
    def out_w(self) -> int:
        return self.in_w - self.crop[2] - self.crop[3]

    @property
    def out_h(self) -> int:
        return self.in_h - self.crop[0] - self.crop[1]

    @property
    def resized(self) -> bool:
        return (self.work_w, self.work_h) != (self.out_w, self.out_h)

    def crop_input(self, frame: np.ndarray) -> np.ndarray:
        t, b, l, r = self.crop
        return frame[t:frame.shape[0] - b, l:frame.shape[1] - r]

    def to_work(self, frame: np.ndarray) -> np.ndarray:
        """One input frame ``[H, W, C]`` → ``[work_h, work_w, C]`` (area filter down, bilinear up)."""
        f = self.crop_input(frame)
        if not self.resized:
            return np.ascontiguousarray(f, dtype=np.float32)
        return _resize(f, self.work_w, self.work_h)

    def to_json(self) -> dict:
        m = self.multiple
        d = {"input": [self.in_w, self.in_h], "work": [self.work_w, self.work_h], "output": [self.out_w, self.out_h],
             "fit": self.fit}
        if self.fit == "pad":
            d["padded_to"] = [-(-self.work_w // m) * m, -(-self.work_h // m) * m]
            d["pad"] = f"reflect, by the runtime, to a multiple of {m}; cropped back before upsampling"
        elif self.fit == "crop":
            d["crop"] = dict(zip(("top", "bottom", "left", "right"), self.crop))
        return d


def plan_geometry(height: int, width: int, short_side: int | None, multiple: int, fit: str = "pad") -> Geometry:
    """Resize so the short side is ``short_side`` (None: no resize), then pad (by the runtime)
    or crop the long side to a multiple of ``multiple``."""
    if fit not in FITS:
        raise DiffrenError(f"unknown fit '{fit}'; choose one of {', '.join(FITS)}")
    if short_side is None:
        return Geometry(width, height, width, height, "none", multiple=multiple)
    short = min(height, width)
    s = short_side / short
    wr, hr = width * s, height * s
    if fit == "pad":
        ww, wh = max(1, int(round(wr))), max(1, int(round(hr)))
        if width <= height:
            ww = short_side
        if height <= width:
            wh = short_side
        return Geometry(width, height, ww, wh, "pad", multiple=multiple)
    # crop: both sides of the work frame multiples of `multiple`, the input cropped to match
    m = multiple
    ww, wh = max(m, int(wr // m) * m), max(m, int(hr // m) * m)
    cw, ch = min(width, int(round(ww / s))), min(height, int(round(wh / s)))
    dl, dt = (width - cw) // 2, (height - ch) // 2
    return Geometry(width, height, ww, wh, "crop", (dt, height - ch - dt, dl, width - cw - dl), multiple)


def _resize(img: np.ndarray, w: int, h: int, interp: int | None = None) -> np.ndarray:
    """cv2.resize keeping a trailing channel axis of size 1."""
    import cv2

    img = np.ascontiguousarray(img, dtype=np.float32)
    if interp is None:
        interp = cv2.INTER_AREA if (w < img.shape[1] and h <= img.shape[0]) else cv2.INTER_LINEAR
    out = cv2.resize(img, (int(w), int(h)), interpolation=interp)
    if out.ndim == 2:
        out = out[..., None]
    return out


def cropped_fov(fov_y_deg: float, in_h: int, out_h: int) -> float:
    """Vertical field of view of the centre ``out_h`` rows of an ``in_h``-row frame."""
    if out_h == in_h:
        return float(fov_y_deg)
    return math.degrees(2.0 * math.atan(math.tan(math.radians(fov_y_deg) / 2.0) * out_h / in_h))


# --------------------------------------------------------------------------- upsampling


def _box(x: np.ndarray, r: int) -> np.ndarray:
    import cv2

    k = 2 * r + 1
    sh = x.shape
    flat = np.ascontiguousarray(x.reshape(sh[0], sh[1], -1), dtype=np.float32)
    out = cv2.boxFilter(flat, -1, (k, k), borderType=cv2.BORDER_REFLECT)
    return out.reshape(sh)


def guided_coefficients(guide_lr: np.ndarray, p_lr: np.ndarray, radius: int = GUIDED_RADIUS,
                        eps: float = GUIDED_EPS) -> tuple[np.ndarray, np.ndarray]:
    """The guided filter's local affine model (He et al. 2013, colour guide) at low resolution:
    ``guide_lr [h, w, 3]``, ``p_lr [h, w, C]`` → (A ``[h, w, 3, C]``, b ``[h, w, C]``), already
    averaged over the windows, so that q = Σ_i A[..., i, :] · I_i + b."""
    I = np.asarray(guide_lr, np.float32)
    p = np.asarray(p_lr, np.float32)
    h, w, C = p.shape
    mI = _box(I, radius)
    mp = _box(p, radius)
    II = _box(I[..., :, None] * I[..., None, :], radius) - mI[..., :, None] * mI[..., None, :]
    Ip = _box(I[..., :, None] * p[..., None, :], radius) - mI[..., :, None] * mp[..., None, :]
    S = II.astype(np.float64) + eps * np.eye(3)
    A = np.linalg.solve(S.reshape(-1, 3, 3), Ip.reshape(-1, 3, C).astype(np.float64)).reshape(h, w, 3, C)
    A = A.astype(np.float32)
    b = mp - np.einsum("hwi,hwic->hwc", mI, A)
    return _box(A, radius), _box(b, radius)


def guided_upsample(p_lr: np.ndarray, guide_lr: np.ndarray, guide_hr: np.ndarray, radius: int = GUIDED_RADIUS,
                    eps: float = GUIDED_EPS) -> np.ndarray:
    """Fast guided upsampling (He & Sun 2015): the affine model fitted at low resolution,
    bilinearly upsampled and applied to the full-resolution guide → ``[H, W, C]``."""
    A, b = guided_coefficients(guide_lr, p_lr, radius, eps)
    H, W = guide_hr.shape[:2]
    I = np.asarray(guide_hr, np.float32)
    q = _resize(b, W, H, _linear())
    for i in range(3):  # one guide channel at a time: memory of 2·C full-resolution planes
        q += _resize(np.ascontiguousarray(A[:, :, i, :]), W, H, _linear()) * I[..., i:i + 1]
    return q


def jbf_upsample(p_lr: np.ndarray, guide_hr: np.ndarray, sigma_color: float = 0.1) -> np.ndarray:
    """Bilinear upsampling refined by OpenCV's joint bilateral filter (guide: the full-resolution frame)."""
    import cv2

    H, W = guide_hr.shape[:2]
    scale = max(H / p_lr.shape[0], W / p_lr.shape[1], 1.0)
    d = 2 * int(math.ceil(scale)) + 1
    up = _resize(p_lr, W, H, _linear())
    g = np.ascontiguousarray(guide_hr, np.float32)
    out = np.empty_like(up)
    for c0 in range(0, up.shape[-1], 3):
        part = np.ascontiguousarray(up[..., c0:c0 + 3])
        if part.shape[-1] == 2:  # the filter takes 1 or 3 channels
            for k in range(2):
                out[..., c0 + k] = cv2.ximgproc.jointBilateralFilter(g, np.ascontiguousarray(part[..., k]), d,
                                                                     sigma_color, scale)
            continue
        r = cv2.ximgproc.jointBilateralFilter(g, part if part.shape[-1] == 3 else part[..., 0], d, sigma_color, scale)
        out[..., c0:c0 + part.shape[-1]] = r.reshape(H, W, -1)
    return out


def jbu_upsample(p_lr: np.ndarray, guide_lr: np.ndarray, guide_hr: np.ndarray, radius: int = JBU_RADIUS,
                 sigma_s: float = JBU_SIGMA_S, sigma_r: float = JBU_SIGMA_R) -> np.ndarray:
    """Joint bilateral upsampling (Kopf et al. 2007): every full-resolution pixel is a weighted
    mean of the ``2·radius × 2·radius`` nearest low-resolution samples, weights = a Gaussian of
    the distance (σ ``sigma_s`` low-res pixels) × a Gaussian of the guide difference between the
    pixel (full-resolution guide) and the sample (low-resolution guide), σ ``sigma_r`` in
    display units. A convex combination of samples: no value outside the low-res ones, no
    guide texture copied in; edges follow the guide."""
    p = np.ascontiguousarray(p_lr, np.float32)
    gl = np.ascontiguousarray(guide_lr, np.float32)
    gh = np.ascontiguousarray(guide_hr, np.float32)
    h, w, C = p.shape
    H, W = gh.shape[:2]
    ys = (np.arange(H, dtype=np.float32) + 0.5) * np.float32(h / H) - 0.5
    xs = (np.arange(W, dtype=np.float32) + 0.5) * np.float32(w / W) - 0.5
    y0, x0 = np.floor(ys).astype(np.int64), np.floor(xs).astype(np.int64)
    inv_s, inv_r = np.float32(-0.5 / sigma_s**2), np.float32(-0.5 / sigma_r**2)
    taps = [(dy, dx) for dy in range(1 - radius, radius + 1) for dx in range(1 - radius, radius + 1)]
    index = [(np.clip(y0 + dy, 0, h - 1), np.clip(x0 + dx, 0, w - 1)) for dy, dx in taps]
    weights = np.empty((len(taps), H, W), np.float32)
    gbuf = np.empty((H, W, 3), np.float32)
    for k, ((dy, dx), (yy, xx)) in enumerate(zip(taps, index)):  # weights first, in place (memory traffic)
        np.take(gl[yy], xx, axis=1, out=gbuf)
        np.subtract(gh, gbuf, out=gbuf)
        np.square(gbuf, out=gbuf)
        wk = gbuf.sum(-1)
        wk *= inv_r
        np.exp(wk, out=wk)
        wk += np.float32(1e-4)  # never all zero: falls back to the spatial weights
        wk *= np.exp(inv_s * (ys - (y0 + dy)) ** 2).astype(np.float32)[:, None]
        wk *= np.exp(inv_s * (xs - (x0 + dx)) ** 2).astype(np.float32)[None, :]
        weights[k] = wk
    weights /= weights.sum(0, keepdims=True)
    out = np.zeros((H, W, C), np.float32)
    buf = np.empty((H, W, C), np.float32)
    for k, (yy, xx) in enumerate(index):
        np.take(p[yy], xx, axis=1, out=buf)
        buf *= weights[k][..., None]
        out += buf
    return out


def _linear() -> int:
    import cv2

    return cv2.INTER_LINEAR


def upsample(p_lr: np.ndarray, guide_lr: np.ndarray, guide_hr: np.ndarray, method: str = "jbu") -> np.ndarray:
    """``p_lr [h, w, C]`` → ``[H, W, C]`` by ``method`` (:data:`UPSAMPLERS`)."""
    H, W = guide_hr.shape[:2]
    if method == "bilinear":
        return _resize(p_lr, W, H, _linear())
    if method == "jbf":
        return jbf_upsample(p_lr, guide_hr)
    if method == "jbu":
        return jbu_upsample(p_lr, guide_lr, guide_hr)
    if method == "guided":
        return guided_upsample(p_lr, guide_lr, guide_hr)
    raise DiffrenError(f"unknown upsampler '{method}'; choose one of {', '.join(UPSAMPLERS)}")


def upsample_gbuffers(gb_lr: dict, guide_lr: np.ndarray, guide_hr: np.ndarray, method: str = "jbu",
                      alpha_hr: np.ndarray | None = None) -> dict:
    """One frame's G-buffers (and ``alpha``) ``{name: [h, w, C]}`` → full resolution, in one
    fit for all channels; premultiplied buffers are clamped to [0, A] (albedo, roughness,
    metallic), Z ≥ 0, normals renormalised to length A, and everything is 0 where A = 0.
    ``alpha_hr``: the coverage at full resolution when known (a clip directory's own A)."""
    names = [b for b in (*GBUFFERS, "alpha") if gb_lr.get(b) is not None]
    if not names:
        return {}
    stack = np.concatenate([np.asarray(gb_lr[b], np.float32) for b in names], axis=-1)
    up = upsample(stack, guide_lr, guide_hr, method)
    out, c = {}, 0
    for b in names:
        n = len(BUFFER_CHANNELS[b])
        out[b] = up[..., c:c + n]
        c += n
    if alpha_hr is not None:
        out["alpha"] = np.asarray(alpha_hr, np.float32)
    a = np.clip(out["alpha"], 0.0, 1.0) if "alpha" in out else None
    if a is not None:
        out["alpha"] = a
    for b in ("albedo", "roughness", "metallic"):
        if b in out:
            out[b] = np.clip(out[b], 0.0, 1.0 if a is None else a)
    if "depth" in out:
        out["depth"] = np.maximum(out["depth"], 0.0)
    if "normal" in out:
        n = out["normal"]
        ln = np.linalg.norm(n, axis=-1, keepdims=True)
        unit = n / np.maximum(ln, 1e-6)
        length = a if a is not None else (ln > 0.5).astype(np.float32)  # no coverage: unit where decoded as surface
        out["normal"] = np.where(ln > 1e-6, unit * length, 0.0)
    if a is not None:
        empty = a <= 0.0
        for b in out:
            if b != "alpha":
                out[b] = np.where(empty, 0.0, out[b])
    return {b: np.ascontiguousarray(v, dtype=np.float32) for b, v in out.items()}


def upsample_radiance(rgb_lr: np.ndarray, input_lr: np.ndarray, input_hr: np.ndarray, method: str = "jbu",
                      guide_lr: np.ndarray | None = None, guide_hr: np.ndarray | None = None,
                      mode: str = "ratio") -> np.ndarray:
    """A relit / rendered frame at the model's resolution → the input frame's resolution.

    ``mode`` "ratio" (the default): the ratio image relit_hr = (input_hr + ε) · U(r) − ε with
    r = (relit_lr + ε) / (input_lr + ε), U the ``method`` upsampler guided by the input
    frame, ε = 1 % of the mean input (where the input is black it falls back to upsampling
    the relit frame itself); the input's full-resolution texture and edges carry over.
    "direct": U applied to the relit frame in display space, mapped back to HDR
    (results/upsampling.md compares the two)."""
    gl = display(input_lr) if guide_lr is None else guide_lr
    gh = display(input_hr) if guide_hr is None else guide_hr
    if mode == "direct":
        return undisplay(upsample(display(rgb_lr), gl, gh, method))
    if mode != "ratio":
        raise ValueError(f"unknown radiance upsampling mode '{mode}'")
    eps = np.float32(0.01 * max(float(np.mean(input_lr)), 1e-6))
    ratio = (np.maximum(rgb_lr, 0) + eps) / (np.maximum(input_lr, 0) + eps)
    up = upsample(ratio.astype(np.float32), gl, gh, method)
    out = (np.maximum(input_hr, 0) + eps) * np.maximum(up, 0) - eps
    return np.maximum(out, 0.0).astype(np.float32)


# --------------------------------------------------------------------------- plans and reading


@dataclass
class Plan:
    """How a clip's results go back to the input's resolution: the source of the
    full-resolution frames, the geometry, the model-resolution input, the upsampler, and
    the clip.json record (``source``, ``resize``)."""

    source: object  # FootageSource | ArraySource
    geometry: Geometry
    rgb_lr: np.ndarray
    method: str = "jbu"
    record: dict = field(default_factory=dict)


@dataclass
class FootageClip(Clip):
    """A clip at the models' resolution, with the :class:`Plan` that brings results back
    (None: results are written as they are)."""

    plan: Plan | None = None


def _lr_clip(source, geometry: Geometry, frames_iter: Iterator[np.ndarray]) -> np.ndarray:
    lr = [geometry.to_work(f) for f in frames_iter]
    if not lr:
        raise ClipError(f"{source.label}: no frames")
    return np.stack(lr)


def read_footage_lr(source: FootageSource, geometry: Geometry, method: str = "jbu") -> FootageClip:
    """Footage → a :class:`FootageClip` at the geometry's work size (one full-resolution frame
    in memory at a time), identity cameras, with the plan to upsample its results."""
    rgb_lr = _lr_clip(source, geometry, source.frames())
    F = rgb_lr.shape[0]
    fov = cropped_fov(IDENTITY_FOV_DEG, geometry.in_h, geometry.out_h)
    cams = [Camera(fov, np.eye(4)) for _ in range(F)]
    fps = source.fps / source.range[2] if source.kind == "video" else source.fps
    rec = {"source": source.describe(F), "resize": {**geometry.to_json(), "upsample": method}}
    if fov != IDENTITY_FOV_DEG:
        rec["source"]["camera"] += f" (fov_y {fov:.3f} deg after the crop)"
    plan = Plan(source, geometry, rgb_lr, method, rec) if geometry.resized or geometry.fit == "crop" else None
    clip = FootageClip({"rgb": rgb_lr}, cams, fps, meta=dict(rec), path=Path(source.label), plan=plan)
    return clip


def read_footage(path, frames=None, max_frames: int | None = None, transfer: str | None = None,
                 exposure: float = 0.0, limit: int = DEFAULT_MAX_FRAMES) -> Clip:
    """Footage at its own resolution as a :class:`~runtime.formats.Clip`: ``rgb``
    ``[F, H, W, 3]`` float32 linear, identity cameras, ``meta["source"]`` (the Python API;
    the CLI streams instead, :func:`read_footage_lr`)."""
    src = FootageSource(path, frames, max_frames, transfer, exposure, limit)
    rgb = np.stack(list(src.frames()))
    cams = [Camera(IDENTITY_FOV_DEG, np.eye(4)) for _ in range(rgb.shape[0])]
    fps = src.fps / src.range[2] if src.kind == "video" else src.fps
    return Clip({"rgb": rgb}, cams, fps, meta={"source": src.describe(rgb.shape[0])}, path=Path(str(path)))


def resize_clip(clip: Clip, geometry: Geometry, method: str = "jbu") -> FootageClip:
    """A clip directory's R,G,B (and A) → the work size, with the plan to bring results back."""
    rgb = clip.buffers["rgb"]
    alpha = clip.buffers.get("alpha")
    lr = {"rgb": np.stack([geometry.to_work(f) for f in rgb])}
    if alpha is not None:
        lr["alpha"] = np.clip(np.stack([geometry.to_work(f) for f in alpha]), 0.0, 1.0)
    cams = [Camera(cropped_fov(c.fov_y_deg, geometry.in_h, geometry.out_h), c.cam_to_world) for c in clip.cameras]
    src = ArraySource(rgb, str(clip.path), alpha)
    rec = {"resize": {**geometry.to_json(), "upsample": method}}
    plan = Plan(src, geometry, lr["rgb"], method, rec)
    return FootageClip(lr, cams, clip.fps, clip.env, clip.env_to_world, {**clip.meta, **rec}, clip.path, plan=plan)


# --------------------------------------------------------------------------- writing


def write_upsampled(out: Path, clip: Clip, plan: Plan, png: bytes | None = None) -> Path:
    """Write ``clip`` (results at the model's resolution) as a clip directory at the input's
    resolution, one frame at a time (module docstring), atomically: frames, clip.json and
    ``preview.png`` (``png``) are assembled in a temporary sibling, then renamed into place;
    on failure nothing is left, not even parent directories made here."""
    from diffren.runtime.io.formats import (CLIP_FORMAT, _HALF_BUFFERS, _frame_name, staged_output, write_env, write_exr)

    geo = plan.geometry
    F = clip.frames
    if clip.height != geo.work_h or clip.width != geo.work_w or F != plan.rgb_lr.shape[0]:
        raise DiffrenError(f"internal: results of {F}x{clip.width}x{clip.height} do not match the plan "
                           f"({plan.rgb_lr.shape[0]}x{geo.work_w}x{geo.work_h})")
    out = Path(os.path.abspath(out))
    with staged_output(out) as staged:
        staged.mkdir()
        n = 0
        alphas = getattr(plan.source, "alpha", None)
        for f, hr in enumerate(plan.source.frames()):
            if f >= F:
                raise ClipError(f"{plan.source.label}: yields more frames than were read before")
            hr = geo.crop_input(hr)
            g_hr, g_lr = display(hr), display(plan.rgb_lr[f])
            gb = {b: clip.buffers[b][f] for b in (*GBUFFERS, "alpha") if b in clip.buffers}
            a_hr = geo.crop_input(alphas[f]) if alphas is not None and "alpha" in gb else None
            bufs = upsample_gbuffers(gb, g_lr, g_hr, plan.method, alpha_hr=a_hr)
            if "rgb" in clip.buffers:
                bufs["rgb"] = upsample_radiance(clip.buffers["rgb"][f], plan.rgb_lr[f], hr, plan.method, g_lr, g_hr)
            ch, half = {}, set()
            for b in clip.buffers:
                if not np.all(np.isfinite(bufs[b])):
                    raise DiffrenError(f"{plan.source.label}: upsampling produced NaN/Inf values ({b}, frame {f})")
                for k, c in enumerate(BUFFER_CHANNELS[b]):
                    ch[c] = bufs[b][..., k]
                    if b in _HALF_BUFFERS:
                        half.add(c)
            write_exr(staged / _frame_name(f), ch, half=half)
            n += 1
        if n != F:
            raise ClipError(f"{plan.source.label}: {n} frames on the second read, {F} on the first")
        meta = {"format": CLIP_FORMAT, "width": geo.out_w, "height": geo.out_h, "frames": F, "fps": clip.fps,
                "cameras": [c.to_json() for c in clip.cameras]}
        if clip.env is not None:
            write_env(staged / "env.exr", clip.env)
            meta["env"] = "env.exr"
        if clip.env_to_world is not None:
            meta["env_to_world"] = np.asarray(clip.env_to_world, float).tolist()
        meta.update(clip.meta)
        meta.update(plan.record)
        (staged / "clip.json").write_text(json.dumps(meta, indent=1))
        if png is not None:
            (staged / "preview.png").write_bytes(png)
    return out


__all__ = ("DEFAULT_MAX_FRAMES", "FITS", "IMAGE_SUFFIXES", "UPSAMPLERS", "VIDEO_SUFFIXES", "ArraySource",
           "FootageClip", "FootageSource", "Geometry", "Plan", "display", "guided_upsample", "is_footage",
           "jbf_upsample", "parse_frame_range", "plan_geometry", "read_footage", "read_footage_lr", "resize_clip",
           "undisplay", "upsample", "upsample_gbuffers", "upsample_radiance", "write_upsampled")
