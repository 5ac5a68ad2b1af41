"""The forward renderer's frame decoders: radiance hints in, full-resolution HDR frames out.

Parts of the render stage (runtime/pipelines/render.py), one job each:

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

from diffren.runtime.checks import finite
from diffren.runtime.diffusion.windows import crop_frames, pad_frames
from diffren.runtime.encodings import rgb_decode
from diffren.runtime.errors import DiffrenError
from diffren.runtime.models.bundle import Bundle
from diffren.runtime.models.codec import LatentCodec
from diffren.runtime.shading.hints import GUIDE_CHANNELS, guided_inputs, radiance_hints
from diffren.runtime.timing import StageTimer


#: The bundle graph of the guided decoder.
GUIDED_GRAPH = "guided_decoder"


#: Frame decoders of the render stage: "guided" (this module) or "vae" (the VAE's decoder).
FRAME_DECODERS = ("guided", "vae")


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


def make_frame_decoder(bundle: Bundle, codec, choice: str | None, timer: StageTimer):
    """The render stage's frame decoder: ``choice`` in :data:`FRAME_DECODERS`; None: "guided"
    where the bundle has the graph, else "vae"."""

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


class VAEFrameDecoder:
    """Rendered frames decoded with the VAE's decoder: latent → [−1, 1] image → HDR radiance."""

    name = "vae"
    needs_hints = False

    def __init__(self, codec: LatentCodec, timer: StageTimer | None = None, stage: str = "render: vae decode"):
        self.codec, self.stage = codec, stage
        self.timer = timer if timer is not None else codec.timer

    def decode(self, lat: np.ndarray, pads: tuple, size: tuple[int, int, int], guide: dict | None = None) -> np.ndarray:
        with self.timer.stage(self.stage):
            return self.codec.decode_into(lat, pads, np.empty(tuple(size) + (3,), np.float32),
                                          lambda img, i: rgb_decode(img))
