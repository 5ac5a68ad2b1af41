"""The commands' pipelines on clips: ``decompose``, ``render``, ``relight`` (``edit``: runtime/pipelines/edit.py).

Each takes a :class:`~diffren.runtime.pipelines.renderer.Renderer` and a job (the command's options, one
frozen dataclass per command, validated when made) and returns a :class:`ClipOutput`: the result clip
at the models' size with clip.json's provenance and the post-stages' records in its meta, the input
it came from (whose plan brings the result back to the input's resolution), the contact sheet's rows,
the call's timings and the line the command prints. Writing it is runtime/outputs/write.py's
``write_output``; the CLI (runtime/cli.py) parses, builds the job, calls one pipeline and writes its
output.

    renderer = Renderer(load_bundle())
    job = RelightJob(InputOptions("shot.mp4"), LightOptions(Path("studio.exr"), rotate=(90, 0)),
                     RelightOptions(DecomposeOptions(det=True, albedo_gain="auto"), RenderOptions(steps=4)))
    write_output(relight_clip(renderer, job), OutputOptions(Path("relit")))
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from diffren.runtime.errors import ClipError, DiffrenError, OptionsError
from diffren.runtime.io.formats import GBUFFERS, Clip
from diffren.runtime.io.inputs import InputOptions, read_input
from diffren.runtime.pipelines.decompose import DecomposeOptions
from diffren.runtime.pipelines.relight import RelightOptions
from diffren.runtime.pipelines.render import RenderOptions
from diffren.runtime.shading.envcontrols import LightOptions
from diffren.runtime.stages.albedo_gain import SourceLight

#: clip.json's note on the relative depth a decomposition estimates (runtime/models/gbuffer_decoders.py).
RELATIVE_DEPTH_NOTE = "relative: Z in [%g, %g] on surfaces"
Say = Callable[[str], None]


@dataclass
class ClipOutput:
    """What a command's pipeline made (module docstring): ``clip`` the result (buffers at the models'
    size; ``meta["diffren"]`` its provenance and the post-stages' records), ``source`` the input as read,
    ``rows`` the contact sheet's (label, kind, frames), ``timings`` (stage, seconds), ``summary`` the
    command's line, ``records`` the post-stages' records (runtime/stages/), ``notes`` what was said."""

    command: str
    source: Clip
    clip: Clip
    rows: list
    timings: list
    summary: str
    records: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)


def _notes(say: Say | None) -> tuple[list, Say]:
    notes: list[str] = []

    def add(line: str) -> None:
        notes.append(line)
        if say is not None:
            say(line)
    return notes, add


def source_light(command: str, inputs: InputOptions, clip, mode: str, light: LightOptions,
                 say: Say | None = None) -> SourceLight | None:
    """The light the frames were captured under, for ``--albedo-gain`` ``mode``: ``--source-env`` where
    given, else the clip's own env map; None where the gain does not run; ``env`` without either refused."""
    if mode == "none":
        return None
    if inputs.source_env is not None:
        return SourceLight(light.read(inputs.source_env, say, exposed=False), None, str(inputs.source_env))
    if clip.env is None:
        if mode == "env":
            raise OptionsError(f"diffren {command}: --albedo-gain env needs the clip's own env map (clip.json "
                               f"\"env\") or --source-env; {inputs.clip} has none")
        return None
    return SourceLight(clip.env, clip.env_to_world)


def check_source_env(command: str, inputs: InputOptions, mode: str) -> None:
    if inputs.source_env is not None and mode == "none":
        raise OptionsError(f"diffren {command}: --source-env is the light --albedo-gain fits against; "
                           f"it does nothing with --albedo-gain none")


def _how(options: DecomposeOptions) -> dict:
    """The decomposition's part of clip.json's provenance (the options as they ran: "auto" resolved)."""
    return {"det": options.det, "ensemble": options.ensemble, "refine": options.refine}


# --------------------------------------------------------------------------- decompose


@dataclass(frozen=True)
class DecomposeJob:
    """``diffren decompose``: the input and the decomposition's options."""

    input: InputOptions
    decompose: DecomposeOptions = field(default_factory=DecomposeOptions)

    def __post_init__(self):
        check_source_env("decompose", self.input, self.decompose.albedo_gain)


def decompose_clip(renderer, job: DecomposeJob, say: Say | None = None) -> ClipOutput:
    """Video → G-buffers: the input's frames decomposed, the post-stages' records in clip.json."""
    from diffren.runtime.models.gbuffer_decoders import RELATIVE_DEPTH
    from diffren.runtime.outputs.preview import buffer_rows

    opts, notes_, add = job.decompose, *_notes(say)
    # 1. read the input at the models' size (footage: one full-resolution frame at a time)
    clip = read_input(job.input, renderer, need_env=opts.albedo_gain != "none", resize=True, say=add)
    clip.require("rgb")
    # 2. the light the frames were captured under (the albedo gain)
    light = source_light("decompose", job.input, clip, opts.albedo_gain, LightOptions(), add)
    # 3. decompose (the post-stages' records come with it)
    dec = renderer.run_decompose(clip.buffers["rgb"], opts, alpha=clip.buffers.get("alpha"), cameras=clip.cameras,
                                 light=light)
    # 4. the result and its provenance
    prov = renderer.provenance("decompose", opts.sampler, opts.steps, opts.seed, buffers=list(opts.buffers),
                               **_how(dec.options or opts), depth=RELATIVE_DEPTH_NOTE % RELATIVE_DEPTH,
                               constants={k: list(v) for k, v in dict(opts.constants or {}).items()},
                               **dec.records_json())
    out = Clip(dec.buffers, clip.cameras, clip.fps, meta={"diffren": prov})
    how = "det. one-step" if opts.det else f"{opts.sampler} × {opts.steps}"
    return ClipOutput("decompose", clip, out, [("input", "rgb", clip.buffers["rgb"])] + buffer_rows(dec.buffers),
                      dec.timings, f"({', '.join(dec.buffers)}; {clip.frames} frames, {how})", dec.records, notes_)


# --------------------------------------------------------------------------- render


@dataclass(frozen=True)
class RenderJob:
    """``diffren render``: the input (a clip directory with G-buffers), the light, and the render's options
    (None: the classic renderer, no model; ``threads`` its CPU threads, default all cores)."""

    input: InputOptions
    light: LightOptions
    render: RenderOptions | None = field(default_factory=RenderOptions)
    threads: int | None = None

    def __post_init__(self):
        if self.light.env is None:
            raise OptionsError("diffren render: needs an env map (--env ENV)")


def render_clip(renderer, job: RenderJob, say: Say | None = None) -> ClipOutput:
    """G-buffers + env map → video: the forward model, or (``job.render`` None) the classic renderer."""
    from diffren.runtime import __version__
    from diffren.runtime.outputs.preview import buffer_rows

    notes_, add = _notes(say)
    # 1. read the G-buffers (a clip directory)
    clip = read_input(job.input, renderer, footage=False, command="render", say=add)
    gb = {b: clip.buffers[b] for b in (*GBUFFERS, "alpha") if b in clip.buffers}
    if not any(b in gb for b in GBUFFERS):
        raise ClipError(f"{job.input.clip}: has none of the G-buffers {','.join(GBUFFERS)}; render needs at least one")
    # 2. the light: the env map, rotated
    env = job.light.read(say=add)
    e2w = job.light.env_to_world(clip)
    # 3. render: the forward model, or the classic composite of the radiance hints (zero steps)
    n0 = len(renderer.timings) if renderer is not None else 0
    if job.render is None:
        rgb, sampler, steps = _classic(gb, env, clip, e2w, job), "classic", 0
        prov = {"command": "render", "version": __version__, "steps": 0,
                "renderer": "classic: split-sum IBL + screen-space shadows (runtime/hints.py)"}
    else:
        o = job.render
        rgb = renderer.run_render(gb, env, o, cameras=clip.cameras, env_to_world=e2w).rgb
        sampler, steps = o.sampler, o.steps
        prov = renderer.provenance("render", o.sampler, o.steps, o.seed, **_hints(o))
    # 4. the result and its provenance
    prov.update(env_source=str(job.light.env), gbuffers=[b for b in GBUFFERS if b in gb], **job.light.record())
    _check_finite(job.input.clip, rgb)
    out = Clip({"rgb": rgb}, clip.cameras, clip.fps, env=env, env_to_world=e2w, meta={"diffren": prov})
    timings = list(renderer.timings[n0:]) if renderer is not None else []
    return ClipOutput("render", clip, out, buffer_rows(gb) + [("rendered", "rgb", rgb)], timings,
                      f"({clip.frames} frames, {sampler} × {steps})", {}, notes_)


def _classic(gb: dict, env: np.ndarray, clip, e2w, job: RenderJob) -> np.ndarray:
    from diffren.runtime.shading.hints import preview_render

    try:
        return preview_render(gb, env, clip.cameras, e2w, threads=job.threads or (os.cpu_count() or 1))
    except ClipError as e:
        raise ClipError(f"{job.input.clip}: {e}") from None


def _hints(options: RenderOptions) -> dict:
    q = options.hint_quality
    if q is None:
        from diffren.runtime.shading.hints import DEFAULT_HINT_QUALITY as q
    return {"hint_quality": [q.lights, q.steps]}


def _check_finite(where, *arrays) -> None:
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise DiffrenError(f"{where}: the renderer produced NaN/Inf values")


# --------------------------------------------------------------------------- relight


@dataclass(frozen=True)
class RelightJob:
    """``diffren relight``: the input, the new light (``light.env``) and the relight's options."""

    input: InputOptions
    light: LightOptions
    relight: RelightOptions = field(default_factory=RelightOptions)

    def __post_init__(self):
        if self.light.env is None:
            raise OptionsError("diffren relight: needs an env map (--env ENV)")
        check_source_env("relight", self.input, self.relight.decompose.albedo_gain)


def relight_clip(renderer, job: RelightJob, say: Say | None = None) -> ClipOutput:
    """Video + new env map → relit video: decomposed, then rendered under the new light."""
    from diffren.runtime.outputs.preview import buffer_rows

    d, r, (notes_, add) = job.relight.decompose, job.relight.render, _notes(say)
    # 1. read the input at the models' size (and its own env map where the albedo gain may read it)
    clip = read_input(job.input, renderer, need_env=d.albedo_gain != "none", resize=True, say=add)
    clip.require("rgb")
    # 2. the new light, rotated; the frames' own light, for the albedo gain
    env = job.light.read(say=add)
    e2w = job.light.env_to_world(clip)
    light = source_light("relight", job.input, clip, d.albedo_gain, job.light, add)
    # 3. decompose, then render under the new light
    out = renderer.run_relight(clip.buffers["rgb"], env, job.relight, cameras=clip.cameras, env_to_world=e2w,
                               alpha=clip.buffers.get("alpha"), light=light)
    # 4. the result and its provenance
    prov = renderer.provenance("relight", r.sampler, r.steps, r.seed, env_source=str(job.light.env),
                               **_how(out.decomposition.options or d),
                               **_hints(r), **out.decomposition.records_json(),
                               **({"relit_temporal_filter": out.relit_filter.to_json()} if out.relit_filter else {}),
                               constants={k: list(v) for k, v in dict(d.constants or {}).items()},
                               **job.light.record())
    result = Clip({"rgb": out.rgb}, clip.cameras, clip.fps, env=env, env_to_world=e2w, meta={"diffren": prov})
    rows = [("input", "rgb", clip.buffers["rgb"])] + buffer_rows(out.gbuffers) + [("relit", "rgb", out.rgb)]
    how = f"decompose det. one-step, render {r.sampler} × {r.steps}" if d.det else f"{r.sampler} × {r.steps}"
    return ClipOutput("relight", clip, result, rows, out.timings, f"({clip.frames} frames, {how})", out.records,
                      notes_)


def with_buffers(options: DecomposeOptions, buffers, albedo_gain: str | None = None) -> DecomposeOptions:
    """``options`` for another set of buffers (and albedo-gain mode)."""
    return replace(options, buffers=tuple(buffers), albedo_gain=albedo_gain or options.albedo_gain)


__all__ = ("ClipOutput", "DecomposeJob", "RelightJob", "RenderJob", "decompose_clip", "relight_clip", "render_clip",
           "source_light", "with_buffers")
