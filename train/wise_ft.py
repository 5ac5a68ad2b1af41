"""Weight-space ensembling of a fine-tuned checkpoint with the one it was fine-tuned from
(WiSE-FT, Wortsman et al., "Robust fine-tuning of zero-shot models", CVPR 2022):

    θ(α) = (1 − α) · θ_base + α · θ_tuned

A network fine-tuned on new scenes gains there and may lose what the base did well elsewhere
(here: the forward decoder fine-tuned on the v3 generator's scenes flickers more on footage);
α between 0 and 1 trades the two at no training cost. Both checkpoints must be of one class
and configuration (a fine-tune keeps them). Floating-point tensors are interpolated; integer
buffers (counters) are the tuned one's.

    diffren train wise-ft --base CKPT_DIR --tuned CKPT_DIR --name NAME --alpha A --out CKPT_DIR
"""
from __future__ import annotations

from pathlib import Path

import torch

from diffren.runtime.errors import DiffrenError

from .checkpoint import load_checkpoint, read_checkpoint_meta, save_checkpoint


def interpolate_state(base: dict, tuned: dict, alpha: float) -> dict:
    """``(1 − alpha) · base + alpha · tuned`` for every floating-point tensor; the tuned value otherwise."""
    if set(base) != set(tuned):
        odd = sorted(set(base) ^ set(tuned))[:4]
        raise DiffrenError(f"wise-ft: the checkpoints hold different tensors ({odd} …)")
    out = {}
    for k, t in tuned.items():
        b = base[k]
        if b.shape != t.shape:
            raise DiffrenError(f"wise-ft: {k} is {tuple(b.shape)} in the base and {tuple(t.shape)} in the tuned one")
        if t.is_floating_point():
            out[k] = (b.double() * (1.0 - alpha) + t.double() * alpha).to(t.dtype)
        else:
            out[k] = t.clone()
    return out


def wise_ft(base: str | Path, tuned: str | Path, name: str, alpha: float, out: str | Path,
            command: list[str] | None = None) -> dict:
    """Write ``out/name`` = the interpolation of ``base/name`` and ``tuned/name`` at ``alpha``."""
    if not 0.0 <= alpha <= 1.0:
        raise DiffrenError(f"wise-ft: --alpha must be in [0, 1], got {alpha}")
    mb, mt = read_checkpoint_meta(base, name), read_checkpoint_meta(tuned, name)
    if mb["class"] != mt["class"] or mb["config"] != mt["config"]:
        raise DiffrenError(f"wise-ft: {base}/{name} ({mb['class']}) and {tuned}/{name} ({mt['class']}) differ in "
                           f"class or configuration; interpolate a fine-tune with its starting point")
    model_b, _, _ = load_checkpoint(base, name)
    model_t, config, extra_t = load_checkpoint(tuned, name)
    with torch.no_grad():
        model_t.load_state_dict(interpolate_state(model_b.state_dict(), model_t.state_dict(), alpha))
    extra = {"wise_ft": {"base": str(base), "tuned": str(tuned), "alpha": alpha, "command": command},
             "tuned_extra": extra_t}
    save_checkpoint(out, name, model_t, config, extra)
    return {"out": str(out), "name": name, "alpha": alpha, "class": mt["class"]}


__all__ = ("interpolate_state", "wise_ft")
