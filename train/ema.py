"""The exponential moving average of a module's weights that every trainer keeps (and checkpoints)."""
from __future__ import annotations

import copy

import torch


class EMA:
    """Exponential moving average of a module's parameters and buffers."""

    def __init__(self, model: torch.nn.Module, decay: float, ema_model: torch.nn.Module | None = None):
        self.decay = float(decay)
        self.model = ema_model if ema_model is not None else copy.deepcopy(model)
        self.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1.0 + step) / (10.0 + step))
        for pe, p in zip(self.model.parameters(), model.parameters()):
            pe.lerp_(p.detach(), 1.0 - d)
        for be, b in zip(self.model.buffers(), model.buffers()):
            be.copy_(b)
