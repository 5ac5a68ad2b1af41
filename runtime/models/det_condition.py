"""The det. inverse UNet's full-resolution pixel condition: the frames' encodings moved
space-to-depth onto the latent grid, beside the RGB latent (manifest ``det_pixel_channels``)."""
from __future__ import annotations

import numpy as np

from diffren.runtime import contract
from diffren.runtime.diffusion.windows import pad_frames
from diffren.runtime.encodings import frame_encodings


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
