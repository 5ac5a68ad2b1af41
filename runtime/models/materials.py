"""The material head: albedo, roughness and metallic re-estimated from the frames and the whole estimate (issue 12).

Why a stage of its own: the inverse model estimates each buffer in its own pass (the paper's
domain embedding per buffer), so no buffer sees another. Measured on the stage-9 model, roughness
and metallic came out no better than constants (Table 3: 0.198 / 0.347 RMSE against 0.195 / 0.278
for roughness 0.5 and no metal), and what goes wrong is whole objects, not their outlines: a dark
green diffuse cylinder is read as a smooth metal while the albedo pass, in the same run, gives it a
dark green albedo; a stage that sees every buffer at once can weigh one against the other. The head
reads what the networks' pass produced (albedo, normal, roughness, metallic, depth), the
exposure-normalised frames and the coverage, at a quarter of the frame's resolution (materials are
piecewise constant; the edge refinement that follows restores the outlines), pools its features over
the clip's frames at every level (their mean and spread per cell: how a surface point's appearance
changes as the light or camera moves) and, at its deepest, over the whole clip, and returns

    albedo' (sRGB), roughness', metallic' = clip(estimate + residual, 0, 1)

with the residual's last layer zero-initialised: untrained, the head returns the estimate exactly,
and training models only what the networks' pass got wrong. It is one graph, ``material_head``
(input ``x [F, MATERIAL_HEAD_CHANNELS, H, W]``, H and W multiples of :data:`MULTIPLE`, output
``materials [F, 5, H, W]``: albedo in sRGB, roughness, metallic; a head trained without the albedo
residual has the 2 channels roughness, metallic); the runtime pads and crops.

The input channels are defined once, here (:func:`head_inputs`), and train/train_material_head.py
imports them.

Measured 2026-12-20 (runtime/assets/bundle/TRAINING.md, stage 11): trained on 894 clips the stage-9
networks had not seen, the head did not beat the estimate it corrects on any split (it does fit 8 clips trained on alone), so the shipped bundle
has no ``material_head`` graph and ``materials="auto"`` runs without it.
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.encodings import srgb_decode, srgb_encode
from diffren.runtime.errors import DiffrenError
from diffren.runtime.models.gbuffer_decoders import GBUFFER_GUIDE_LAYOUT

#: decompose(..., materials=…): "auto" (the head where the bundle has it and every buffer is decoded),
#: "head" (required) or "none" (the networks' pass as decoded).
MATERIAL_MODES = ("auto", "head", "none")
#: The buffers the head re-estimates, in its output's channel order (albedo as its sRGB code), with their
#: channel counts; a graph with MATERIALS_ONLY's channel count re-estimates those two alone.
HEAD_OUTPUTS = (("albedo", 3), ("roughness", 1), ("metallic", 1))
MATERIALS_ONLY = (("roughness", 1), ("metallic", 1))
HEAD_BUFFERS = tuple(b for b, _ in HEAD_OUTPUTS)
#: The estimate's buffers it reads (with their channel counts) besides the frames and the coverage.
HEAD_READS = (("albedo", 3), ("normal", 3), ("roughness", 1), ("metallic", 1), ("depth", 1))
#: Input channels: the frame encodings (runtime/guided.py frame_encodings: its GBUFFER_GUIDE_LAYOUT frame
#: channels), the coverage, then the estimate from channel ESTIMATE_START on.
ESTIMATE_START = GBUFFER_GUIDE_LAYOUT["frame_ldr"] + GBUFFER_GUIDE_LAYOUT["frame_log"] + 1
MATERIAL_HEAD_CHANNELS = ESTIMATE_START + sum(c for _, c in HEAD_READS)
#: The head works at 1/POOL of the frame's resolution, over LEVELS levels (three halvings): the graph's
#: input H and W are multiples of MULTIPLE.
POOL, LEVELS = 4, 4
MULTIPLE = POOL * 2 ** (LEVELS - 1)
GRAPH = "material_head"


def input_channel(buffer: str) -> int:
    """The first channel of the estimate's ``buffer`` in :func:`head_inputs`' output."""
    start = ESTIMATE_START
    for b, c in HEAD_READS:
        if b == buffer:
            return start
        start += c
    raise DiffrenError(f"material head: reads no '{buffer}'")


def head_outputs(channels: int) -> tuple[tuple[str, int], ...]:
    """The buffers (and channel counts) of a graph output with ``channels`` channels."""
    for layout in (HEAD_OUTPUTS, MATERIALS_ONLY):
        if sum(c for _, c in layout) == channels:
            return layout
    raise DiffrenError(f"material head: an output of {channels} channels is neither albedo+roughness+metallic (5) "
                       "nor roughness+metallic (2)")


def head_inputs(rgb: np.ndarray, alpha: np.ndarray | None, est: dict[str, np.ndarray]) -> np.ndarray:
    """Exposure-normalised frames ``[F, H, W, 3]``, coverage ``[F, H, W, 1]`` (None: from the normal's
    length), the networks' estimate (surface values, before coverage) → ``[F, C, H, W]`` float32 in ≈[−1, 1]."""
    from diffren.runtime.encodings import frame_encodings

    missing = [b for b, _ in HEAD_READS if b not in est]
    if missing:
        raise DiffrenError(f"material head: needs the estimate's {', '.join(missing)} (decompose every buffer)")
    if alpha is None:
        alpha = np.clip(np.linalg.norm(est["normal"], axis=-1, keepdims=True), 0.0, 1.0)
    parts = [frame_encodings(rgb), 2.0 * np.asarray(alpha, np.float32) - 1.0]
    for b, _ in HEAD_READS:
        v = np.asarray(est[b], np.float32)
        if b == "albedo":
            v = 2.0 * srgb_encode(np.clip(v, 0.0, 1.0)) - 1.0
        elif b in ("roughness", "metallic"):
            v = 2.0 * np.clip(v, 0.0, 1.0) - 1.0
        elif b == "depth":  # relative Z ∈ [1, 2] on surfaces (runtime/decoders.py RELATIVE_DEPTH)
            v = 2.0 * (np.clip(v, 1.0, 2.0) - 1.5)
        parts.append(v)
    x = np.concatenate(parts, axis=-1).astype(np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def pad_to(x: np.ndarray, multiple: int = MULTIPLE) -> tuple[np.ndarray, tuple[int, int]]:
    """``[F, C, H, W]`` edge-padded at the bottom and right to multiples of ``multiple``; (padded, (H, W))."""
    H, W = x.shape[-2:]
    ph, pw = -H % multiple, -W % multiple
    if ph or pw:
        x = np.pad(x, ((0, 0), (0, 0), (0, ph), (0, pw)), mode="edge")
    return x, (H, W)


class MaterialHead:
    """Run the bundle's ``material_head`` graph on an estimate; ``chunk`` frames at a time when the
    clip has more than ``chunk`` frames (the head pools over the frames of one call)."""

    def __init__(self, bundle, chunk: int = 16):
        self.bundle, self.chunk = bundle, max(1, int(chunk))

    @property
    def available(self) -> bool:
        return self.bundle.has_graph(GRAPH)

    def __call__(self, est: dict[str, np.ndarray], rgb: np.ndarray, alpha: np.ndarray | None) -> dict[str, np.ndarray]:
        if not self.available:
            raise DiffrenError(f"{self.bundle.path}: bundle has no material head ({GRAPH}); use materials='none'")
        x = head_inputs(rgb, alpha, est)
        F = x.shape[0]
        outs = []
        n_chunks = -(-F // self.chunk)
        size = -(-F // n_chunks)  # equal chunks: no chunk of one frame pooled alone
        for f in range(0, F, size):
            xp, (H, W) = pad_to(x[f:f + size])
            y = self.bundle.run(GRAPH, {"x": xp})["materials"]
            outs.append(np.asarray(y, np.float32)[:, :, :H, :W])
        y = np.concatenate(outs, 0).transpose(0, 2, 3, 1)
        out, j = dict(est), 0
        for b, c in head_outputs(y.shape[-1]):
            v = np.ascontiguousarray(y[..., j:j + c])
            out[b] = srgb_decode(v).astype(np.float32) if b == "albedo" else v
            j += c
        return out


__all__ = ("MATERIAL_MODES", "HEAD_OUTPUTS", "MATERIALS_ONLY", "HEAD_BUFFERS", "HEAD_READS", "MATERIAL_HEAD_CHANNELS",
           "ESTIMATE_START", "POOL", "LEVELS", "MULTIPLE", "GRAPH", "head_outputs", "input_channel", "head_inputs",
           "pad_to", "MaterialHead")
