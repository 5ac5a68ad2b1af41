"""Writing a command's output directory: the result clip, its contact sheet and previews, atomically.

Nothing of the user's is deleted: :func:`check_output` refuses, before any work, an ``--out`` that
would overwrite or nest with an input, an existing file, and an existing directory that is not
empty, unless ``overwrite`` is given and it is an earlier output of diffren (clip.json, or demo.json
for the demo); an empty one is used as it is. The output is assembled in a temporary sibling and
renamed into place at the end (runtime/io/formats.py ``staged_output``): a failure leaves nothing.
Footage and resized clips are written by the streamed writer that upsamples every result frame to the
input's resolution (runtime/io/footage.py ``write_upsampled``).
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from diffren.runtime.errors import DiffrenError, OptionsError

PREVIEWS = ("png", "mp4", "none")


@dataclass(frozen=True)
class OutputOptions:
    """Where and what a command writes: ``out`` (a directory), ``preview`` (png: the contact sheet
    preview.png; mp4: also the videos of runtime/outputs/previews.py; none), ``exr`` (the frame_*.exr),
    ``report`` (index.html, runtime/outputs/gallery.py), ``overwrite`` (replace an earlier output)."""

    out: Path
    preview: str = "png"
    exr: bool = True
    report: bool = False
    overwrite: bool = False

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        if self.preview not in PREVIEWS:
            raise OptionsError(f"preview must be one of {', '.join(PREVIEWS)}, got '{self.preview}'")
        if not self.exr and self.preview == "none":
            raise OptionsError("--no-exr with --preview none would write nothing; give --preview mp4 or png")


def check_output(out: Path, inputs=(), overwrite: bool = False, marker: str = "clip.json") -> Path:
    """Refuse, before any work, an output path that would overwrite or nest with one of ``inputs``, an
    existing file, a non-empty directory (without ``overwrite``; with it, one that is not an earlier
    output: no ``marker`` file in it), or a location where nothing can be written (probed with a
    temporary directory, removed)."""
    out = Path(out)
    out_r = out.resolve()
    for i in inputs:
        i_r = Path(i).resolve()
        if out_r == i_r or i_r in out_r.parents or out_r in i_r.parents:
            raise OptionsError(f"{out}: output would overwrite or nest with the input {i}")
    if out_r.exists():
        if not out_r.is_dir():
            raise OptionsError(f"{out}: exists and is not a directory; refusing to replace it")
        if any(out_r.iterdir()):
            if not overwrite:
                raise OptionsError(f"{out}: the directory exists and is not empty; refusing to replace it (give "
                                   f"--overwrite to replace an earlier output there, or another --out)")
            if not (out_r / marker).is_file():
                raise OptionsError(f"{out}: exists and is not an earlier diffren output (no {marker}); refusing "
                                   f"to replace it, even with --overwrite")
    if out_r.name in ("", ".", ".."):
        raise OptionsError(f"{out}: not a usable output directory name")
    anc = out_r.parent
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise DiffrenError(f"{out}: cannot write output here ({anc} is not a directory)")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".diffren-probe-", dir=anc))
    except OSError as e:
        raise DiffrenError(f"{out}: cannot write output here ({anc}: {e.strerror or e})") from None
    return out


def write_output(output, options: OutputOptions) -> Path:
    """Write a pipeline's :class:`~runtime.pipelines.clips.ClipOutput` to ``options.out``: its result clip
    (upsampled to the input's resolution where its source has a plan), the contact sheet of its rows,
    the previews, and with ``report`` index.html (the output's timings, clip.json's settings)."""
    write_result(options.out, output.source, output.clip, output.rows, preview=options.preview, exr=options.exr)
    if options.report:
        from diffren.runtime.outputs.gallery import write_report

        write_report(options.out, output.command, output.timings)
    return options.out


def write_result(out: Path, in_clip, out_clip, sheet_rows, preview: str = "png", exr: bool = True) -> None:
    """:func:`write_outputs`, or — for footage and resized clips — the streamed writer that upsamples every
    result frame to the input's resolution (runtime/io/footage.py), with the source and resize records
    in clip.json."""
    from diffren.runtime.io.footage import FootageClip, write_upsampled

    if not isinstance(in_clip, FootageClip):
        if "frames_selected" in in_clip.meta:  # --frames / --max-frames on a clip directory
            out_clip.meta["frames_selected"] = in_clip.meta["frames_selected"]
        return write_outputs(out, out_clip, sheet_rows, preview=preview, exr=exr)
    for k in ("source", "resize", "frames_selected"):
        if k in in_clip.meta:
            out_clip.meta[k] = in_clip.meta[k]
    if in_clip.plan is None:
        return write_outputs(out, out_clip, sheet_rows, preview=preview, exr=exr)
    from diffren.runtime.outputs.preview import contact_sheet, encode_png

    out_clip.meta["resize"] = {**in_clip.plan.record.get("resize", {}),
                               "preview": "preview.png shows the frames at the models' resolution"}
    in_clip.plan.record["resize"] = out_clip.meta["resize"]
    png = encode_png(contact_sheet(sheet_rows)) if preview != "none" else None  # before anything touches the disk
    if preview != "mp4" and exr:
        return write_upsampled(out, out_clip, in_clip.plan, png)
    mark_outputs(out_clip.meta, preview, exr, "previews show the frames at the models' resolution")
    staged_write(out, lambda target: write_upsampled(target, out_clip, in_clip.plan), png, sheet_rows, preview,
                 exr, out_clip.fps, note="frames at the models' resolution (the EXR frames are at the input's)")


def write_outputs(out: Path, clip, sheet_rows, preview: str = "png", exr: bool = True) -> None:
    """Write the clip and its contact sheet ``preview.png`` atomically: both are assembled in a
    temporary sibling directory, which then replaces ``out``; on failure nothing is left
    (not even parent directories this call created). ``preview`` mp4 adds the videos of
    runtime/previews.py, none drops preview.png; ``exr`` False drops the frame_*.exr."""
    from diffren.runtime.io.formats import write_clip
    from diffren.runtime.outputs.preview import contact_sheet, encode_png

    png = encode_png(contact_sheet(sheet_rows)) if preview != "none" else None  # before anything touches the disk
    mark_outputs(clip.meta, preview, exr)
    staged_write(out, lambda target: write_clip(target, clip), png, sheet_rows, preview, exr, clip.fps)


def mark_outputs(meta: dict, preview: str, exr: bool, note: str | None = None) -> None:
    """Record --preview mp4 / --no-exr in clip.json (nothing for the default png with EXR frames)."""
    if preview == "mp4":
        meta.setdefault("diffren", {})["previews"] = "previews.json" + (f" ({note})" if note else "")
    if not exr:
        meta.setdefault("diffren", {})["exr_frames"] = ("not written (--no-exr): previews only; this is not a "
                                                        "readable clip directory")


def staged_write(out: Path, fill, png: bytes | None, sheet_rows, preview: str, exr: bool, fps: float,
                 note: str | None = None) -> None:
    """Assemble an output in a temporary sibling (``fill(target)`` writes the clip directory at
    ``target``), add the previews, then rename it over ``out``; on failure nothing is left
    (runtime/formats.py :func:`staged_output`)."""
    from diffren.runtime.io import formats

    with formats.staged_output(out) as target:
        staged = Path(fill(target))
        if png is not None:
            formats.atomic_write_bytes(staged / "preview.png", png)
        if preview == "mp4":
            from diffren.runtime.outputs.previews import write_previews

            write_previews(staged, sheet_rows, fps, note=note)
        if not exr:
            from diffren.runtime.outputs.previews import drop_exr

            drop_exr(staged)


__all__ = ("OutputOptions", "PREVIEWS", "check_output", "mark_outputs", "staged_write", "write_output",
           "write_outputs", "write_result")
