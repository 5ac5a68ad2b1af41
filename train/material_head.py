"""The material head (runtime/materials.py): roughness and metallic re-estimated from the frames and the
networks' whole estimate, at half resolution, with context pooled over the clip.

``[B, F, C, H, W]`` (C = runtime.materials.MATERIAL_HEAD_CHANNELS; H, W multiples of
runtime.materials.MULTIPLE) → ``[B, F, 2, H, W]``:

* POOL×POOL average pooling to H/4, a stem convolution, then a small UNet (H/4 → H/32) of pre-norm residual
  blocks (train/guided_decoder.py ``_Res``: identity at initialisation);
* at H/32 the features are joined by their mean over the clip's frames at each cell and by their mean
  over the whole clip (frames and cells), through a zero-initialised 1×1 convolution: the video
  context (how the clip's light moves over a surface) every frame is read with;
* the decoder returns to H/4 with skip connections; a zero-initialised 3×3 convolution gives the
  residual, bilinearly upsampled to H and added to the estimate; the graph clips the sum to [0, 1].
  (A residual on the estimate's logit was tried first: the sigmoid's slope at a confident wrong
  estimate, e.g. metallic 0.01 on a metal, is ~0.01, and 3,000 steps did not move the training clips' RMSE.)

The head's frames are independent but for that pooling, so a clip of any length (1 included) runs.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from diffren.runtime.models.materials import (HEAD_OUTPUTS, LEVELS, MATERIALS_ONLY, MATERIAL_HEAD_CHANNELS, POOL, input_channel)

from .guided_decoder import _norm, _Res


@dataclass
class MaterialHeadConfig:
    in_channels: int = MATERIAL_HEAD_CHANNELS
    widths: tuple = (24, 48, 64, 96)  # at H/4, H/8, H/16, H/32 (runtime.materials LEVELS of them)
    blocks: int = 1  # residual blocks per level and side
    out_channels: int = 2  # 2: roughness, metallic; 5: the albedo's sRGB code first (runtime/materials.py HEAD_OUTPUTS)
    temporal: bool = False  # every encoder level also reads its features' mean and std over the clip's frames


class MaterialHead(nn.Module):
    def __init__(self, config: MaterialHeadConfig):
        super().__init__()
        self.config = c = config
        w = list(c.widths)
        if len(w) != LEVELS:
            raise ValueError(f"material head: {len(w)} widths, the runtime pads for {LEVELS} levels")
        layout = HEAD_OUTPUTS if c.out_channels == sum(n for _, n in HEAD_OUTPUTS) else MATERIALS_ONLY
        if c.out_channels != sum(n for _, n in layout):
            raise ValueError(f"material head: {c.out_channels} output channels (2 or 5)")
        # the estimate's codes (2x − 1 of albedo's sRGB, roughness, metallic) the residual is added to
        self.est_channels = [input_channel(b) + k for b, n in layout for k in range(n)]
        self.stem = nn.Conv2d(c.in_channels, w[0], 3, padding=1)
        self.enc = nn.ModuleList([nn.Sequential(*[_Res(w[0]) for _ in range(c.blocks)])])
        self.down = nn.ModuleList()
        for i in range(1, len(w)):
            self.down.append(nn.Conv2d(w[i - 1], w[i], 3, stride=2, padding=1))
            self.enc.append(nn.Sequential(*[_Res(w[i]) for _ in range(c.blocks)]))
        self.context = _zero_conv(3 * w[-1], w[-1])
        self.temporal = nn.ModuleList([_zero_conv(3 * wi, wi) for wi in w]) if c.temporal else None
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for i in range(len(w) - 1, 0, -1):
            self.up.append(nn.Conv2d(w[i] + w[i - 1], w[i - 1], 3, padding=1))
            self.dec.append(nn.Sequential(*[_Res(w[i - 1]) for _ in range(c.blocks)]))
        self.out_norm = _norm(w[0])
        self.out = nn.Conv2d(w[0], c.out_channels, 3, padding=1)
        nn.init.zeros_(self.out.weight)  # the residual starts at 0: the head returns the estimate
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, F, C, H, W = x.shape
        act = nn.functional.silu
        flat = x.reshape(B * F, C, H, W)
        h = self._over_frames(0, self.enc[0](self.stem(nn.functional.avg_pool2d(flat, POOL))), B, F)
        skips = [h]
        for i, (down, enc) in enumerate(zip(self.down, self.enc[1:]), 1):
            h = self._over_frames(i, enc(down(act(h))), B, F)
            skips.append(h)
        n, c, hh, ww = h.shape
        v = h.reshape(B, F, c, hh, ww)
        per_cell = v.mean(dim=1, keepdim=True).expand(B, F, c, hh, ww)
        per_clip = v.mean(dim=(1, 3, 4), keepdim=True).expand(B, F, c, hh, ww)
        h = h + self.context(act(torch.cat([v, per_cell, per_clip], 2).reshape(n, 3 * c, hh, ww)))
        for up, dec, skip in zip(self.up, self.dec, reversed(skips[:-1])):
            h = nn.functional.interpolate(h, scale_factor=2.0, mode="nearest")
            h = dec(up(act(torch.cat([h, skip], 1))))
        r = self.out(act(self.out_norm(h)))
        r = nn.functional.interpolate(r, scale_factor=float(POOL), mode="bilinear", align_corners=False)
        y = (flat[:, self.est_channels] + 1.0) * 0.5 + r  # the estimate (its 2x − 1 code decoded) + the residual
        if not self.training:  # the exported graph; training's MSE sees the unclipped value, so gradients flow
            y = y.clamp(0.0, 1.0)  # everywhere (its minimiser, a conditional mean, lies in [0, 1] anyway)
        return y.reshape(B, F, self.config.out_channels, H, W)


    def _over_frames(self, level: int, h: torch.Tensor, B: int, F: int) -> torch.Tensor:
        """With ``temporal``: h + a zero-initialised 1×1 conv of (h, its mean and std over the clip's frames at
        each cell) — how a surface point's appearance changes as the light or camera moves (a specular cue)."""
        if self.temporal is None:
            return h
        n, c, hh, ww = h.shape
        v = h.reshape(B, F, c, hh, ww)
        mean = v.mean(dim=1, keepdim=True)
        std = torch.sqrt(((v - mean) ** 2).mean(dim=1, keepdim=True) + 1e-6)
        t = torch.cat([v, mean.expand(B, F, c, hh, ww), std.expand(B, F, c, hh, ww)], 2).reshape(n, 3 * c, hh, ww)
        return h + self.temporal[level](nn.functional.silu(t))


def _zero_conv(cin: int, cout: int) -> nn.Conv2d:
    conv = nn.Conv2d(cin, cout, 1)
    nn.init.zeros_(conv.weight)
    nn.init.zeros_(conv.bias)
    return conv


class MaterialHeadGraph(nn.Module):
    """The exported graph: one clip ``x [F, C, H, W]`` → ``materials [F, 2, H, W]``."""

    def __init__(self, head: MaterialHead):
        super().__init__()
        self.head = head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(x.unsqueeze(0))[0]


def small_config() -> MaterialHeadConfig:
    return MaterialHeadConfig(widths=(8, 8, 16, 16), temporal=True, out_channels=5)
