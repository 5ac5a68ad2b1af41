"""What a command reads: a clip directory or footage, at the size the models run at.

The pre-processing of every clip pipeline (runtime/pipelines/clips.py, edit.py). CLIP is one of
:data:`ACCEPTED`: a clip directory (a folder with clip.json), a video, a folder or glob of image
frames, or one image (runtime/io/footage.py). Footage is read at the models' size, one
full-resolution frame at a time, and the returned :class:`~runtime.io.footage.FootageClip` carries
the plan that brings results back to the input's resolution; a clip directory is resized the same
way where ``--work-res`` asks for it (``auto``: a short side over the bundle's training size). The
memory guard (``renderer.check_size``) runs on the size the models will see, before any frame is read.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from diffren.runtime.errors import ClipError, DiffrenError, OptionsError
from diffren.runtime.io.footage import (DEFAULT_MAX_FRAMES, FITS, IMAGE_SUFFIXES, UPSAMPLERS, VIDEO_SUFFIXES,
                                        FootageSource, is_footage, plan_geometry, read_footage_lr,
                                        resize_clip)
from diffren.runtime.io.formats import c_output_muted, read_clip

#: What CLIP may be (the message of a path that is none of them).
ACCEPTED = (f"a clip directory (a folder with clip.json), a video ({' '.join(VIDEO_SUFFIXES)}), a folder or "
            f"glob of image frames ({' '.join(IMAGE_SUFFIXES)}), or one image")
#: What a command reading G-buffers (render) accepts.
ACCEPTED_GBUFFERS = "a clip directory with G-buffers (a folder with clip.json, e.g. the output of diffren decompose)"
TRANSFERS = ("srgb", "linear")


@dataclass(frozen=True)
class InputOptions:
    """Where a command's input is and how it is read, validated when made.

    ``clip``: the CLIP path (:data:`ACCEPTED`); ``frames``: (start, stop or None, step) of the source;
    ``max_frames``: the first N selected; ``transfer``: how 8/16-bit or float values map to linear light
    (None: by bit depth); ``exposure``: EV applied to the linear input; ``work_res``: the short side the
    models run at ("auto", "native" or pixels); ``fit``: pad | crop; ``upsample``: how results go back to
    the input's resolution (runtime/io/footage.py); ``source_env``: the light the frames were captured
    under (``--source-env``, for the albedo gain)."""

    clip: Path
    frames: tuple | None = None
    max_frames: int | None = None
    transfer: str | None = None
    exposure: float = 0.0
    work_res: object = "auto"
    fit: str = "pad"
    upsample: str = "jbu"
    source_env: Path | None = None

    def __post_init__(self):
        object.__setattr__(self, "clip", Path(self.clip))
        for name, value, choices in (("fit", self.fit, FITS), ("upsample", self.upsample, UPSAMPLERS),
                                     ("input transfer", self.transfer, (None, *TRANSFERS))):
            if value not in choices:
                raise OptionsError(f"{name} must be one of {', '.join(c for c in choices if c)}, got '{value}'")
        if self.work_res not in ("auto", "native") and not (isinstance(self.work_res, int)
                                                              and 16 <= self.work_res <= 2048):
            raise OptionsError(f"work resolution must be auto, native or a short side of 16 to 2048 pixels, "
                               f"got '{self.work_res}'")
        if self.max_frames is not None and int(self.max_frames) < 1:
            raise OptionsError(f"max frames must be ≥ 1, got {self.max_frames}")
        if not np.isfinite(self.exposure) or abs(self.exposure) > 64:
            raise OptionsError(f"exposure must be a number of stops in [-64, 64], got {self.exposure}")


def check_clip_path(path, gbuffers: bool = False) -> None:
    """A CLIP that cannot be read, refused with what is accepted: a missing path, a file that is neither a
    video nor an image, a folder with neither clip.json nor frames (``gbuffers``: render's wording)."""
    p = Path(path)
    accepted = ACCEPTED_GBUFFERS if gbuffers else ACCEPTED
    if p.is_dir():
        if not (p / "clip.json").exists() and not is_footage(p):
            raise ClipError(f"{p}: no frames found (the folder holds no clip.json and no image frames); "
                            f"CLIP must be {accepted}")
    elif not p.exists() and not is_footage(p):
        raise ClipError(f"{p}: not found (not a clip directory, nor footage); CLIP must be {accepted}")
    elif p.is_file() and not is_footage(p):
        raise ClipError(f"{p}: not a clip directory, a video or an image; CLIP must be {accepted}")


def check_clip_size(renderer, path: Path) -> None:
    """The memory guard on clip.json's declared size, before any frame is read (a clip.json that cannot
    be read here is left to read_clip, which names the problem). Footage is checked by
    :func:`read_input` at the size the models will see, before its frames are read."""
    if renderer is None or is_footage(path):
        return
    try:
        meta = json.loads((Path(path) / "clip.json").read_text())
        frames, height, width = int(meta["frames"]), int(meta["height"]), int(meta["width"])
    except Exception:
        return
    if frames >= 1 and height >= 1 and width >= 1:
        try:
            renderer.check_size(frames, height, width)
        except DiffrenError as e:
            raise DiffrenError(f"{path}: {e}") from None


def read_clip_dir(path: Path, load_env: bool = False):
    """:func:`runtime.io.formats.read_clip`, with what C libraries print muted (on a corrupt file the
    OpenEXR core prints to fd 2 and its binding to fd 1, next to the one-line error the reader raises)."""
    try:
        with c_output_muted():
            return read_clip(path, load_env=load_env)
    except (TypeError, ValueError, AttributeError, OverflowError) as e:
        # read_clip does not yet type-check every clip.json value (tests/test_runtime_fuzz.py's
        # xfail lists them); until it does, such a value is still one clear line here
        raise ClipError(f"{Path(path) / 'clip.json'}: malformed value ({type(e).__name__}: {e})") from None


def read_input(options: InputOptions, renderer=None, *, need_env: bool = False, footage: bool = True,
               resize: bool = False, command: str = "render", say: Callable[[str], None] | None = None):
    """The input of ``options`` at the models' size: a clip directory (``frames`` / ``max_frames`` select
    its frames too; with ``resize`` resized like footage where ``work_res`` asks for it) or, where
    ``footage``, footage (else refused: ``command`` takes G-buffers). ``renderer``: the size guard and
    the bundle's sizes; ``need_env``: read the clip's own env map; ``say(line)``: the notes of reading."""
    path = options.clip
    check_clip_path(path, gbuffers=not footage)
    check_clip_size(renderer, path)
    if is_footage(path):
        if not footage:
            raise OptionsError(f"diffren {command}: {path} is footage (a video or image frames), which has no "
                               f"G-buffers; {command} takes a clip directory with G-buffers: run 'diffren "
                               f"decompose {path} --out GB' first, or use 'diffren relight'")
        return _read_footage(options, renderer, say)
    clip = select_frames(read_clip_dir(path, load_env=need_env), options)
    if resize and renderer is not None and "rgb" in clip.buffers:
        short = work_short_side(options, renderer, footage=False, height=clip.height, width=clip.width)
        if short is not None:
            geo = plan_geometry(clip.height, clip.width, short, renderer.bundle.pad_multiple, options.fit)
            if geo.resized or geo.fit == "crop":
                _check_work_size(renderer, path, clip.frames, geo)
                clip = resize_clip(clip, geo, options.upsample)
    return clip


def work_short_side(options: InputOptions, renderer, footage: bool, height: int = 0, width: int = 0):
    """Short side the models run at (None: as given), from ``work_res`` and the bundle's training size."""
    wr = options.work_res
    if wr == "native":
        return None
    if isinstance(wr, int):
        return wr
    try:
        train = int(min(renderer.bundle.manifest.get("train_resolution") or (128, 128)))
    except (TypeError, ValueError):
        train = 128
    if footage:
        return train
    # a clip directory larger than the training size runs at it too (results/work_res.md: 12 held-out
    # scenes at 192² decomposed natively give normals 13.2° and relight at 21.1 dB, at 128² 9.7° and 21.8 dB)
    return train if min(height, width) > train else None


def select_frames(clip, options: InputOptions):
    """``frames`` / ``max_frames`` on a clip directory (buffers, cameras, env_to_world), recorded in its meta."""
    rng, mx = options.frames, options.max_frames
    if rng is None and mx is None:
        clip.meta.pop("frames_selected", None)  # an earlier output's record, not this selection
        return clip
    start, stop, step = rng or (0, None, 1)
    idx = list(range(start, clip.frames if stop is None else min(stop, clip.frames), step))[:mx]
    if not idx:
        raise ClipError(f"{clip.path}: --frames selects no frame of the {clip.frames} there")
    clip.buffers = {b: np.ascontiguousarray(v[idx]) for b, v in clip.buffers.items()}
    clip.cameras = [clip.cameras[i] for i in idx]
    if clip.env_to_world is not None:
        clip.env_to_world = np.asarray(clip.env_to_world)[idx]
    clip.meta = {**clip.meta, "frames_selected": {"start": start, "stop": stop, "step": step, "max_frames": mx,
                                                  "count": len(idx)}}
    return clip


def _check_work_size(renderer, path: Path, frames: int, geo) -> None:
    try:
        renderer.check_size(frames, geo.work_h, geo.work_w)
    except DiffrenError as e:
        raise DiffrenError(f"{path}: {e}") from None


def _read_footage(options: InputOptions, renderer, say=None):
    path = options.clip
    if renderer is None:
        raise OptionsError(f"{path}: footage needs a model bundle")
    src = FootageSource(path, frames=options.frames, max_frames=options.max_frames, transfer=options.transfer,
                        exposure=options.exposure, mute=c_output_muted)
    short = work_short_side(options, renderer, footage=True)
    geo = plan_geometry(src.height, src.width, short, renderer.bundle.pad_multiple, options.fit)
    frames = len(src.indices) if src.indices is not None else (options.max_frames or DEFAULT_MAX_FRAMES)
    _check_work_size(renderer, path, frames, geo)
    clip = read_footage_lr(src, geo, options.upsample)
    for note in src.notes:
        if say is not None:
            say(f"note: {path}: {note}")
    return clip


__all__ = ("ACCEPTED", "InputOptions", "check_clip_path", "check_clip_size", "read_clip_dir", "read_input",
           "select_frames", "work_short_side")
