"""Mixed precision for CPU training: bfloat16 autocast where this CPU runs it faster than float32.

The weights, the optimiser and the losses stay float32; only the network's forward runs under
``torch.autocast("cpu", torch.bfloat16)`` (convolutions and matmuls in bfloat16, norms and reductions
as autocast keeps them). Whether bfloat16 pays depends on the CPU: oneDNN has native bfloat16 kernels
with AVX-512 BF16 or AMX and emulates them on plain AVX-512, while on AVX2 only they are slower than
float32. So ``"auto"`` times a few training steps of the network both ways on the caller's own input and
keeps bfloat16 only where it is at least :data:`MIN_SPEEDUP` times as fast. The choice is per machine, and
the caller records it.
"""
from __future__ import annotations

import contextlib
import copy
import time
from typing import Callable

import torch

PRECISIONS = ("auto", "fp32", "bf16")
#: bfloat16 is kept only when a step is at least this much faster (a smaller gain is within timing noise
#: and not worth the coarser forward).
MIN_SPEEDUP = 1.15


def autocast(precision: str):
    """The forward's context for ``"fp32"`` (none) or ``"bf16"``."""
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    if precision == "fp32":
        return contextlib.nullcontext()
    raise ValueError(f"precision {precision!r}: expected fp32 or bf16 (auto is resolved by choose_precision)")


def _step_seconds(net: torch.nn.Module, forward: Callable[[torch.nn.Module], torch.Tensor], precision: str,
                  reps: int) -> float:
    best = float("inf")
    for i in range(reps + 1):  # the first one warms the kernels up and is not timed
        t0 = time.perf_counter()
        with autocast(precision):
            out = forward(net)
        out.float().square().mean().backward()
        if i:
            best = min(best, time.perf_counter() - t0)
    return best


def choose_precision(precision: str, net: torch.nn.Module, forward: Callable[[torch.nn.Module], torch.Tensor],
                     reps: int = 2) -> tuple[str, dict]:
    """Resolve ``precision`` ("auto", "fp32" or "bf16") for training ``net``; ``forward(net)`` runs one
    forward of a training batch. Returns the choice and what was measured (seconds per forward+backward,
    best of ``reps``, on a copy of ``net``: its weights and gradients are untouched)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if precision != "auto":
        return precision, {"chosen": precision, "how": "asked for"}
    probe = copy.deepcopy(net).train()
    try:
        fp32 = _step_seconds(probe, forward, "fp32", reps)
        bf16 = _step_seconds(probe, forward, "bf16", reps)
    except RuntimeError as e:  # no bfloat16 kernels for some layer on this CPU / build
        return "fp32", {"chosen": "fp32", "how": f"bf16 failed: {str(e)[:200]}"}
    chosen = "bf16" if fp32 >= MIN_SPEEDUP * bf16 else "fp32"
    return chosen, {"chosen": chosen, "fp32_s": round(fp32, 4), "bf16_s": round(bf16, 4),
                    "speedup": round(fp32 / bf16, 3), "min_speedup": MIN_SPEEDUP}
