"""The full-resolution inverse network as a decompose part: frames → G-buffers in one pass.

:class:`PixelInverseEstimator` runs the bundle's optional ``pixel_inverse`` graph
(train/pixel_inverse.py; inputs and outputs per runtime/pixel_inverse.py) over windows of ``window``
frames: the frames are exposure-normalised, paired with their camera rays (the clip's fields of view,
footage's assumed 40°) and padded to the network's multiple; the outputs are decoded and premultiplied
by the estimated coverage (or the given one), as every decompose path returns them (DESIGN §3.2).
Depth is relative (per-frame median 1), as the latent paths' relative depth is.
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.checks import finite
from diffren.runtime.diffusion.windows import crop_frames, pad_frames
from diffren.runtime.models.bundle import Bundle
from diffren.runtime.pixel_inverse import MULTIPLE, decode_outputs, network_inputs
from diffren.runtime.timing import StageTimer

#: The bundle graph.
PIXEL_INVERSE_GRAPH = "pixel_inverse"
#: Where the estimated coverage counts as covered, for a bundle whose ``pixel_inverse`` manifest entry names
#: no ``coverage_threshold`` (the threshold belongs to the weights: `python experiments/coverage_threshold.py
#: SPLITS --bundle B --set` chooses it on tuning splits and writes it into B's manifest; the shipped bundle's,
#: results/coverage_threshold.md). 0.4 is what the first bundles with the graph were chosen at.
COVERAGE_THRESHOLD = 0.4


def coverage_threshold(bundle: Bundle) -> float:
    """The bundle's coverage threshold for its ``pixel_inverse`` graph (:data:`COVERAGE_THRESHOLD` where its
    manifest names none)."""
    entry = bundle.manifest.get("graphs", {}).get(PIXEL_INVERSE_GRAPH, {})
    return float(entry.get("coverage_threshold", COVERAGE_THRESHOLD))


class PixelInverseEstimator:
    """HDR frames ``[F, H, W, 3]`` → unpremultiplied buffers and the coverage (``alpha``)."""

    def __init__(self, bundle: Bundle, window: int = 8, timer: StageTimer | None = None):
        self.bundle, self.window = bundle, max(1, int(window))
        self.timer = timer if timer is not None else StageTimer()

    def __call__(self, rgb: np.ndarray, fovs: np.ndarray, hint_depth: np.ndarray | None = None,
                 hint_confidence: np.ndarray | None = None) -> dict[str, np.ndarray]:
        rgb = np.asarray(rgb, np.float32)
        F = rgb.shape[0]
        with self.timer.stage("pixel inverse: inputs"):
            x = network_inputs(rgb, fovs, hint_depth, hint_confidence).transpose(0, 2, 3, 1)
            xp, pads = pad_frames(x, MULTIPLE)
            xp = np.ascontiguousarray(xp.transpose(0, 3, 1, 2))
        raws = []
        with self.timer.stage("pixel inverse: network"):
            for i in range(0, F, self.window):
                n = min(self.window, F - i)
                out = self.bundle.run(PIXEL_INVERSE_GRAPH, {"x": xp[i:i + n], "frames": np.array([n], np.int64)})["raw"]
                raws.append(finite(PIXEL_INVERSE_GRAPH, np.asarray(out, np.float32)))
        raw = np.concatenate(raws).transpose(0, 2, 3, 1)
        return decode_outputs(np.ascontiguousarray(crop_frames(raw, pads).transpose(0, 3, 1, 2)))


def premultiplied(buffers: dict[str, np.ndarray], alpha: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The estimator's buffers premultiplied by the coverage (the given ``alpha`` ``[F, H, W, 1]``,
    else the estimated one, hardened at :data:`COVERAGE_THRESHOLD`), with ``alpha`` itself."""
    a = (buffers["alpha"] > COVERAGE_THRESHOLD).astype(np.float32) if alpha is None else np.asarray(alpha, np.float32)
    out = {k: (v * a).astype(np.float32) for k, v in buffers.items() if k != "alpha"}
    out["alpha"] = a
    return out
