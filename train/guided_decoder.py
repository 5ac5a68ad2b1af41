"""The full-resolution guided decoder of the forward renderer (issue 11, part 2).

It turns the forward UNet's denoised latent ``[N, 4, h, w]`` into the frame ``[N, 3, H, W]``
while reading, at full resolution, the radiance hints and G-buffers
(runtime/hints.py :func:`guided_inputs`, ``[N, GUIDE_CHANNELS, H, W]``). Output and the
first three guide channels live in the display space of every PSNR here (runtime
encodings.tonemap: sRGB of Reinhard x/(1 + x), in [0, 1]); channels 0–2 are the classic
composite. The network is a small UNet over the guide (full res → H/8) whose H/8 level also
reads the latent, and its last convolution is **zero-initialised**: before training the
output *is* the classic composite, exactly, and training adds what the classic image lacks
(the shadows, interreflection and glossy bounce the latent carries, the corrections of the
split-sum's approximations), as a residual

    y = clip(tonemap(composite) + r(latent, guide), 0, 1).

Every level is a plain conv net (no normalisation: frames are decoded independently, any
batch size gives the same result), SiLU activations, nearest-neighbour upsampling.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from runtime.contract import LATENT_CHANNELS
from runtime.hints import GUIDE_CHANNELS


@dataclass
class GuidedDecoderConfig:
    guide_channels: int = GUIDE_CHANNELS
    latent_channels: int = LATENT_CHANNELS
    widths: tuple = (16, 32, 48, 64)  # at H, H/2, H/4, H/8
    latent_blocks: int = 2  # residual blocks at H/8 after the latent joins


class _Res(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.a = nn.Conv2d(c, c, 3, padding=1)
        self.b = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x):
        return x + self.b(nn.functional.silu(self.a(nn.functional.silu(x))))


class GuidedDecoder(nn.Module):
    def __init__(self, config: GuidedDecoderConfig | None = None):
        super().__init__()
        self.config = c = config or GuidedDecoderConfig()
        w = list(c.widths)
        if len(w) != 4:
            raise ValueError("widths: one per level H, H/2, H/4, H/8 (the VAE's 8× downsampling)")
        self.stem = nn.Conv2d(c.guide_channels, w[0], 3, padding=1)
        self.enc = nn.ModuleList([_Res(w[0])] + [_Res(x) for x in w[1:]])
        self.down = nn.ModuleList([nn.Conv2d(w[i], w[i + 1], 3, stride=2, padding=1) for i in range(3)])
        self.latent_in = nn.Conv2d(c.latent_channels, w[3], 3, padding=1)
        self.mid = nn.Sequential(*[_Res(w[3]) for _ in range(c.latent_blocks)])
        self.up = nn.ModuleList([nn.Conv2d(w[i + 1], w[i], 3, padding=1) for i in range(3)])
        self.dec = nn.ModuleList([_Res(x) for x in w[:3]])
        self.out = nn.Conv2d(w[0], 3, 3, padding=1)
        nn.init.zeros_(self.out.weight)  # the residual starts at 0: the output is the composite
        nn.init.zeros_(self.out.bias)

    def forward(self, latent: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        act = nn.functional.silu
        skips = []
        x = self.enc[0](act(self.stem(guide)))
        for i in range(3):
            skips.append(x)
            x = self.enc[i + 1](act(self.down[i](x)))
        x = self.mid(x + self.latent_in(latent))
        for i in (2, 1, 0):
            x = nn.functional.interpolate(x, scale_factor=2.0, mode="nearest")
            x = self.dec[i](act(self.up[i](x)) + skips[i])
        return (guide[:, :3] + self.out(act(x))).clamp(0.0, 1.0)


def small_config() -> GuidedDecoderConfig:
    """A few channels (tests)."""
    return GuidedDecoderConfig(widths=(4, 4, 4, 4), latent_blocks=1)
