"""Depth from the clip's own motion as a decompose post-stage (``--multiview-depth on``).

Where the clip's cameras are known and move enough, runtime/stages/multiview.py triangulates each pixel's
depth with a confidence. This stage puts that geometry into the decomposition's depth: per frame the
network's relative depth is scaled onto the triangulated one (the median ratio over the confident covered
pixels), and the two are blended in log depth by the confidence — triangulated where it is sure, the
network's shape (in the same units) elsewhere. The depth is then in the cameras' units (metric for a
synthetic clip) instead of relative. Without a hint (no cameras, a static camera, a rotation, too little
parallax) the depth stays as estimated, and the record says why.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffren.runtime.stages.base import split_alpha, with_alpha
from diffren.runtime.stages.multiview import MultiViewDepth

#: ``--multiview-depth`` choices.
MULTIVIEW_DEPTH_MODES = ("off", "on")


@dataclass
class MultiViewDepthRecord:
    hinted: bool
    why: str
    confident_fraction: float = 0.0
    median_parallax_deg: float = 0.0
    key = "multiview_depth"

    def to_json(self) -> dict:
        out = {"depth": "metric: multi-view triangulation fused with the network's shape" if self.hinted else
               "relative: the network's", "how": "runtime/stages/multiview_depth.py"}
        if self.hinted:
            out.update(confident_pixels=round(self.confident_fraction, 4),
                       median_parallax_deg=round(self.median_parallax_deg, 3))
        else:
            out["why"] = self.why
        return out


def fuse(depth_net: np.ndarray, depth_mv: np.ndarray, conf: np.ndarray, cover: np.ndarray) -> np.ndarray:
    """Per frame: the network's depth scaled to the triangulated one (median ratio over confident covered
    pixels), blended with it in log depth by the confidence. ``[F, H, W]`` each."""
    out = np.array(depth_net, np.float32, copy=True)
    for f in range(len(out)):
        m = cover[f] & (conf[f] >= 0.5) & (depth_net[f] > 0) & (depth_mv[f] > 0)
        if m.sum() < 16:
            continue
        s = float(np.median(depth_mv[f][m] / depth_net[f][m]))
        zn = np.log(np.maximum(depth_net[f] * s, 1e-9))
        zm = np.log(np.maximum(depth_mv[f], 1e-9))
        c = np.clip(conf[f], 0.0, 1.0)
        out[f] = np.where(depth_net[f] > 0, np.exp(c * zm + (1 - c) * zn), 0.0)
    return out


class MultiViewDepthStage:
    """``stage(buffers, ctx) -> (buffers, record)`` (runtime/stages/base.py) with ``ctx.options.multiview_depth``
    "on": :func:`fuse` of the estimated depth with :class:`MultiViewDepth` (``part``) of the frames."""

    key = "multiview_depth"

    def __init__(self, part: MultiViewDepth | None = None):
        self.part = part if part is not None else MultiViewDepth()

    def __call__(self, buffers: dict, ctx) -> tuple[dict, MultiViewDepthRecord | None]:
        est, alpha = split_alpha(buffers)
        if getattr(ctx.options, "multiview_depth", "off") != "on" or "depth" not in est:
            return buffers, None
        with ctx.timer.stage("multi-view depth"):
            cams = ctx.geometry_cameras if ctx.geometry_cameras is not None else ctx.cameras
            hint, rec = self.part(ctx.frames if ctx.frames is not None else ctx.rgb, cams)
            if hint is None:
                return buffers, MultiViewDepthRecord(False, rec["why"])
            cover = alpha[..., 0] > 0.5 if alpha is not None else np.ones(est["depth"].shape[:3], bool)
            est = dict(est)
            est["depth"] = fuse(est["depth"][..., 0], hint.depth, hint.confidence, cover)[..., None]
        return with_alpha(est, alpha), MultiViewDepthRecord(True, "", rec["confident_fraction"],
                                                            rec["median_parallax_deg"])


__all__ = ("MULTIVIEW_DEPTH_MODES", "MultiViewDepthRecord", "MultiViewDepthStage", "fuse")
