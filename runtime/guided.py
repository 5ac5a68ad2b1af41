"""The forward renderer's guided decoding: radiance hints in, full-resolution HDR frames out.

Two parts of the render stage (runtime/render.py), one job each:

* :class:`HintGuide` computes, once per render, the guided decoder's full-resolution input
  (runtime/hints.py: radiance hints of the exposure-normalised env map + the G-buffers,
  :data:`runtime.hints.GUIDE_LAYOUT`) and puts it in the stage's ``guide``;
* :class:`GuidedFrameDecoder` runs the bundle's ``guided_decoder`` graph
  (train/guided_decoder.py) on the denoised latent and that input, ``batch`` frames at a
  time, and maps its tone-mapped output back to radiance. The graph's last layer was
  zero-initialised on the classic composite, so what it returns is the composite plus the
  residual training taught it.

Exposure: the render stage normalises the env map by one scalar k (runtime/hints.py
:func:`exposure_scale`, manifest ``exposure_reference``) before the env encoder and the
hints; the decoder's output is at that normalised exposure and the stage divides it by k.
"""
from __future__ import annotations

import numpy as np

from . import contract
from .bundle import Bundle
from .checks import finite
from .encodings import rgb_decode
from .formats import Camera
from .hints import GUIDE_CHANNELS, guided_inputs, radiance_hints
from .timing import StageTimer
from .windows import crop_frames, pad_frames

#: The bundle graph of the guided decoder.
GUIDED_GRAPH = "guided_decoder"
#: The inverse renderer's guided G-buffer decoder (issue 12) and its full-resolution input:
#: the joint G-buffer decoder's output codes (runtime/contract.py GBUFFER_DECODER_SLICES, in
#: [−1, 1]; the graph's output starts at them: zero-initialised residual) and the
#: exposure-normalised input frames in two encodings, 2·tonemap − 1 and the env maps' log
#: encoding 2·clip(sRGB(log1p(x)/log1p(10⁴))) − 1 (runtime/encodings.py).
GUIDED_GBUFFER_GRAPH = "guided_gbuffer_decoder"
GBUFFER_GUIDE_LAYOUT: dict[str, int] = {"base": 9, "frame_ldr": 3, "frame_log": 3}
GBUFFER_GUIDE_CHANNELS = sum(GBUFFER_GUIDE_LAYOUT.values())
#: Frame decoders of the render stage: "guided" (this module) or "vae" (the VAE's decoder).
FRAME_DECODERS = ("guided", "vae")
#: Vertical field of view assumed for hints when cameras come as bare matrices (DESIGN §3.1 default).
DEFAULT_FOV_Y_DEG = 40.0


def camera_fovs(cameras, F: int) -> np.ndarray:
    """Per-frame vertical field of view: from :class:`Camera` objects, else :data:`DEFAULT_FOV_Y_DEG`."""
    if cameras is not None and not isinstance(cameras, np.ndarray) and len(cameras) == F \
            and all(isinstance(c, Camera) for c in cameras):
        return np.asarray([float(c.fov_y_deg) for c in cameras])
    return np.full(F, DEFAULT_FOV_Y_DEG)


class HintGuide:
    """The guided decoder's input ``guide["guide"]`` ``[F, H, W, GUIDE_CHANNELS]`` from the stage's
    G-buffers and its (normalised) env map ``guide["env"]``, at ``guide["hint_quality"]``
    (runtime/hints.py HintQuality; absent: the default); stage "render: radiance hints".
    ``threads``: CPU threads of the shadow march (the bundle's; the hints do not depend on it)."""

    def __init__(self, timer: StageTimer, threads: int = 1):
        self.timer, self.threads = timer, max(1, int(threads))

    def compute(self, guide: dict, cams: np.ndarray, rots: np.ndarray, fovs: np.ndarray) -> np.ndarray:
        gb = {k: v for k, v in guide["gbuffers"].items() if v is not None}
        with self.timer.stage("render: radiance hints"):
            hints = radiance_hints(gb, guide["env"], cams, fovs, rots, gb.get("alpha"), guide.get("hint_quality"),
                                   threads=self.threads)
            return guided_inputs(hints, gb, gb.get("alpha"))


class GuidedFrameDecoder:
    """Scaled latent ``[F, 4, h, w]`` + ``guide["guide"]`` → radiance ``[F, H, W, 3]`` (at the
    normalised exposure), with the bundle's ``guided_decoder`` graph."""

    name = "guided"
    needs_hints = True

    def __init__(self, bundle: Bundle, timer: StageTimer, batch: int = 8):
        self.bundle, self.timer, self.batch = bundle, timer, max(1, int(batch))

    def decode(self, lat: np.ndarray, pads: tuple, size: tuple[int, int, int], guide: dict | None = None) -> np.ndarray:
        F, H, W = size
        g = guide["guide"]
        if g.shape != (F, H, W, GUIDE_CHANNELS):
            raise ValueError(f"guided decoder: guide of shape {g.shape}, expected {(F, H, W, GUIDE_CHANNELS)}")
        m = 8
        out = np.empty((F, H, W, 3), np.float32)
        with self.timer.stage("render: guided decode"):
            for i in range(0, F, self.batch):
                gp, p = pad_frames(g[i:i + self.batch], m)
                if tuple(p) != tuple(pads):
                    gp = np.pad(g[i:i + self.batch], ((0, 0), (pads[0], pads[1]), (pads[2], pads[3]), (0, 0)),
                                mode="reflect" if min(H, W) > 1 else "edge")
                y = self.bundle.run(GUIDED_GRAPH, {"latent": np.ascontiguousarray(lat[i:i + self.batch], np.float32),
                                                   "guide": np.ascontiguousarray(gp.transpose(0, 3, 1, 2))})["image"]
                y = crop_frames(finite(GUIDED_GRAPH, np.asarray(y, np.float32)).transpose(0, 2, 3, 1), pads)
                out[i:i + len(y)] = rgb_decode(2.0 * np.clip(y, 0.0, 1.0) - 1.0)
        return out


def gbuffer_guide(base: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Joint-decoder codes ``[n, H, W, 9]`` + normalised frames ``[n, H, W, 3]`` → ``[n, H, W, 15]``."""
    from .encodings import srgb_encode, tonemap

    # both encodings saturate long before float16's largest value (a cache may store frames as
    # float16, where a bright texel × the exposure factor overflows to inf): clamp there
    x = np.clip(np.asarray(rgb, np.float32), 0.0, 65504.0)
    log = np.clip(srgb_encode(np.clip(np.log1p(x) / np.log1p(10000.0), 0.0, 1.0)), 0.0, 1.0)
    return np.concatenate([np.asarray(base, np.float32), 2.0 * tonemap(x) - 1.0, 2.0 * log - 1.0], axis=-1)


def frame_encodings(rgb: np.ndarray) -> np.ndarray:
    """The frame channels of :func:`gbuffer_guide` alone: normalised frames ``[n, H, W, 3]`` →
    ``[n, H, W, 6]`` (2·tonemap − 1, then the log encoding)."""
    return gbuffer_guide(np.zeros(np.shape(rgb)[:-1] + (0,), np.float32), rgb)


def space_to_depth(x: np.ndarray, r: int) -> np.ndarray:
    """``[n, H, W, C]`` (H, W multiples of r) → ``[n, C·r², H/r, W/r]`` in pixel_unshuffle order."""
    n, H, W, C = x.shape
    if H % r or W % r:
        raise ValueError(f"space_to_depth: {H}×{W} is not a multiple of {r}")
    y = np.asarray(x, np.float32).reshape(n, H // r, r, W // r, r, C)
    return np.ascontiguousarray(y.transpose(0, 5, 2, 4, 1, 3)).reshape(n, C * r * r, H // r, W // r)


def det_pixel_cond(rgb: np.ndarray, multiple: int) -> np.ndarray:
    """Exposure-normalised HDR frames ``[F, H, W, 3]`` → the det. inverse UNet's pixel condition
    ``[1, F, contract.DET_PIXEL_CHANNELS, h, w]`` beside the RGB latent of the same frames: the
    encodings of :func:`frame_encodings`, padded to ``multiple`` as the latent's frames are, moved
    space-to-depth onto the latent grid (channel c·r² + i·r + j holds encoding channel c at pixel
    (r·y + i, r·x + j): torch's pixel_unshuffle order)."""
    enc, _ = pad_frames(frame_encodings(rgb), multiple)
    return space_to_depth(enc, contract.VAE_DOWNSAMPLE)[None]


class GuidedGBufferDecoder:
    """G-buffers decoded by the bundle's joint ``gbuffer_decoder`` and refined at full resolution by
    ``guided_gbuffer_decoder``, which reads the input frames (``guide["rgb"]``, exposure-normalised
    by the decompose stage) beside the latents: edges and texture come from the pixels that have them."""

    name = "guided"
    joint = True

    def __init__(self, bundle: Bundle, batch: int = 8, timer: StageTimer | None = None):
        from .decoders import JointGBufferDecoder

        self.bundle, self.batch = bundle, max(1, int(batch))
        self.timer = timer if timer is not None else StageTimer()
        self._joint = JointGBufferDecoder(bundle, batch, self.timer)

    def decode(self, lats: dict, pads: tuple, size: tuple[int, int, int], alpha_out=None, guide: dict | None = None):
        from . import contract
        from .decoders import _empty, buffer_from_image
        from .encodings import pack_gbuffer_latents
        from .formats import GBUFFERS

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


def make_frame_decoder(bundle: Bundle, codec, choice: str | None, timer: StageTimer):
    """The render stage's frame decoder: ``choice`` in :data:`FRAME_DECODERS`; None: "guided"
    where the bundle has the graph, else "vae"."""
    from .decoders import VAEFrameDecoder
    from .errors import DiffrenError

    has = bundle.has_graph(GUIDED_GRAPH)
    choice = choice if choice is not None else ("guided" if has else "vae")
    if choice not in FRAME_DECODERS:
        raise DiffrenError(f"frame decoder must be one of {', '.join(FRAME_DECODERS)}, got '{choice}'")
    if choice == "guided":
        if not has:
            raise DiffrenError(f"{bundle.path}: bundle has no {GUIDED_GRAPH} graph for --frame-decoder guided "
                               f"(export one from a `diffren train guided-decoder` checkpoint)")
        return GuidedFrameDecoder(bundle, timer, codec.batch)
    return VAEFrameDecoder(codec, timer)


__all__ = ("GUIDED_GRAPH", "GUIDED_GBUFFER_GRAPH", "GBUFFER_GUIDE_LAYOUT", "GBUFFER_GUIDE_CHANNELS", "gbuffer_guide",
           "GuidedGBufferDecoder", "make_frame_decoder", "FRAME_DECODERS", "DEFAULT_FOV_Y_DEG", "camera_fovs", "HintGuide", "GuidedFrameDecoder")
