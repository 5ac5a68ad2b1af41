"""The bench's inputs: eval clips read, cut to their first frames and area-resampled to a
resolution, each with its relight target (the ``.relit`` twin or its own env map)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from diffren.runtime.errors import DiffrenError


def _clips(split: Path, max_clips: int | None) -> list[Path]:
    if (split / "clip.json").is_file():
        return [split]
    from diffren.runtime.eval.evaluate import list_clips

    return list_clips(split)[: max_clips or None]


def _resize_clip(clip, frames: int | None, height: int | None):
    """(buffers, cameras, env_to_world) of the first ``frames`` frames, area-resampled to ``height``.

    Premultiplied buffers stay premultiplied (a box filter averages A·x); normals are
    renormalised to A × unit mean normal (DESIGN §3.2)."""
    import cv2

    F = clip.frames if not frames else min(frames, clip.frames)
    bufs = {k: v[:F] for k, v in clip.buffers.items()}
    cams = clip.cameras[:F] if clip.cameras is not None else None
    e2w = clip.env_to_world[:F] if clip.env_to_world is not None else None
    if height and height != clip.height:
        W = max(8, int(round(clip.width * height / clip.height)))
        interp = cv2.INTER_AREA if height < clip.height else cv2.INTER_LINEAR

        def rs(a):
            out = np.stack([cv2.resize(f, (W, height), interpolation=interp) for f in a])
            return out.reshape(out.shape[:3] + (a.shape[-1],)).astype(np.float32)

        bufs = {k: rs(v) for k, v in bufs.items()}
        if "normal" in bufs and "alpha" in bufs:
            n = bufs["normal"]
            n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
            bufs["normal"] = (n * bufs["alpha"]).astype(np.float32)
    return bufs, cams, e2w


def _load_cases(paths, frames, height):
    from diffren.runtime.io.formats import read_clip

    out = []
    for p in paths:
        clip = read_clip(p)
        clip.require("rgb", "alpha", "albedo", "normal")
        if clip.env is None:
            raise DiffrenError(f"{p}: bench clips need an env map")
        bufs, cams, e2w = _resize_clip(clip, frames, height)
        relit = Path(str(p) + ".relit")
        target = None
        if relit.is_dir():
            t = read_clip(relit)
            tb, tc, te = _resize_clip(t, frames, height)
            target = {"rgb": tb["rgb"], "alpha": tb.get("alpha", bufs["alpha"]), "env": t.env, "cameras": tc,
                      "env_to_world": te, "kind": "relit twin"}
        if target is None:
            target = {"rgb": bufs["rgb"], "alpha": bufs["alpha"], "env": clip.env, "cameras": cams,
                      "env_to_world": e2w, "kind": "own env (no .relit twin)"}
        out.append({"name": p.name, "bufs": bufs, "cams": cams, "e2w": e2w, "env": clip.env, "target": target})
    return out
