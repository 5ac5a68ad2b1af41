"""``diffren demo``: the shipped sample clip decomposed, then relit under its own env map turned 180°
and under every shipped env map; the output object is written by runtime/outputs/demo.py.

The decomposition shown is decompose's default (exposure-invariant), with the one-step det. model
where the bundle has it (it measured better than sampling on the held-out split and costs one UNet
call per buffer); it is relit as ``diffren relight`` does by default: with the albedo's gain from the
clip's own light (runtime/stages/albedo_gain.py).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from diffren.runtime.errors import ClipError, DiffrenError
from diffren.runtime.pipelines.render import RenderOptions


@dataclass(frozen=True)
class DemoOptions:
    """The demo's inputs and sampling: the ``sample`` clip (with its own env map), the folder ``envs`` of
    env maps (``*.exr``) it is relit under, and the render's options (its tier's hints included)."""

    sample: Path
    envs: Path
    render: RenderOptions = field(default_factory=RenderOptions)

    def __post_init__(self):
        object.__setattr__(self, "sample", Path(self.sample))
        object.__setattr__(self, "envs", Path(self.envs))
        if not self.sample.is_dir():
            raise DiffrenError(f"{self.sample}: the sample clip is not installed")


@dataclass
class DemoOutput:
    """What the demo made: the ``clip`` it read, its decomposition ``gbuffers`` (det. where ``det``, with
    ``evals`` UNet evaluations per buffer), the relit clips ``relit`` as (label, env map, env_to_world,
    radiance), the relighting's albedo ``gains``, the ``timings`` (stage, seconds) of every step, the
    ``provenance`` clip.json records (the renderer's settings) and the renderer's ``threads``."""

    clip: object
    gbuffers: dict
    relit: list
    gains: list
    timings: list
    det: bool
    evals: int
    options: DemoOptions
    provenance: dict
    bundle: str
    threads: int

    def summary(self) -> dict:
        """demo.json (without the gallery's name)."""
        r = self.options.render
        return {"sampler": r.sampler, "steps": r.steps, "seed": r.seed, "unet_evals_per_buffer": self.evals,
                "decompose": "det. one-step" if self.det else f"{r.sampler} × {r.steps}",
                "envs": [lab for lab, *_ in self.relit], "timings_s": {s: round(t, 4) for s, t in self.timings},
                "relit_albedo_gains_rgb": [None if g is None else round(float(g), 4) for g in self.gains],
                "bundle": self.bundle, "threads": self.threads,
                "clip": f"{self.clip.frames} frames {self.clip.width}x{self.clip.height}"}

    def report_lines(self, out: Path) -> list[str]:
        """What the command prints: the run, a table of the stages' seconds, what was written."""
        r = self.options.render
        how = "decompose: det. one-step" if self.det else f"decompose: {r.sampler} × {r.steps}"
        lines = [f"diffren demo: {self.clip.frames} frames {self.clip.width}x{self.clip.height}, {how} "
                 f"({self.evals} UNet evaluations per buffer), render: {r.sampler} × {r.steps}, {self.threads} threads"]
        w = max(len(s) for s, _ in self.timings)
        lines.append(f"  {'stage':<{w}}  seconds")
        lines += [f"  {s:<{w}}  {t:7.3f}" for s, t in self.timings]
        lines.append(f"  {'total':<{w}}  {sum(t for _, t in self.timings):7.3f}")
        lines.append(f"wrote {out}/: decomposed/, {', '.join(p.name for p in sorted(Path(out).glob('relit_*')))}, "
                     f"decomposition.png, relighting.png, index.html (gallery)")
        return lines


def run_demo(renderer, options: DemoOptions, load_seconds: float = 0.0) -> DemoOutput:
    """The demo with ``renderer`` (module docstring); ``load_seconds``: what loading it took (its row)."""
    from diffren.runtime.pipelines.decompose import DET_GRAPH

    bundle, r = renderer.bundle, options.render
    # 1. every session the demo uses, made before the timed stages
    t0 = time.perf_counter()
    _warm_up(renderer)
    rows = [("load bundle + sessions + imports", load_seconds + time.perf_counter() - t0)]
    # 2. the sample clip and the env maps
    t0 = time.perf_counter()
    clip, envs = _read_demo_inputs(options)
    rows.append(("read sample clip", time.perf_counter() - t0))
    # 3. decompose (the det. model where the bundle has it)
    renderer.reset_timings()
    bundle.reset_stats()
    det = bundle.has_graph(DET_GRAPH)
    from diffren.runtime.io.formats import GBUFFERS

    gb = renderer.decompose(clip.buffers["rgb"], GBUFFERS, r.steps, r.sampler, r.seed, det=det,
                            alpha=clip.buffers.get("alpha"), cameras=clip.cameras)
    rows += renderer.timings
    evals = bundle.stats[DET_GRAPH if det else "inverse_unet"].runs // len(GBUFFERS)
    # 4. the albedo's gain from the clip's own light, as relight applies it; the G-buffers encoded once
    renderer.reset_timings()
    t0 = time.perf_counter()
    gb_relit, gains = renderer.gain(gb, clip.buffers["rgb"], clip.env, clip.cameras, clip.env_to_world,
                                    threads=bundle.threads)
    rows.append(("albedo gain from the clip's own light (relighting)", time.perf_counter() - t0))
    cond = renderer.encode_gbuffers(gb_relit)
    rows += renderer.timings
    # 5. relight under every env map
    relit = []
    for label, env, rot in envs:
        renderer.reset_timings()
        rgb = renderer.run_render(gb_relit, env, r, cameras=clip.cameras, env_to_world=rot, gbuffer_cond=cond).rgb
        relit.append((label, env, rot, rgb))
        rows += [(f"[{label}] {s.removeprefix('render: ')}", t) for s, t in renderer.timings]
    prov = renderer.provenance("demo", r.sampler, r.steps, r.seed)
    return DemoOutput(clip, gb, relit, gains, rows, det, evals, options, prov, str(bundle.path), bundle.threads)


def _warm_up(renderer) -> None:
    from diffren.runtime.encodings import tonemap
    from diffren.runtime.pipelines.decompose import DET_GRAPH, SAMPLED_GRAPH

    bundle = renderer.bundle
    det_graph = DET_GRAPH if bundle.has_graph(DET_GRAPH) else SAMPLED_GRAPH
    for name in (renderer.vae_encoder_graph, renderer.vae_decoder_graph, det_graph, "env_encoder", "forward_unet"):
        bundle.session(name)
    tonemap(np.ones((1, 1, 3), np.float32))  # imports colour-science (~0.8 s, once per process) here, not in a stage


def _read_demo_inputs(options: DemoOptions) -> tuple:
    """(the sample clip, [(label, env map, env_to_world per frame)]: its own env map turned 180°, then
    every ``*.exr`` of ``envs`` in name order)."""
    from diffren.runtime.encodings import rotation_y
    from diffren.runtime.io.inputs import read_clip_dir
    from diffren.runtime.shading.envcontrols import LightOptions

    clip = read_clip_dir(options.sample, load_env=True)
    clip.require("rgb")
    if clip.env is None:
        raise ClipError(f"{options.sample / 'clip.json'}: the sample clip names no env map")
    e2w = clip.env_to_world if clip.env_to_world is not None else np.repeat(np.eye(3)[None], clip.frames, 0)
    envs = [("own env rotated 180", clip.env, np.einsum("ij,fjk->fik", rotation_y(np.pi), e2w))]
    for p in sorted(options.envs.glob("*.exr")) if options.envs.is_dir() else []:
        envs.append((p.stem, LightOptions().read(p), e2w))
    return clip, envs


__all__ = ("DemoOptions", "DemoOutput", "run_demo")
