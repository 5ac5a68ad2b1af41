"""The latent codec: images ↔ scaled latents with the bundle's VAE, and the inputs' encodings.

Latents are ``[B, F, 4, h, w]`` with h×w = H/8 × W/8 and are always *scaled*
(× manifest ``latent_scale``) outside the VAE. VAE runs are per image in batches of
``batch`` (memory stays flat as clips grow); inputs are encoded in streamed chunks
(:meth:`LatentCodec.encode_stream`) and outputs decoded batch by batch into their final
array (:meth:`LatentCodec.decode_into`), so the only O(F) arrays are the clip itself, its
latents and the outputs.

What is encoded here, each once per clip (DESIGN §5, "encode once, reuse"): the RGB frames
(the inverse model's condition, :meth:`LatentCodec.encode_rgb`) and the G-buffers (the
forward model's condition, :meth:`LatentCodec.encode_gbuffers`). More VAE-encoded
conditions (e.g. per-pixel shading hints) are images in [−1, 1] streamed through
:meth:`LatentCodec.encode_stream` the same way.
"""
from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from diffren.runtime import contract
from diffren.runtime.models.bundle import Bundle
from diffren.runtime.checks import finite
from diffren.runtime.encodings import depth_range, gbuffer_encode, pack_gbuffer_latents, rgb_encode
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.timing import StageTimer
from diffren.runtime.diffusion.windows import crop_frames, frame_pads, pad_frames

#: VAE choices → (encoder graph, decoder graph). "tiny": the distilled tiny VAE
#: (train/tiny_vae.py, same latent space, a fraction of the cost); "tiny-decoder": the full
#: encoder with the tiny decoder (decoding is the larger cost). Measured (README, results/):
#: on the shipped bundle the tiny VAE is within 0.6 dB of the full one on forward rendering
#: and better on normals, with 5.6× / 11× cheaper encode / decode, so it is the default
#: (:data:`DEFAULT_VAE`) wherever a bundle has it.
VAE_CHOICES: dict[str, tuple[str, str]] = {
    "full": ("vae_encoder", "vae_decoder"),
    "tiny-decoder": ("vae_encoder", "vae_decoder_tiny"),
    "tiny": ("vae_encoder_tiny", "vae_decoder_tiny"),
}
#: The VAE used when none is asked for: the first of these the bundle has.
DEFAULT_VAE = ("tiny", "full")


def choose_vae(bundle: Bundle, vae: str | None = None) -> str:
    """``vae`` checked against the bundle (its graphs must be there); None: the first of
    :data:`DEFAULT_VAE` the bundle has."""
    if vae is None:
        vae = next(v for v in DEFAULT_VAE if all(bundle.has_graph(g) for g in VAE_CHOICES[v]))
    if vae not in VAE_CHOICES:
        raise DiffrenError(f"vae must be one of {', '.join(VAE_CHOICES)}, got '{vae}'")
    missing = [g for g in VAE_CHOICES[vae] if not bundle.has_graph(g)]
    if missing:
        raise DiffrenError(f"{bundle.path}: bundle has no {' / '.join(missing)} graph for --vae {vae} "
                           f"(export one from a `diffren train vae-tiny` checkpoint)")
    return vae


class LatentCodec:
    """The VAE ``vae`` (:data:`VAE_CHOICES`) of ``bundle``, ``batch`` images per run;
    stages (``encode rgb``, the G-buffer encoding) are timed on ``timer``."""

    def __init__(self, bundle: Bundle, vae: str | None = None, batch: int = 8, timer: StageTimer | None = None):
        self.bundle = bundle
        self.vae = choose_vae(bundle, vae)
        #: the graphs this codec encodes and decodes with (per ``vae``)
        self.encoder_graph, self.decoder_graph = VAE_CHOICES[self.vae]
        self.batch = max(1, int(batch))
        self.timer = timer if timer is not None else StageTimer()

    def pads(self, height: int, width: int) -> tuple[int, int, int, int]:
        """The padding of ``height × width`` frames to the bundle's multiple."""
        return frame_pads(height, width, self.bundle.pad_multiple)

    # ---------------------------------------------------------------- VAE

    def encode_images(self, imgs: np.ndarray) -> np.ndarray:
        """Images ``[N, H, W, 3]`` in [−1, 1] (H, W multiples of 8) → scaled latents ``[N, 4, h, w]``."""
        imgs = np.asarray(imgs, np.float32)
        N, H, W, C = imgs.shape
        d = contract.VAE_DOWNSAMPLE
        if C != 3 or H % d or W % d:
            raise DiffrenError(f"encode_images: need [N, H, W, 3] with H, W multiples of {d}, got {imgs.shape}")
        out = []
        for i in range(0, N, self.batch):
            x = np.ascontiguousarray(imgs[i:i + self.batch].transpose(0, 3, 1, 2))  # [n, 3, H, W]
            out.append(self.bundle.run(self.encoder_graph, {"image": x})["latent"].astype(np.float32))
        lat = np.concatenate(out, axis=0) * np.float32(self.bundle.latent_scale)  # [N, 4, h, w]
        return finite(self.encoder_graph, lat)

    def encode_stream(self, chunks: Iterable[np.ndarray]) -> np.ndarray:
        """Scaled latents ``[N, 4, h, w]`` of images arriving as chunks ``[n, H, W, 3]`` (as
        :meth:`encode_images`), run in VAE batches of ``batch`` across chunk boundaries: the
        same batches as one call on the concatenation, without holding it."""
        out, pending = [], []
        for c in chunks:
            pending.append(np.asarray(c, np.float32))
            n = sum(len(p) for p in pending)
            while n >= self.batch:
                cat = np.concatenate(pending) if len(pending) > 1 else pending[0]
                out.append(self.encode_images(cat[:self.batch]))
                pending = [cat[self.batch:]] if n > self.batch else []
                n -= self.batch
        if pending:
            out.append(self.encode_images(np.concatenate(pending)))
        return np.concatenate(out, axis=0)

    def decode_latents(self, lat: np.ndarray) -> np.ndarray:
        """Scaled latents ``[N, 4, h, w]`` → images ``[N, 8h, 8w, 3]`` (nominally in [−1, 1])."""
        lat = np.asarray(lat, np.float32) / np.float32(self.bundle.latent_scale)
        out = []
        for i in range(0, lat.shape[0], self.batch):
            img = self.bundle.run(self.decoder_graph, {"latent": np.ascontiguousarray(lat[i:i + self.batch])})["image"]
            out.append(np.asarray(img, np.float32).transpose(0, 2, 3, 1))  # [n, H, W, 3]
        return finite(self.decoder_graph, np.concatenate(out, axis=0))

    def decode_into(self, lat: np.ndarray, pads: tuple, out: np.ndarray,
                    fn: Callable[[np.ndarray, int], np.ndarray]) -> np.ndarray:
        """Decode scaled latents ``[F, 4, h, w]`` in VAE batches of ``batch`` frames, crop each
        batch to the frame size and store ``fn(images [n, H, W, 3], i)`` into ``out[i:i + n]``:
        no full-clip intermediate image is held."""
        for i in range(0, lat.shape[0], self.batch):
            img = crop_frames(self.decode_latents(lat[i:i + self.batch]), pads)
            out[i:i + len(img)] = fn(img, i)
        return out

    # ---------------------------------------------------------------- the inputs' encodings

    def encode_rgb(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]]:
        """Checked HDR frames ``[F, H, W, 3]`` → (the scaled RGB latent ``[1, F, 4, h, w]``, padding).

        Encoded in streamed chunks of ``batch`` frames (tone map + pad per chunk)."""
        F, H, W, _ = rgb.shape
        m = self.bundle.pad_multiple
        pads = self.pads(H, W)
        with self.timer.stage("encode rgb"):
            lat = self.encode_stream(pad_frames(rgb_encode(rgb[i:i + self.batch]), m)[0]
                                     for i in range(0, F, self.batch))
        return lat[None], pads

    def encode_gbuffers(self, arrays: dict[str, np.ndarray], alpha: np.ndarray | None = None,
                        stage: str = "encode g-buffers") -> tuple[np.ndarray, tuple, tuple[int, int, int]]:
        """Checked G-buffers ``{buffer: [F, H, W, C]}`` (a non-empty subset of GBUFFERS, one
        size) and their coverage → (cond ``[1, F, 5·(4+1), h, w]``: per buffer 4 latent
        channels then its mask, zeros + mask 0 for a missing buffer; the padding; (F, H, W)).

        Depth is normalised per clip (:func:`runtime.encodings.depth_range` over ``alpha``).
        """
        present = [b for b in GBUFFERS if b in arrays]
        F, H, W = arrays[present[0]].shape[:3]
        m = self.bundle.pad_multiple
        pads = self.pads(H, W)

        # a frame equal to the one before it (a constant buffer, e.g. no metal; a fixed camera) is not
        # encoded again: source[j] is the encoded image that frame j of the buffer-major order takes
        source: list[int] = []

        def chunks():  # buffer-major, ``batch`` frames at a time, repeats left out
            n = 0
            for b in present:
                nf = depth_range(arrays[b], alpha) if b == "depth" else None
                prev = None
                for i in range(0, F, self.batch):
                    img = pad_frames(gbuffer_encode(b, arrays[b][i:i + self.batch], nf,
                                                    alpha[i:i + self.batch] if b == "depth" and alpha is not None else None), m)[0]
                    keep = []
                    for j in range(len(img)):
                        if prev is not None and np.array_equal(img[j], prev):
                            source.append(n - 1)
                        else:
                            keep.append(j)
                            source.append(n)
                            n += 1
                        prev = img[j]
                    if keep:
                        yield img[keep]

        with self.timer.stage(stage):
            lat = self.encode_stream(chunks())[np.asarray(source)]  # [len(present)·F, 4, h, w]
        cond = pack_gbuffer_latents({b: lat[i * F:(i + 1) * F] for i, b in enumerate(present)})[None]
        return cond, pads, (F, H, W)


__all__ = ("VAE_CHOICES", "DEFAULT_VAE", "choose_vae", "LatentCodec")
