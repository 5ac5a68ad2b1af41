"""Editing on G-buffers (DESIGN §1, PAPER §4.5): material edits, object insertion, masks,
and re-encoding only the buffers an edit changed (DESIGN §5).

All functions take and return G-buffer dicts in the clip convention (DESIGN §3.2): buffer
name → float32 ``[F, H, W, C]``, premultiplied by the coverage ``alpha`` (A). numpy only.

Coverage of a dict (:func:`coverage`): its ``alpha`` if present, else ``Z > 0`` where it
has depth (§3.2: Z = 0 off surfaces), else 1 everywhere.

* :func:`edit_materials` — soft-masked change of base color / roughness / metallic:
  ``new = (1 − m)·old + m·A·value`` (the new surface value, premultiplied); pixels with
  A = 0 stay 0; other buffers are the same arrays.
* :func:`insert_object` — depth composite of an object's G-buffers into a scene's: per
  pixel the object wins where its A > 0.5 and the scene has no surface there (A ≤ 0.5 or
  Z = 0) or the object's surface depth Z/A is smaller than the scene's; a winning pixel
  takes all of the object's values (its own premultiplied buffers and A). The object's
  G-buffers must be rendered in the **scene's camera** (same frames, size, camera per
  frame) and in the **scene's depth units**. A decomposed scene has *relative* depth
  (Z ∈ [1, 2], runtime.pipeline.RELATIVE_DEPTH): pass ``depth_scale`` to map the
  object's Z into it (object Z × depth_scale is compared and written).
* masks — :func:`load_mask` (a PNG, white = edit, for every frame; or a folder of one PNG
  per frame, in name order) and :func:`mask_where` (``NAME OP VALUE`` on the clip's own
  buffers, NAME ∈ alpha, roughness, metallic, depth; OP ∈ <, <=, >, >=; surface values,
  i.e. divided by A, and only where A > 0, except for ``alpha`` itself).
* :func:`reencode_gbuffers` — a new forward condition from a previous one
  (``Renderer.encode_gbuffers``), VAE-encoding only the changed buffers with the same
  encodings (depth normalised exactly as encode_gbuffers does, over the new depth and
  coverage; a coverage change re-encodes depth, whose normalisation depends on it).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from diffren.runtime import contract
from diffren.runtime.encodings import depth_range, gbuffer_encode
from diffren.runtime.errors import DiffrenError, OptionsError
from diffren.runtime.io.formats import BUFFER_CHANNELS, GBUFFERS, Clip

#: Material buffers an edit may set, with their number of values.
MATERIAL_BUFFERS = {"albedo": 3, "roughness": 1, "metallic": 1}
#: Buffers :func:`mask_where` can test.
MASK_WHERE_BUFFERS = ("alpha", "roughness", "metallic", "depth")
_OPS = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal}
_WHERE_RE = re.compile(r"^\s*([a-z]+)\s*(<=|>=|<|>)\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$")


# --------------------------------------------------------------------------- helpers


def _dims(gb: dict, what: str) -> tuple[int, int, int]:
    """(F, H, W) shared by every buffer of ``gb`` (a clear error otherwise)."""
    shapes = {b: np.shape(v) for b, v in gb.items() if v is not None}
    if not shapes:
        raise DiffrenError(f"{what}: no buffers")
    for b, sh in shapes.items():
        if b not in BUFFER_CHANNELS:
            raise DiffrenError(f"{what}: unknown buffer '{b}'")
        if len(sh) != 4 or sh[-1] != len(BUFFER_CHANNELS[b]):
            raise DiffrenError(f"{what}: {b} has shape {sh}, expected [F, H, W, {len(BUFFER_CHANNELS[b])}]")
    dims = {sh[:3] for sh in shapes.values()}
    if len(dims) != 1:
        raise DiffrenError(f"{what}: buffers differ in size ({', '.join(f'{b} {sh[:3]}' for b, sh in shapes.items())})")
    return tuple(int(d) for d in dims.pop())


def _frames(name: str, a, dims: tuple[int, int, int]) -> np.ndarray:
    """``a`` as float32 ``[F, H, W, C]`` of the encoded clip's size, finite (as encode_gbuffers checks)."""
    a = np.asarray(a, np.float32)
    if a.shape != (*dims, len(BUFFER_CHANNELS[name])):
        raise DiffrenError(f"{name}: shape {a.shape} does not match the encoded clip "
                           f"[{dims[0]}, {dims[1]}, {dims[2]}, {len(BUFFER_CHANNELS[name])}]")
    if not np.all(np.isfinite(a)):
        raise DiffrenError(f"{name}: holds NaN/Inf values")
    return a


def coverage(gb: dict) -> np.ndarray:
    """Coverage ``[F, H, W, 1]`` of a G-buffer dict (module docstring)."""
    if gb.get("alpha") is not None:
        return np.asarray(gb["alpha"], np.float32)
    F, H, W = _dims(gb, "g-buffers")
    if gb.get("depth") is not None:
        return (np.asarray(gb["depth"]) > 0).astype(np.float32)
    return np.ones((F, H, W, 1), np.float32)


def _surface(buf: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Per-surface values of a premultiplied buffer (0 where A = 0)."""
    return np.where(a > 0, buf / np.maximum(a, 1e-6), 0.0).astype(np.float32)


def as_mask(mask, frames: int, height: int, width: int, what: str = "mask") -> np.ndarray:
    """A mask ``[F, H, W, 1]``, ``[F, H, W]``, ``[H, W, 1]`` or ``[H, W]`` in [0, 1] → float32 ``[F, H, W, 1]``."""
    m = np.asarray(mask, np.float32)
    if m.ndim == 2:
        m = m[None, ..., None]
    elif m.ndim == 3:
        m = m[None] if m.shape == (height, width, 1) else m[..., None]
    if m.ndim != 4 or m.shape[1:] != (height, width, 1) or m.shape[0] not in (1, frames):
        got = "x".join(map(str, np.shape(mask)))
        raise DiffrenError(f"{what}: shape {got} does not match the clip ({frames} frames of {width}x{height}; "
                           f"expected [F, H, W, 1] or [H, W])")
    if not np.all(np.isfinite(m)) or m.min() < 0 or m.max() > 1:
        raise DiffrenError(f"{what}: values must be finite and in [0, 1]")
    return np.ascontiguousarray(np.broadcast_to(m, (frames, height, width, 1)), np.float32)


def _material_value(name: str, value) -> np.ndarray:
    n = MATERIAL_BUFFERS[name]
    shown = "/".join(map(str, value)) if isinstance(value, (tuple, list, np.ndarray)) else str(value)
    try:
        v = np.asarray(value, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DiffrenError(f"{name}={shown}: not a number") from None
    if n == 3 and v.size == 1:
        v = np.repeat(v, 3)  # a grey base color
    if v.size != n or not np.all(np.isfinite(v)) or np.any(v < 0) or np.any(v > 1):
        raise DiffrenError(f"{name}={shown}: needs {'1 or 3 values' if n == 3 else 'one value'} in [0, 1]")
    return v.astype(np.float32)


# --------------------------------------------------------------------------- material edits


def edit_materials(gbuffers: dict, mask=None, albedo=None, roughness=None, metallic=None) -> tuple[dict, tuple]:
    """Set base color / roughness / metallic where ``mask`` (``[F, H, W, 1]`` in [0, 1]; None = everywhere).

    Returns (a new dict: the edited buffers are new arrays, the others the same arrays;
    the names of the buffers whose values changed, in GBUFFERS order). A named buffer must
    be present in ``gbuffers`` (an unknown buffer cannot be half-edited).
    """
    values = {n: _material_value(n, v) for n, v in (("albedo", albedo), ("roughness", roughness),
                                                    ("metallic", metallic)) if v is not None}
    if not values:
        raise DiffrenError("edit_materials: nothing to edit (give albedo, roughness or metallic)")
    F, H, W = _dims(gbuffers, "edit_materials")
    missing = [n for n in values if gbuffers.get(n) is None]
    if missing:
        raise DiffrenError(f"edit_materials: the G-buffers have no {missing[0]} to edit "
                           f"(they have {', '.join(b for b in gbuffers if gbuffers[b] is not None)})")
    m = np.ones((F, H, W, 1), np.float32) if mask is None else as_mask(mask, F, H, W)
    a = coverage(gbuffers)
    out, changed = dict(gbuffers), []
    for name, v in values.items():
        old = np.asarray(gbuffers[name], np.float32)
        new = ((1.0 - m) * old + m * a * v).astype(np.float32)
        if not np.array_equal(new, old):
            out[name] = new
            changed.append(name)
    return out, tuple(b for b in GBUFFERS if b in changed)


# --------------------------------------------------------------------------- object insertion


def insert_object(scene_gb: dict, obj_gb: dict, depth_scale: float = 1.0) -> tuple[dict, np.ndarray]:
    """Composite ``obj_gb`` into ``scene_gb`` by depth (module docstring).

    Both need ``depth``; the object needs ``alpha`` and every G-buffer the scene has
    (object buffers the scene lacks are ignored). Returns (the composited G-buffers, with
    ``alpha``; the object mask ``[F, H, W, 1]``, 1 where the object won).
    """
    try:
        depth_scale = float(depth_scale)
    except (TypeError, ValueError):
        raise DiffrenError(f"insert: depth_scale must be a number, got {depth_scale!r}") from None
    if not np.isfinite(depth_scale) or depth_scale <= 0:
        raise DiffrenError(f"insert: depth_scale must be a positive number, got {depth_scale}")
    sdims, odims = _dims(scene_gb, "scene g-buffers"), _dims(obj_gb, "object g-buffers")
    if sdims != odims:
        raise DiffrenError(f"insert: the object's G-buffers ({odims[0]} frames of {odims[2]}x{odims[1]}) are not in "
                           f"the scene's camera ({sdims[0]} frames of {sdims[2]}x{sdims[1]}); render the object "
                           f"with the scene's cameras and size")
    if scene_gb.get("depth") is None:
        raise DiffrenError("insert: the scene has no depth (Z) to composite against")
    for b in ("depth", "alpha"):
        if obj_gb.get(b) is None:
            raise DiffrenError(f"insert: the object has no {b} ({','.join(BUFFER_CHANNELS[b])}); "
                               f"insertion needs its depth and coverage")
    present = [b for b in GBUFFERS if scene_gb.get(b) is not None]
    lacking = [b for b in present if obj_gb.get(b) is None]
    if lacking:
        raise DiffrenError(f"insert: the object has no {lacking[0]} ({','.join(BUFFER_CHANNELS[lacking[0]])}) "
                           f"but the scene has; give the object every G-buffer of the scene")
    sa, oa = coverage(scene_gb), np.asarray(obj_gb["alpha"], np.float32)
    oz = np.asarray(obj_gb["depth"], np.float32) * np.float32(depth_scale)
    sz_surf, oz_surf = _surface(np.asarray(scene_gb["depth"], np.float32), sa), _surface(oz, oa)
    scene_empty = (sa <= 0.5) | (sz_surf <= 0)
    wins = (oa > 0.5) & (oz_surf > 0) & (scene_empty | (oz_surf < sz_surf))  # [F, H, W, 1]
    out = dict(scene_gb)
    for b in present:
        src = oz if b == "depth" else np.asarray(obj_gb[b], np.float32)
        out[b] = np.where(wins, src, np.asarray(scene_gb[b], np.float32)).astype(np.float32)
    out["alpha"] = np.where(wins, oa, sa).astype(np.float32)
    return out, wins.astype(np.float32)


def changed_buffers(before: dict, after: dict) -> tuple[str, ...]:
    """Names (GBUFFERS order, then ``alpha``) of buffers whose values differ between two dicts."""
    names = [*GBUFFERS, "alpha"]
    out = []
    for b in names:
        x, y = before.get(b), after.get(b)
        if (x is None) != (y is None) or (x is not None and not np.array_equal(x, y)):
            out.append(b)
    return tuple(out)


# --------------------------------------------------------------------------- masks


def _read_mask_png(path: Path, height: int, width: int) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if img is None:
        raise DiffrenError(f"{path}: not a readable PNG mask")
    if img.ndim == 3:  # colour: grey = mean of the colour channels (an alpha channel is ignored)
        img = img[..., :3].astype(np.float64).mean(axis=-1)
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(np.dtype(img.dtype), 1.0)
    m = np.asarray(img, np.float64) / scale
    if m.shape != (height, width):
        raise DiffrenError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, the clip is {width}x{height}")
    if not np.all(np.isfinite(m)):
        raise DiffrenError(f"{path}: mask holds NaN/Inf values")
    return np.clip(m, 0.0, 1.0).astype(np.float32)


def load_mask(path, frames: int, height: int, width: int) -> np.ndarray:
    """A mask ``[F, H, W, 1]`` from a PNG (white = edit; the same for every frame) or a folder
    of ``frames`` PNGs (one per frame, in name order). 8- or 16-bit, grey or colour."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".png" and not p.name.startswith("."))
        if len(files) != frames:
            raise DiffrenError(f"{path}: mask folder holds {len(files)} PNGs, the clip has {frames} frames")
        return np.stack([_read_mask_png(p, height, width) for p in files])[..., None]
    if not path.exists():
        raise DiffrenError(f"{path}: mask not found")
    m = _read_mask_png(path, height, width)
    return np.ascontiguousarray(np.broadcast_to(m[None, ..., None], (frames, height, width, 1)))


def parse_where(expr: str) -> tuple[str, str, float]:
    """``"metallic>0.5"`` → ("metallic", ">", 0.5); a clear error for anything else."""
    m = _WHERE_RE.match(str(expr))
    if not m or m.group(1) not in MASK_WHERE_BUFFERS:
        raise DiffrenError(f"mask expression '{expr}': expected NAME OP VALUE with NAME one of "
                           f"{', '.join(MASK_WHERE_BUFFERS)} and OP one of <, <=, >, >= (e.g. metallic>0.5)")
    return m.group(1), m.group(2), float(m.group(3))


def mask_where(gbuffers: dict, expr: str) -> np.ndarray:
    """A binary mask ``[F, H, W, 1]`` where ``expr`` (:func:`parse_where`) holds on the buffers."""
    name, op, value = parse_where(expr)
    a = coverage(gbuffers)
    if name == "alpha":
        return _OPS[op](a, value).astype(np.float32)
    if gbuffers.get(name) is None:
        raise DiffrenError(f"mask expression '{expr}': the G-buffers have no {name}")
    surf = _surface(np.asarray(gbuffers[name], np.float32), a)
    return ((a > 0) & _OPS[op](surf, value)).astype(np.float32)


# --------------------------------------------------------------------------- re-encoding


def reencode_gbuffers(renderer, gbuffer_cond: tuple, gbuffers: dict, changed: Iterable[str]) -> tuple:
    """The forward condition of ``gbuffers`` from ``gbuffer_cond`` (Renderer.encode_gbuffers of
    the G-buffers before the edit), re-encoding only the ``changed`` buffers.

    The same encodings as encode_gbuffers (gbuffer_encode; depth normalised by
    depth_range over the new depth and coverage, so the result equals a full
    encode_gbuffers of ``gbuffers``); a changed ``alpha`` re-encodes depth too. A changed
    buffer that is absent from ``gbuffers`` gets zeros and mask 0. Unchanged buffers keep
    their latents; the previous condition is not modified.
    """
    from diffren.runtime.diffusion.windows import pad_frames

    cond0, pads, (F, H, W) = gbuffer_cond
    changed = set(changed)
    unknown = changed - set(GBUFFERS) - {"alpha"}
    if unknown:
        raise DiffrenError(f"reencode: unknown buffer '{sorted(unknown)[0]}'; G-buffers are {', '.join(GBUFFERS)}")
    if "alpha" in changed and gbuffers.get("depth") is not None:
        changed.add("depth")  # depth's normalisation (depth_range) depends on the coverage
    todo = [b for b in GBUFFERS if b in changed]
    alpha = gbuffers.get("alpha")
    if alpha is not None:
        alpha = _frames("alpha", alpha, (F, H, W))
    cond = np.array(cond0, np.float32, copy=True)
    C = contract.LATENT_CHANNELS
    m = renderer.bundle.pad_multiple
    if not any(gbuffers.get(b) is not None for b in GBUFFERS):
        raise DiffrenError(f"render needs at least one G-buffer ({', '.join(GBUFFERS)})")
    for b in todo:
        k = GBUFFERS.index(b)
        sl = slice(k * (C + 1), k * (C + 1) + C)
        if gbuffers.get(b) is None:
            cond[0, :, sl] = 0.0
            cond[0, :, k * (C + 1) + C] = 0.0
            continue
        arr = _frames(b, gbuffers[b], (F, H, W))
        nf = depth_range(arr, alpha) if b == "depth" else None
        lat = np.concatenate([renderer.encode_images(pad_frames(gbuffer_encode(
                                  b, arr[i:i + renderer.batch], nf,
                                  alpha[i:i + renderer.batch] if (b == "depth" and alpha is not None) else None), m)[0])
                              for i in range(0, F, renderer.batch)], axis=0)  # [F, 4, h, w]
        cond[0, :, sl] = lat
        cond[0, :, k * (C + 1) + C] = 1.0
    return cond, pads, (F, H, W)


# --------------------------------------------------------------------------- the edit pipeline


@dataclass(frozen=True)
class EditOptions:
    """What ``diffren edit`` changes, validated when made: new ``albedo`` (R/G/B or one value),
    ``roughness``, ``metallic`` where ``mask`` (a PNG or a folder of one PNG per frame) or
    ``mask_where`` (:func:`parse_where`) says (everywhere without either); ``insert`` an object clip
    (its Z × ``depth_scale``); ``decompose_all``: estimate every G-buffer even where the clip has it."""

    albedo: tuple | None = None
    roughness: float | None = None
    metallic: float | None = None
    mask: Path | None = None
    mask_where: str | None = None
    insert: Path | None = None
    depth_scale: float = 1.0
    decompose_all: bool = False

    def __post_init__(self):
        if not self.materials and self.insert is None:
            raise OptionsError("diffren edit: nothing to edit; give --albedo, --roughness, --metallic and/or --insert")
        if (self.mask is not None or self.mask_where) and not self.materials:
            raise OptionsError("diffren edit: --mask/--mask-where select where materials change; "
                               "give --albedo, --roughness or --metallic")
        if self.mask is not None and self.mask_where:
            raise OptionsError("diffren edit: give --mask or --mask-where, not both")
        if self.mask_where:
            parse_where(self.mask_where)
        for name, value in self.materials.items():
            _material_value(name, value)
        if not (np.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise OptionsError(f"diffren edit: --depth-scale must be a positive number, got {self.depth_scale}")

    @property
    def materials(self) -> dict:
        """The material edits asked for, buffer → value."""
        return {k: v for k, v in (("albedo", self.albedo), ("roughness", self.roughness),
                                  ("metallic", self.metallic)) if v is not None}

    def record(self) -> dict:
        """The edit as clip.json records it."""
        return {"materials": {k: list(v) if isinstance(v, tuple) else v for k, v in self.materials.items()},
                "mask": str(self.mask) if self.mask is not None else self.mask_where,
                "insert": str(self.insert) if self.insert is not None else None,
                "depth_scale": self.depth_scale if self.insert is not None else None}


@dataclass(frozen=True)
class EditJob:
    """``diffren edit``: the scene (``input``), the light (``light.env``; None: the clip's own), the edit,
    the decomposition of the buffers the scene lacks (its ``buffers`` are chosen per clip) and the render."""

    input: object
    light: object
    edit: EditOptions
    decompose: object
    render: object

    def __post_init__(self):
        from diffren.runtime.io.footage import is_footage
        from diffren.runtime.pipelines.clips import check_source_env

        if self.edit.insert is not None and is_footage(self.input.clip):
            raise OptionsError(f"diffren edit: --insert needs a clip directory scene (an object in its camera and "
                               f"size); {self.input.clip} is footage: decompose it first and insert into that clip")
        check_source_env("edit", self.input, self.decompose.albedo_gain)

    @property
    def inputs(self) -> list:
        """The files it reads (an output must not overwrite them)."""
        return [self.input.clip] + [p for p in (self.edit.insert, self.edit.mask, self.light.env) if p is not None]


def edit_clip(renderer, job: EditJob, say=None):
    """Decompose what the clip lacks, insert / edit the G-buffers, render before and after under one light
    (the env features and the unedited condition encoded once; the edited condition re-encodes only the
    buffers the edit changed) → a :class:`~runtime.pipelines.clips.ClipOutput`."""
    from diffren.runtime.io.inputs import read_input
    from diffren.runtime.pipelines.clips import ClipOutput, _check_finite, _notes

    notes, add = _notes(say)
    n0 = len(renderer.timings)
    gain = job.decompose.albedo_gain
    # 1. read the scene (footage at the models' size; its own env map where it is the light or the gain's)
    clip = read_input(job.input, renderer, need_env=job.light.env is None or gain != "none", command="edit", say=add)
    # 2. the light: --env or the clip's own, rotated
    env, e2w = _edit_light(job, clip, add)
    # 3. the mask and the inserted object, at the scene's size
    mask, obj = _edit_mask(job, clip), _edit_object(job, clip)
    # 4. the buffers the clip lacks (all of them with decompose_all), estimated
    gb, estimate, records = _estimate_missing(renderer, job, clip, add)
    # 5. the edit: the object inserted by depth, the materials changed where the mask says
    before = dict(gb)
    edited, mask, obj_mask = _apply_edit(job.edit, gb, mask, obj)
    changed = changed_buffers(before, edited)
    # 6. render before and after under one light
    rgb0, rgb1 = _render_before_after(renderer, job, clip, before, edited, changed, env, e2w)
    _check_finite(job.input.clip, rgb0, rgb1)
    # 7. the result and its provenance
    prov = _edit_provenance(renderer, job, estimate, changed, records)
    out = Clip({"rgb": rgb1, **{b: v for b, v in edited.items() if v is not None}}, clip.cameras, clip.fps,
               env=env, env_to_world=e2w, meta={"diffren": prov})
    rows = _edit_rows(clip, before, edited, changed, rgb0, rgb1, mask, obj_mask)
    o = job.render
    return ClipOutput("edit", clip, out, rows, list(renderer.timings[n0:]),
                      f"(changed {', '.join(changed) or 'nothing'}; {clip.frames} frames, {o.sampler} × {o.steps})",
                      records, notes)


def _edit_light(job: EditJob, clip, say) -> tuple:
    from diffren.runtime.errors import ClipError
    from diffren.runtime.io.footage import is_footage

    if job.light.env is not None:
        env = job.light.read(say=say)
    elif clip.env is None:
        what = "footage has no env map" if is_footage(job.input.clip) else "the clip has no env map (clip.json 'env')"
        raise ClipError(f"{job.input.clip}: {what}; give --env ENV")
    else:
        env = job.light.expose(clip.env)
    return env, job.light.env_to_world(clip)


def _edit_mask(job: EditJob, clip) -> np.ndarray | None:
    """``--mask`` at the scene's size: a mask of the input's size resized like the frames (checked before any
    model runs)."""
    if job.edit.mask is None:
        return None
    plan = getattr(clip, "plan", None)
    if plan is not None:
        g = plan.geometry
        return np.stack([g.to_work(m) for m in load_mask(job.edit.mask, clip.frames, g.in_h, g.in_w)])
    return load_mask(job.edit.mask, clip.frames, clip.height, clip.width)


def _edit_object(job: EditJob, clip) -> dict | None:
    if job.edit.insert is None:
        return None
    from diffren.runtime.errors import ClipError
    from diffren.runtime.io.inputs import read_clip_dir

    obj_clip = read_clip_dir(job.edit.insert)
    if (obj_clip.frames, obj_clip.height, obj_clip.width) != (clip.frames, clip.height, clip.width):
        raise ClipError(f"{job.edit.insert}: {obj_clip.frames} frames of {obj_clip.width}x{obj_clip.height}, the "
                        f"scene is {clip.frames} frames of {clip.width}x{clip.height}; the object must be in the "
                        f"scene's camera")
    return {b: obj_clip.buffers[b] for b in (*GBUFFERS, "alpha") if b in obj_clip.buffers}


def _estimate_missing(renderer, job: EditJob, clip, say) -> tuple[dict, list, dict]:
    """(the scene's G-buffers with those it lacks estimated, the estimated names, the post-stages' records).
    The albedo gain corrects an estimated albedo against estimated normals: the clip's own stay as given."""
    from diffren.runtime.pipelines.clips import source_light, with_buffers

    gb = {b: clip.buffers[b] for b in (*GBUFFERS, "alpha") if b in clip.buffers}
    estimate = list(GBUFFERS) if job.edit.decompose_all else [b for b in GBUFFERS if b not in gb]
    corrects = {"albedo", "normal"} <= set(estimate)
    mode = job.decompose.albedo_gain
    if mode == "env" and not corrects:
        raise OptionsError(f"diffren edit: --albedo-gain env corrects an estimated albedo; {job.input.clip} has its "
                           f"own albedo or normals (add --decompose to estimate them)")
    if not estimate:
        return gb, estimate, {}
    clip.require("rgb")
    mode = mode if corrects else "none"
    light = source_light("edit", job.input, clip, mode, job.light, say) if corrects else None
    dec = renderer.run_decompose(clip.buffers["rgb"], with_buffers(job.decompose, estimate, mode),
                                 alpha=gb.get("alpha"), cameras=clip.cameras, light=light)
    gb.update(dec.buffers)
    return gb, estimate, dec.records_json()


def _apply_edit(edit: EditOptions, gb: dict, mask, obj) -> tuple:
    """(the edited G-buffers, the mask used, the inserted object's mask or None)."""
    edited, obj_mask = gb, None
    try:
        if obj is not None:
            edited, obj_mask = insert_object(edited, obj, edit.depth_scale)
        if edit.materials:
            if edit.mask_where:
                mask = mask_where(edited, edit.mask_where)
            edited, _ = edit_materials(edited, mask, **edit.materials)
    except DiffrenError as e:
        raise DiffrenError(f"diffren edit: {e}") from None
    return edited, mask, obj_mask


def _render_before_after(renderer, job: EditJob, clip, before: dict, edited: dict, changed, env, e2w) -> tuple:
    cond0 = renderer.encode_gbuffers(before)
    cond1 = reencode_gbuffers(renderer, cond0, edited, changed)
    pads = cond0[1]
    feats = renderer.encode_env(env, clip.height + pads[0] + pads[1], clip.width + pads[2] + pads[3],
                                clip.cameras, e2w, frames=clip.frames)
    o = job.render
    rgb0 = renderer.run_render(before, env, o, cameras=clip.cameras, env_to_world=e2w, gbuffer_cond=cond0,
                               env_features=feats).rgb
    rgb1 = renderer.run_render(edited, env, o, cameras=clip.cameras, env_to_world=e2w, gbuffer_cond=cond1,
                               env_features=feats).rgb
    return rgb0, rgb1


def _edit_provenance(renderer, job: EditJob, estimate: list, changed, records: dict) -> dict:
    from diffren.runtime.models.gbuffer_decoders import RELATIVE_DEPTH
    from diffren.runtime.pipelines.clips import RELATIVE_DEPTH_NOTE

    o = job.render
    prov = renderer.provenance("edit", o.sampler, o.steps, o.seed, env_source=str(job.light.env or "clip"),
                               estimated=estimate, det=job.decompose.det if estimate else None,
                               changed=list(changed), **job.edit.record(), **job.light.record())
    for key, v in records.items():  # the decomposition's post-stages, as decompose records them
        prov["material_head" if key == "materials" else key] = v  # ("materials" here is the edit)
    if "depth" in estimate:
        prov["depth"] = RELATIVE_DEPTH_NOTE % RELATIVE_DEPTH
    return prov


def _edit_rows(clip, before, edited, changed, rgb0, rgb1, mask, obj_mask) -> list:
    from diffren.runtime.outputs.preview import buffer_rows

    rows = [("input", "rgb", clip.buffers["rgb"])] if "rgb" in clip.buffers else []
    rows += [("before", "rgb", rgb0)] + buffer_rows({b: before[b] for b in changed if b in before}, "before: ")
    if mask is not None:
        rows.append(("mask", "alpha", mask))
    if obj_mask is not None:
        rows.append(("object mask", "alpha", obj_mask))
    return rows + buffer_rows({b: edited[b] for b in changed if b in edited}, "after: ") + [("after", "rgb", rgb1)]


__all__ = ("MATERIAL_BUFFERS", "MASK_WHERE_BUFFERS", "EditJob", "EditOptions", "coverage", "as_mask",
           "edit_clip", "edit_materials", "insert_object", "changed_buffers", "load_mask", "parse_where",
           "mask_where", "reencode_gbuffers")
