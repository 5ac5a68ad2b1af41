"""The full-resolution video inverse network: frames (+ rays, + a geometry hint) → G-buffers.

An encoder–decoder over the input frames themselves (not the VAE's 8× latents): five levels
whose first runs at the frame's resolution, skip connections from every level, temporal
self-attention across the clip's frames at the two coarsest levels and spatial self-attention at
the coarsest. Inputs and outputs follow runtime/pixel_inverse.py (INPUT_LAYOUT, OUTPUT_LAYOUT).

``forward(x, frames)``: x ``[B·F, INPUT_CHANNELS, H, W]``, ``frames`` = F (an int or a 0-d/1-element
tensor, so the ONNX graph takes it as an input) → raw ``[B·F, OUTPUT_CHANNELS, H, W]``. With F = 1
the temporal layers see one frame: the per-frame variant of the same weights.

The hint channels' first convolution weights start at zero (as the forward renderer's hints
did): a network trained without hints is unchanged by adding them.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from diffren.runtime.pixel_inverse import IN, INPUT_CHANNELS, OUT, OUTPUT_CHANNELS

from .layers import Downsample, ResBlock, SpatialSelfAttention, group_norm
from .unet import TemporalAttention


@dataclass(frozen=True)
class PixelInverseConfig:
    widths: tuple[int, ...] = (16, 32, 64, 128, 192)
    enc_blocks: tuple[int, ...] = (1, 1, 2, 2, 2)
    dec_blocks: tuple[int, ...] = (1, 1, 1, 2, 2)
    temporal_levels: tuple[int, ...] = (3, 4)
    spatial_attention_levels: tuple[int, ...] = (4,)
    head_channels: int = 32
    in_channels: int = INPUT_CHANNELS
    out_channels: int = OUTPUT_CHANNELS


class _Level(nn.Module):
    """ResBlocks, each followed by temporal (and spatial) attention where the level has them."""

    def __init__(self, c_in: int, c_out: int, n: int, temporal: bool, spatial: bool, head: int):
        super().__init__()
        self.blocks = nn.ModuleList([ResBlock(c_in if i == 0 else c_out, c_out) for i in range(n)])
        self.temporal = nn.ModuleList([TemporalAttention(c_out, head) for _ in range(n)]) if temporal else None
        self.spatial = nn.ModuleList([SpatialSelfAttention(c_out, head) for _ in range(n)]) if spatial else None

    def forward(self, x: torch.Tensor, B) -> torch.Tensor:
        for i, blk in enumerate(self.blocks):
            x = blk(x)
            if self.spatial is not None:
                x = self.spatial[i](x)
            if self.temporal is not None:
                x = self.temporal[i](x, B)
        return x


class PixelInverseNet(nn.Module):
    def __init__(self, config: PixelInverseConfig = PixelInverseConfig()):
        super().__init__()
        self.config = c = config
        w = c.widths
        L = len(w)
        self.stem = nn.Conv2d(c.in_channels, w[0], 3, padding=1)
        with torch.no_grad():  # the geometry hint enters at zero
            for name in ("hint_depth", "hint_confidence"):
                self.stem.weight[:, IN[name]] = 0.0
        self.enc = nn.ModuleList()
        self.down = nn.ModuleList()
        for i in range(L):
            self.enc.append(_Level(w[i - 1] if i else w[0], w[i], c.enc_blocks[i], i in c.temporal_levels,
                                   i in c.spatial_attention_levels, c.head_channels))
            if i < L - 1:
                self.down.append(Downsample(w[i]))
        self.dec = nn.ModuleList()
        self.up = nn.ModuleList()
        for i in range(L - 2, -1, -1):
            self.up.append(nn.Conv2d(w[i + 1], w[i], 3, padding=1))
            self.dec.append(_Level(2 * w[i], w[i], c.dec_blocks[i], i in c.temporal_levels,
                                   i in c.spatial_attention_levels, c.head_channels))
        self.norm_out = group_norm(w[0])
        self.head = nn.Conv2d(w[0], c.out_channels, 3, padding=1)
        with torch.no_grad():  # start from unit normals facing the camera, mid albedo/roughness, non-metal
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
            self.head.bias[OUT["normal"]] = torch.tensor([0.0, 0.0, 1.0])
            self.head.bias[OUT["metallic"]] = -2.0
            self.head.bias[OUT["coverage"]] = 2.0

    def forward(self, x: torch.Tensor, frames) -> torch.Tensor:
        F_ = frames if isinstance(frames, int) else frames.reshape(())
        B = x.shape[0] // F_
        h = self.stem(x)
        skips = []
        for i, level in enumerate(self.enc):
            h = level(h, B)
            if i < len(self.down):
                skips.append(h)
                h = self.down[i](h)
        for up, level in zip(self.up, self.dec):
            s = skips.pop()
            h = up(F.interpolate(h, size=s.shape[-2:], mode="nearest"))
            h = level(torch.cat([h, s], 1), B)
        return self.head(F.silu(self.norm_out(h)))


def activate(raw: torch.Tensor) -> dict[str, torch.Tensor]:
    """Raw outputs ``[N, OUTPUT_CHANNELS, H, W]`` → albedo sRGB code, unit normal, log depth,
    roughness (all in [0, 1] where bounded), the metallic and coverage logits (torch; runtime/pixel_inverse.py
    decode_outputs is the numpy side)."""
    return {
        "albedo": torch.sigmoid(raw[:, OUT["albedo"]]),
        "normal": F.normalize(raw[:, OUT["normal"]], dim=1, eps=1e-6),
        "depth": raw[:, OUT["depth"]],
        "roughness": torch.sigmoid(raw[:, OUT["roughness"]]),
        "metallic_logit": raw[:, OUT["metallic"]],
        "coverage_logit": raw[:, OUT["coverage"]],
    }
