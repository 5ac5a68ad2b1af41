"""Decoders: sampled latents → full-resolution outputs in the clip convention.

Two families, each a small class with one ``decode`` method, chosen per stage:

* G-buffer decoders (decompose): ``decode(lats, pads, size, alpha_out, guide)`` turns the
  scaled latents ``{buffer: [F, 4, h, w]}`` into ``{buffer: [F, H, W, C]}``.
  :class:`PerBufferDecoder` runs the VAE's decoder once per buffer; :class:`JointGBufferDecoder`
  runs the bundle's ``gbuffer_decoder`` graph on every sampled buffer at once
  (:data:`GBUFFER_DECODERS`). ``joint`` says whether the stage hands a decoder all sampled
  buffers after sampling (True) or each buffer as soon as it is sampled (False).
* the guided G-buffer decoder (:class:`GuidedGBufferDecoder`): the joint decoder refined at
  full resolution by a graph that reads the input frames.

The render stage's frame decoders are in runtime/models/frame_decoders.py.

``guide``: the stage's full-resolution inputs (decompose: ``rgb`` and ``alpha``; render:
``gbuffers``, ``env``, ``cameras``, ``env_to_world``), which the decoders here do not read;
a guided decoder (one that reads full-resolution frames, G-buffers or shading hints while
decoding) is one more class with the same method.

Depth from decomposition is *relative*: the model predicts per-clip normalised depth,
decoded with ``gbuffer_decode('depth', …, (1.0, 2.0))`` to Z ∈ [1, 2] on surfaces
(:data:`RELATIVE_DEPTH`); coverage is applied by the decompose stage.
"""
from __future__ import annotations

import numpy as np

from diffren.runtime import contract
from diffren.runtime.models.bundle import Bundle
from diffren.runtime.checks import finite
from diffren.runtime.models.codec import LatentCodec
from diffren.runtime.encodings import frame_encodings, gbuffer_decode, pack_gbuffer_latents
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import BUFFER_CHANNELS, GBUFFERS
from diffren.runtime.timing import StageTimer
from diffren.runtime.diffusion.windows import crop_frames

#: Relative depth range of decomposed depth (module docstring).
RELATIVE_DEPTH = (1.0, 2.0)
#: How decompose decodes the G-buffer latents: "joint" — the bundle's optional
#: ``gbuffer_decoder`` graph (train/tiny_vae.py GBufferDecoder) decodes every sampled buffer
#: in one pass, at about the cost of one tiny decode instead of one decode per buffer; a
#: buffer's pixels then depend slightly on which other buffers were decoded with it.
#: "per-buffer" — the VAE's decoder once per buffer (each buffer independent of the others).
#: "guided" — the joint decoder refined at full resolution by the bundle's optional
#: ``guided_gbuffer_decoder`` graph, which reads the input frames (runtime/guided.py).
#: Default: guided, else joint, where the bundle has the graphs and the VAE is not "full"
#: (the full VAE is the quality setting); measured in results/BENCH.md.
GBUFFER_DECODERS = ("joint", "per-buffer", "guided")


def buffer_from_image(b: str, img: np.ndarray, i: int, alpha_out: np.ndarray | None) -> np.ndarray:
    """Decoded image(s) ``[n, H, W, C]`` of buffer ``b`` (frames ``i …``) → the clip
    convention; for the normal, unit vectors, and the coverage estimated from the decoded
    length into ``alpha_out[i:i + n]`` when given."""
    if b == "normal":  # coverage is known or estimated here: unit normals where covered
        img = np.clip(img, -1.0, 1.0)  # [n, H, W, 3] in [−1, 1]
        length = np.linalg.norm(img, axis=-1, keepdims=True)
        if alpha_out is not None:
            alpha_out[i:i + len(img)] = length > 0.5  # gbuffer_decode's background threshold
        return img / np.maximum(length, 1e-6)
    return gbuffer_decode(b, img, RELATIVE_DEPTH)


def _empty(size: tuple[int, int, int], b: str) -> np.ndarray:
    return np.empty(tuple(size) + (len(BUFFER_CHANNELS[b]),), np.float32)


class PerBufferDecoder:
    """G-buffers decoded one by one with the VAE's decoder (each independent of the others)."""

    name = "per-buffer"
    joint = False

    def __init__(self, codec: LatentCodec, timer: StageTimer | None = None):
        self.codec = codec
        self.timer = timer if timer is not None else codec.timer

    def decode(self, lats: dict[str, np.ndarray], pads: tuple, size: tuple[int, int, int],
               alpha_out: np.ndarray | None = None, guide: dict | None = None) -> dict[str, np.ndarray]:
        out = {}
        for b, lat in lats.items():
            with self.timer.stage(f"{b}: vae decode"):
                out[b] = self.codec.decode_into(lat, pads, _empty(size, b),
                                                lambda img, i, b=b: buffer_from_image(b, img, i, alpha_out))
        return out


class JointGBufferDecoder:
    """G-buffers decoded together by the bundle's ``gbuffer_decoder`` graph (runtime/contract.py),
    ``batch`` frames per run; buffers not given are masked out."""

    name = "joint"
    joint = True
    graph = "gbuffer_decoder"

    def __init__(self, bundle: Bundle, batch: int = 8, timer: StageTimer | None = None):
        self.bundle = bundle
        self.batch = max(1, int(batch))
        self.timer = timer if timer is not None else StageTimer()

    def decode(self, lats: dict[str, np.ndarray], pads: tuple, size: tuple[int, int, int],
               alpha_out: np.ndarray | None = None, guide: dict | None = None) -> dict[str, np.ndarray]:
        F, batch = size[0], self.batch
        names = [b for b in GBUFFERS if b in lats]
        out = {b: _empty(size, b) for b in names}
        with self.timer.stage("+".join(names) + ": joint decode"):
            for i in range(0, F, batch):
                n = min(batch, F - i)
                packed = pack_gbuffer_latents({b: lats[b][i:i + n] for b in names})
                img = self.bundle.run(self.graph, {"latents": packed})["gbuffers"]
                img = crop_frames(finite(self.graph, np.asarray(img, np.float32).transpose(0, 2, 3, 1)), pads)
                for b in names:
                    out[b][i:i + n] = buffer_from_image(b, img[..., contract.GBUFFER_DECODER_SLICES[b]], i, alpha_out)
        return out


def make_gbuffer_decoder(codec: LatentCodec, name: str | None = None, timer: StageTimer | None = None):
    """The G-buffer decoder ``name`` (:data:`GBUFFER_DECODERS`) over ``codec``'s bundle; None:
    guided where the bundle has the guided_gbuffer_decoder graph (and the joint one), else joint
    where it has the joint graph, each only when the VAE is not "full"; else per-buffer."""

    bundle = codec.bundle
    has_joint = bundle.has_graph(JointGBufferDecoder.graph)
    has_guided = has_joint and bundle.has_graph(GUIDED_GBUFFER_GRAPH)
    if name is None:
        name = ("guided" if has_guided else "joint" if has_joint else "per-buffer") if codec.vae != "full" \
            else "per-buffer"
    if name not in GBUFFER_DECODERS:
        raise DiffrenError(f"gbuffer_decoder must be one of {', '.join(GBUFFER_DECODERS)}, got '{name}'")
    if name == "joint" and not has_joint:
        raise DiffrenError(f"{bundle.path}: bundle has no gbuffer_decoder graph for --gbuffer-decoder joint "
                           f"(export one from a `diffren train gbuffer-decoder` checkpoint)")
    if name == "guided" and not has_guided:
        raise DiffrenError(f"{bundle.path}: bundle has no gbuffer_decoder + {GUIDED_GBUFFER_GRAPH} graphs for "
                           f"--gbuffer-decoder guided (export one from a `diffren train guided-gbuffer-decoder` checkpoint)")
    t = timer if timer is not None else codec.timer
    if name == "guided":
        return GuidedGBufferDecoder(bundle, codec.batch, t)
    if name == "joint":
        return JointGBufferDecoder(bundle, codec.batch, t)
    return PerBufferDecoder(codec, timer)


def gbuffer_guide(base: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Joint-decoder codes ``[n, H, W, 9]`` + normalised frames ``[n, H, W, 3]`` → ``[n, H, W, 15]``
    (the codes, then runtime/encodings.py frame_encodings)."""
    return np.concatenate([np.asarray(base, np.float32), frame_encodings(rgb)], axis=-1)


#: The inverse renderer's guided G-buffer decoder (issue 12) and its full-resolution input:
#: the joint G-buffer decoder's output codes (runtime/contract.py GBUFFER_DECODER_SLICES, in
#: [−1, 1]; the graph's output starts at them: zero-initialised residual) and the
#: exposure-normalised input frames in two encodings, 2·tonemap − 1 and the env maps' log
#: encoding 2·clip(sRGB(log1p(x)/log1p(10⁴))) − 1 (runtime/encodings.py).
GUIDED_GBUFFER_GRAPH = "guided_gbuffer_decoder"


GBUFFER_GUIDE_LAYOUT: dict[str, int] = {"base": 9, "frame_ldr": 3, "frame_log": 3}


GBUFFER_GUIDE_CHANNELS = sum(GBUFFER_GUIDE_LAYOUT.values())


class GuidedGBufferDecoder:
    """G-buffers decoded by the bundle's joint ``gbuffer_decoder`` and refined at full resolution by
    ``guided_gbuffer_decoder``, which reads the input frames (``guide["rgb"]``, exposure-normalised
    by the decompose stage) beside the latents: edges and texture come from the pixels that have them."""

    name = "guided"
    joint = True

    def __init__(self, bundle: Bundle, batch: int = 8, timer: StageTimer | None = None):

        self.bundle, self.batch = bundle, max(1, int(batch))
        self.timer = timer if timer is not None else StageTimer()
        self._joint = JointGBufferDecoder(bundle, batch, self.timer)

    def decode(self, lats: dict, pads: tuple, size: tuple[int, int, int], alpha_out=None, guide: dict | None = None):

        if guide is None or guide.get("rgb") is None:
            raise ValueError("the guided G-buffer decoder needs the input frames (guide['rgb'])")
        F, H, W = size
        names = [b for b in GBUFFERS if b in lats]
        out = {b: _empty(size, b) for b in names}
        t, b_, l, r = pads
        with self.timer.stage("+".join(names) + ": guided decode"):
            for i in range(0, F, self.batch):
                n = min(self.batch, F - i)
                packed = pack_gbuffer_latents({b: lats[b][i:i + n] for b in names})
                base = self.bundle.run(self._joint.graph, {"latents": packed})["gbuffers"]  # [n, 9, Hp, Wp]
                base = finite(self._joint.graph, np.asarray(base, np.float32)).transpose(0, 2, 3, 1)
                rgb = np.pad(guide["rgb"][i:i + n], ((0, 0), (t, b_), (l, r), (0, 0)),
                             mode="reflect" if min(H, W) > 1 else "edge")
                g = gbuffer_guide(base, rgb).transpose(0, 3, 1, 2)
                img = self.bundle.run(GUIDED_GBUFFER_GRAPH, {"latents": packed, "guide": np.ascontiguousarray(g)})
                img = crop_frames(finite(GUIDED_GBUFFER_GRAPH, np.asarray(img["gbuffers"], np.float32))
                                  .transpose(0, 2, 3, 1), pads)
                for b in names:
                    out[b][i:i + n] = buffer_from_image(b, img[..., contract.GBUFFER_DECODER_SLICES[b]], i, alpha_out)
        return out
