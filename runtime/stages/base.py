"""What every post-stage of a decomposition shares: ``stage(buffers, ctx) -> (buffers, record)``.

``buffers`` is the estimate in the clip convention (surface values, before the coverage is imposed
until the coverage step, after it for the albedo gain), with its coverage as ``"alpha"`` where one is
known (given with the frames, or estimated from the decoded normal). A stage returns new buffers
(the input dict is left as it was) and a record of what it did for clip.json (an object with
``key`` and ``to_json()``), or None where it did not run or has nothing to say beyond its option.
``ctx`` (:class:`StageContext`) holds what stages read besides the buffers.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from diffren.runtime.timing import StageTimer


@dataclass
class StageContext:
    """What the post-stages read besides the buffers.

    ``rgb``: the frames as the networks saw them (exposure-normalised), ``[F, H, W, 3]``;
    ``options``: the decomposition's options (runtime/pipelines/decompose.py ``DecomposeOptions``:
    each stage reads its own mode there, and ``det``); ``cameras``: the clip's (None: unknown);
    ``alpha_given``: the coverage came with the frames (the ensemble averages estimated ones only);
    ``estimate(rgb, alpha, hint)``: the networks' pass again, on other frames (the mirror ensemble), with
    ``hint`` the pixel network's geometry hint channels transformed as those frames are (None: none);
    ``hint``: the hint channels (depth, confidence ``[F, H, W]``) the first pass read, None where it read none;
    ``frames``: the frames as given (the albedo gain fits against them); ``light``: the light they
    were captured under (runtime/stages/albedo_gain.py ``SourceLight``; None: not known);
    ``threads``: CPU threads a stage may use; ``timer``: where each stage records its seconds;
    ``geometry_cameras``: the cameras of the multi-view stages (the clip's, or for footage the poses estimated
    from its frames: runtime/stages/footage_poses.py; None: the clip's)."""

    rgb: np.ndarray
    options: Any
    timer: StageTimer
    cameras: Any = None
    alpha_given: bool = False
    estimate: Callable[..., tuple[dict, np.ndarray | None]] | None = None
    frames: np.ndarray | None = None
    light: Any = None
    threads: int = 1
    geometry_cameras: Any = None
    hint: tuple | None = None

    @property
    def n_frames(self) -> int:
        return int(self.rgb.shape[0])


def split_alpha(buffers: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """(the G-buffers of ``buffers``, its coverage ``"alpha"`` or None)."""
    return {b: v for b, v in buffers.items() if b != "alpha"}, buffers.get("alpha")


def with_alpha(buffers: dict[str, np.ndarray], alpha: np.ndarray | None) -> dict[str, np.ndarray]:
    """``buffers`` with the coverage ``alpha`` as ``"alpha"`` (none where ``alpha`` is None)."""
    out = {b: v for b, v in buffers.items() if b != "alpha"}
    if alpha is not None:
        out["alpha"] = alpha
    return out


__all__ = ("StageContext", "split_alpha", "with_alpha")
