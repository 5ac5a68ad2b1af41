"""The material head as a post-stage of a decomposition (runtime/models/materials.py holds the model).

``MaterialHeadStage(head)(buffers, ctx) -> (buffers, record)`` (runtime/stages/base.py): with
``ctx.options.materials`` "head", or "auto" with the det. model (the head was trained on its estimates)
where the bundle has the head and every buffer it reads is estimated, albedo, roughness and metallic
are re-estimated from the frames and the whole estimate; after the networks' pass (and the ensemble),
before the edge refinement.
"""
from __future__ import annotations

from dataclasses import dataclass

from diffren.runtime.models.materials import HEAD_READS, MaterialHead
from diffren.runtime.stages.base import split_alpha, with_alpha


@dataclass
class MaterialHeadRecord:
    """The head ran (what clip.json says of it)."""

    key = "materials"

    def to_json(self) -> str:
        return "albedo, roughness and metallic from the material head (runtime/materials.py)"


class MaterialHeadStage:
    """Module docstring; ``head``: the bundle's :class:`MaterialHead`."""

    key = "materials"

    def __init__(self, head: MaterialHead):
        self.head = head

    def applies(self, est: dict, ctx) -> bool:
        mode = ctx.options.materials
        reads = all(b in est for b, _ in HEAD_READS)
        latent_det = ctx.options.det and getattr(ctx.options, "estimator", "latent") == "latent"
        return mode == "head" or (mode == "auto" and latent_det and reads and self.head.available)

    def __call__(self, buffers: dict, ctx) -> tuple[dict, MaterialHeadRecord | None]:
        est, alpha = split_alpha(buffers)
        if not self.applies(est, ctx):
            return buffers, None
        with ctx.timer.stage("material head"):
            est = self.head(est, ctx.rgb, alpha)
        return with_alpha(est, alpha), MaterialHeadRecord()


__all__ = ("MaterialHeadRecord", "MaterialHeadStage")
