"""Relighting on arrays: decompose HDR frames into every G-buffer, then render them under a new env map.

    out = renderer.run_relight(rgb, env, RelightOptions(DecomposeOptions(det=True), RenderOptions(steps=4)),
                               cameras=cameras)
    out.rgb, out.gbuffers, out.records, out.timings

The relight of a clip (footage in, a clip directory out) is :func:`diffren.runtime.pipelines.clips.relight_clip`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.pipelines.decompose import DecomposeOptions, DecomposeOutput
from diffren.runtime.pipelines.render import RenderOptions


@dataclass(frozen=True)
class RelightOptions:
    """A relight's options: the decomposition's (every G-buffer; its post-stages) and the render's."""

    decompose: DecomposeOptions = field(default_factory=DecomposeOptions)
    render: RenderOptions = field(default_factory=RenderOptions)

    def __post_init__(self):
        if tuple(self.decompose.buffers) != tuple(GBUFFERS):
            raise DiffrenError(f"relight decomposes every G-buffer ({', '.join(GBUFFERS)}), "
                               f"not {', '.join(self.decompose.buffers)}")


@dataclass
class RelightOutput:
    """A relight: the relit radiance ``rgb [F, H, W, 3]``, the decomposition it rendered (buffers and the
    post-stages' records) and the (stage, seconds) of the call."""

    rgb: np.ndarray
    decomposition: DecomposeOutput
    timings: list
    relit_filter: object = None  # runtime/stages/flow_filter.py RelitFilterRecord, where it ran

    @property
    def gbuffers(self) -> dict:
        return self.decomposition.buffers

    @property
    def records(self) -> dict:
        return self.decomposition.records


def relight(renderer, rgb: np.ndarray, env: np.ndarray, options: RelightOptions | None = None, *, cameras=None,
            env_to_world=None, alpha: np.ndarray | None = None, light=None) -> RelightOutput:
    """Relight HDR frames ``rgb`` under ``env`` with ``renderer`` (a :class:`Renderer`): ``cameras`` the
    clip's, ``env_to_world`` the new light's rotation, ``alpha`` a known coverage, ``light`` the frames'
    own (runtime/stages/albedo_gain.py ``SourceLight``, for the albedo gain)."""
    opts = options if options is not None else RelightOptions()
    n0 = len(renderer.timings)
    # 1. decompose every G-buffer (the post-stages' records come with it)
    dec = renderer.run_decompose(rgb, opts.decompose, alpha=alpha, cameras=cameras, light=light)
    # 2. render them under the new light
    rendered = renderer.run_render(dec.buffers, env, opts.render, cameras=cameras, env_to_world=env_to_world)
    # 3. the relit frames filtered along the input's flow, as the estimate was (``temporal`` / ``temporal_radius``)
    relit, record = rendered.rgb, None
    d = opts.decompose
    if d.temporal == "flow" and len(rgb) > 1:
        from diffren.runtime.stages.flow_filter import filter_relit

        with renderer.stage_timer.stage("relit temporal filter"):
            relit, record = filter_relit(relit, rgb, dec.buffers.get("alpha"), cameras, d.temporal_radius,
                                         in_place=True,  # the render's own array: no second copy of the clip
                                         exposure=renderer.decomposer.exposure_factor(rgb))
    return RelightOutput(relit, dec, list(renderer.timings[n0:]), record)


__all__ = ("RelightOptions", "RelightOutput", "relight")
