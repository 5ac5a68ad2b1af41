"""Static scenes: one value per pixel for what does not change over time (a decompose post-stage, issue 12).

Model only what a scene requires: seen by a camera that does not move, a scene whose geometry and
materials do not move has the *same* G-buffers in every frame — only the light changes (the
objects split: fixed camera, rotating env map). The video model's estimate still moves with the
light (shading leaks into albedo and normals): on the held-out split's static-camera clips its
albedo flickers at 3.3× the truth's (2026-12-16, experiments/static_flicker.py). :class:`StaticScene` gives each pixel
that holds still one value, the temporal **median** of the estimate (robust to the frames where a
highlight or a shadow fooled the network; normals: the median vector, renormalised, at each
frame's own length, which carries the estimated coverage).

Which pixels hold still: covered in every frame, and — where the decomposition has geometry — whose
estimated normal stays within ``max_turn_deg`` of its temporal median and whose relative depth
stays within ``max_depth_change`` of its median in every frame. A moving object sweeps pixels
between itself and what lies behind it, which changes both by far more than the estimate's own
flicker, so those pixels keep their per-frame values.

When it applies (runtime/cli.py ``--static-scene auto|on|off``): ``auto`` — the clip's cameras are
known and identical (:func:`cameras_static`) and the decomposition includes normal and depth (the
check above); ``on`` — the user declares the scene static (footage from a tripod: footage has no
known camera); ``off`` — never.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffren.runtime.geometry import cameras_static
from diffren.runtime.stages.base import split_alpha, with_alpha
from diffren.runtime.stages.ground import _unit

#: ``--static-scene`` choices.
STATIC_SCENE_MODES = ("auto", "on", "off")


@dataclass
class StaticScene:
    """One value per still pixel for every buffer (module docstring). ``max_turn_deg`` /
    ``max_depth_change``: how far a pixel's estimated normal (degrees) and relative depth (fraction)
    may stray from their temporal medians in any frame and the pixel still count as still."""

    max_turn_deg: float = 45.0
    max_depth_change: float = 0.1

    def still_pixels(self, buffers: dict[str, np.ndarray], alpha: np.ndarray | None) -> np.ndarray:
        """``[H, W]`` bool: pixels that hold still over the clip (covered in every frame and, where
        normal / depth are among ``buffers`` (unpremultiplied), geometrically steady)."""
        first = next(iter(buffers.values()))
        F, H, W = first.shape[:3]
        still = np.ones((H, W), bool) if alpha is None else np.all(np.asarray(alpha)[..., 0] > 0.5, axis=0)
        n = buffers.get("normal")
        if n is not None:
            u = _unit(np.asarray(n, np.float64))
            med = _unit(np.median(u, axis=0))
            turn = np.degrees(np.arccos(np.clip(np.sum(u * med[None], axis=-1), -1.0, 1.0)))
            still &= turn.max(axis=0) <= self.max_turn_deg
        d = buffers.get("depth")
        if d is not None:
            z = np.asarray(d, np.float64)[..., 0]
            med = np.median(z, axis=0)
            change = np.abs(z - med[None]) / np.maximum(np.abs(med[None]), 1e-6)
            still &= (change.max(axis=0) <= self.max_depth_change) & (med > 0)
        return still

    def __call__(self, buffers: dict[str, np.ndarray], alpha: np.ndarray | None) -> tuple[dict, float]:
        """Unpremultiplied buffers ``{name: [F, H, W, C]}`` (and the coverage ``[F, H, W, 1]`` or None)
        → (the buffers with every still pixel set to its temporal median, the fraction of pixels
        that were still). A clip of one frame is returned as it is."""
        first = next(iter(buffers.values()), None)
        if first is None or first.shape[0] < 2:
            return dict(buffers), 0.0
        still = self.still_pixels(buffers, alpha)
        out = {}
        for name, v in buffers.items():
            v = np.array(v, np.float32, copy=True)
            if still.any():
                sel = v[:, still]  # [F, P, C]
                med = np.median(sel, axis=0)
                if name == "normal":  # the median direction at each frame's own length (coverage)
                    length = np.linalg.norm(sel, axis=-1, keepdims=True)
                    v[:, still] = (_unit(med)[None] * length).astype(np.float32)
                else:
                    v[:, still] = med[None]
            out[name] = v
        return out, float(still.mean())


@dataclass
class StaticSceneRecord:
    """What the static-scene stage did: the fraction of pixels it held still."""

    still_fraction: float
    key = "static_scene"

    def to_json(self) -> dict:
        return {"still_pixels": round(float(self.still_fraction), 4), "how": "temporal median (runtime/temporal.py)"}


class StaticSceneStage:
    """The static scene as a post-stage, ``stage(buffers, ctx) -> (buffers, record)`` (runtime/stages/base.py):
    with ``ctx.options.static_scene`` "on", or "auto" where the clip's cameras are known and identical and
    normal and depth are estimated, :class:`StaticScene` (``part``) on a clip of more than one frame."""

    key = "static_scene"

    def __init__(self, part: StaticScene | None = None):
        self.part = part if part is not None else StaticScene()

    def applies(self, est: dict, ctx) -> bool:
        mode = ctx.options.static_scene
        auto = mode == "auto" and cameras_static(ctx.cameras) and "normal" in est and "depth" in est
        return bool(est) and ctx.n_frames > 1 and (mode == "on" or auto)

    def __call__(self, buffers: dict, ctx) -> tuple[dict, StaticSceneRecord | None]:
        est, alpha = split_alpha(buffers)
        if not self.applies(est, ctx):
            return buffers, None
        with ctx.timer.stage("static scene"):  # one value per still pixel
            est, fraction = self.part(est, alpha)
        return with_alpha(est, alpha), StaticSceneRecord(fraction)


__all__ = ("STATIC_SCENE_MODES", "StaticScene", "StaticSceneRecord", "StaticSceneStage")
