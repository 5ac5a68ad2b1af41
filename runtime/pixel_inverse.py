"""The full-resolution inverse network's input and output conventions (one definition; train/ and
export/ import it, the runtime builds its inputs and reads its outputs with it).

``pixel_inverse`` graph: x ``[B·F, INPUT_CHANNELS, H, W]`` (H, W multiples of :data:`MULTIPLE`),
frames ``B·F`` with the clip length ``F`` given by the ``frames`` input (``[1]`` int64) → raw
``[B·F, OUTPUT_CHANNELS, H, W]``; :func:`decode_outputs` turns them into G-buffers.

Input channels, per pixel (:data:`INPUT_LAYOUT`):

* ``frames`` (6): the exposure-normalised frames' two encodings (2·tonemap − 1 and the log
  encoding, runtime/guided.py frame_encodings) — the frames are scaled so that their median lit
  luminance is ``reference`` (runtime/hints.py frame_exposure_scale): decompose(c·V) = decompose(V);
* ``rays`` (3): the camera-space unit ray of the pixel centre (runtime/geometry.py camera_rays), from
  the clip's field of view (footage: the assumed 40°) — what a normal's camera-space direction is
  measured against;
* ``hint_depth``, ``hint_confidence`` (2): a geometry hint from the clip's own motion (log depth
  relative to its median, and a confidence in [0, 1]); zero where no hint is given.

Output channels (:data:`OUTPUT_LAYOUT`): albedo as its sRGB code (sigmoid), the camera-space normal
(normalised), log depth up to a per-frame shift, roughness (sigmoid), the metallic logit and the
coverage logit (a surface, not the env map's background, at the pixel).
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.encodings import srgb_decode
from diffren.runtime.geometry import camera_rays

#: Spatial multiple the network needs (five levels of stride-2 downsampling).
MULTIPLE = 16
INPUT_LAYOUT: tuple[tuple[str, int], ...] = (("frames", 6), ("rays", 3), ("hint_depth", 1), ("hint_confidence", 1))
INPUT_CHANNELS = sum(c for _, c in INPUT_LAYOUT)
OUTPUT_LAYOUT: tuple[tuple[str, int], ...] = (("albedo", 3), ("normal", 3), ("depth", 1), ("roughness", 1),
                                              ("metallic", 1), ("coverage", 1))
OUTPUT_CHANNELS = sum(c for _, c in OUTPUT_LAYOUT)
#: Exposure the network is trained at: the frames' median lit luminance after normalisation.
EXPOSURE_REFERENCE = 0.15


def channel_slices(layout) -> dict[str, slice]:
    out, i = {}, 0
    for name, c in layout:
        out[name] = slice(i, i + c)
        i += c
    return out


IN = channel_slices(INPUT_LAYOUT)
OUT = channel_slices(OUTPUT_LAYOUT)


def normalise_exposure(rgb: np.ndarray, reference: float = EXPOSURE_REFERENCE) -> np.ndarray:
    """Frames ``[F, H, W, 3]`` scaled so that their median lit luminance is ``reference``."""
    from diffren.runtime.shading.hints import frame_exposure_scale

    return (np.asarray(rgb, np.float32) * np.float32(reference / frame_exposure_scale(rgb))).astype(np.float32)


def network_inputs(rgb: np.ndarray, fovs: np.ndarray, hint_depth: np.ndarray | None = None,
                   hint_confidence: np.ndarray | None = None, reference: float = EXPOSURE_REFERENCE) -> np.ndarray:
    """HDR frames ``[F, H, W, 3]`` (any exposure) and per-frame vertical fields of view ``[F]`` →
    the network input ``[F, INPUT_CHANNELS, H, W]`` float32. The hint, where given, is ``[F, H, W]``."""
    from diffren.runtime.encodings import frame_encodings

    rgb = np.asarray(rgb, np.float32)
    F, H, W = rgb.shape[:3]
    x = np.zeros((F, H, W, INPUT_CHANNELS), np.float32)
    x[..., IN["frames"]] = frame_encodings(normalise_exposure(rgb, reference))
    for f in range(F):
        x[f, ..., IN["rays"]] = camera_rays(H, W, float(fovs[f]))
    if hint_depth is not None:
        if hint_confidence is None:
            raise ValueError("a depth hint needs its confidence")
        x[..., IN["hint_depth"]] = np.asarray(hint_depth, np.float32)[..., None]
        x[..., IN["hint_confidence"]] = np.clip(np.asarray(hint_confidence, np.float32), 0.0, 1.0)[..., None]
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def sigmoid(x: np.ndarray) -> np.ndarray:
    return (0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, np.float32)))).astype(np.float32)


def decode_outputs(raw: np.ndarray) -> dict[str, np.ndarray]:
    """Raw outputs ``[F, OUTPUT_CHANNELS, H, W]`` → unpremultiplied buffers ``[F, H, W, C]``: linear
    albedo, unit normals, depth Z = exp(log depth − its per-frame median) (relative, median 1),
    roughness, metallic probability and the coverage probability (``alpha``)."""
    r = np.asarray(raw, np.float32).transpose(0, 2, 3, 1)
    n = r[..., OUT["normal"]]
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
    logz = r[..., OUT["depth"]]
    logz = logz - np.median(logz.reshape(len(r), -1), axis=1)[:, None, None, None]
    return {
        "albedo": srgb_decode(sigmoid(r[..., OUT["albedo"]])),
        "normal": n.astype(np.float32),
        "depth": np.exp(np.clip(logz, -20.0, 20.0)).astype(np.float32),
        "roughness": sigmoid(r[..., OUT["roughness"]]),
        "metallic": sigmoid(r[..., OUT["metallic"]]),
        "alpha": sigmoid(r[..., OUT["coverage"]]),
    }
