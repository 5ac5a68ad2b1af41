"""Full-resolution guided decoders: the forward renderer's (issue 11, part 2) and, with another
configuration (:func:`gbuffer_config`), the inverse renderer's (issue 12, part 1).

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

Pre-norm residual blocks (GroupNorm, per frame: any batch size decodes alike) whose last
convolution starts at zero, SiLU activations, nearest-neighbour upsampling.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from diffren.runtime.contract import LATENT_CHANNELS
from diffren.runtime.shading.hints import GUIDE_CHANNELS


@dataclass
class GuidedDecoderConfig:
    guide_channels: int = GUIDE_CHANNELS
    latent_channels: int = LATENT_CHANNELS
    widths: tuple = (16, 32, 48, 64)  # at H, H/2, H/4, H/8
    latent_blocks: int = 2  # residual blocks at H/8 after the latent joins
    out_channels: int = 3  # the output is guide[:, :out_channels] + the residual
    out_min: float = 0.0  # output range (display space [0, 1]; G-buffer codes [−1, 1])
    out_max: float = 1.0


def _norm(c: int) -> nn.GroupNorm:
    """Per-frame normalisation (no batch statistics: any batch size decodes alike)."""
    return nn.GroupNorm(min(4, c), c)


class _Res(nn.Module):
    """Pre-norm residual block whose last conv starts at zero: at initialisation every block
    is the identity, so activations stay at the scale of the input however deep the net
    (without it they grew ×20 per level and the SiLUs of the decoder path died)."""

    def __init__(self, c: int):
        super().__init__()
        self.n1, self.a = _norm(c), nn.Conv2d(c, c, 3, padding=1)
        self.n2, self.b = _norm(c), nn.Conv2d(c, c, 3, padding=1)
        nn.init.zeros_(self.b.weight)
        nn.init.zeros_(self.b.bias)

    def forward(self, x):
        act = nn.functional.silu
        return x + self.b(act(self.n2(self.a(act(self.n1(x))))))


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
        self.up_norm = nn.ModuleList([_norm(w[i + 1]) for i in range(3)])
        self.up = nn.ModuleList([nn.Conv2d(w[i + 1], w[i], 3, padding=1) for i in range(3)])
        self.out_norm = _norm(w[0])
        self.dec = nn.ModuleList([_Res(x) for x in w[:3]])
        self.out = nn.Conv2d(w[0], c.out_channels, 3, padding=1)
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
            x = self.dec[i](self.up[i](act(self.up_norm[i](x))) + skips[i])
        c = self.config
        return (guide[:, :c.out_channels] + self.out(act(self.out_norm(x)))).clamp(c.out_min, c.out_max)


def grow_latent_blocks(model: GuidedDecoder, blocks: int) -> GuidedDecoder:
    """``model`` with ``blocks`` residual blocks after the latent joins (≥ its own): the new ones
    are appended as built, their last convolution zero, so they are the identity and the grown
    decoder computes exactly what ``model`` did; training then uses the capacity at H/8, where
    the latent's global view and the full-resolution features meet."""
    c = model.config
    if blocks < c.latent_blocks:
        raise ValueError(f"latent blocks can grow only: {c.latent_blocks} → {blocks}")
    if blocks == c.latent_blocks:
        return model
    from dataclasses import replace

    grown = GuidedDecoder(replace(c, latent_blocks=blocks))
    missing, unexpected = grown.load_state_dict(model.state_dict(), strict=False)
    new = {f"mid.{i}." for i in range(c.latent_blocks, blocks)}
    if unexpected or any(not any(k.startswith(n) for n in new) for k in missing):
        raise ValueError(f"grow_latent_blocks: weights do not line up (missing {missing}, unexpected {unexpected})")
    return grown


def small_config() -> GuidedDecoderConfig:
    """A few channels (tests)."""
    return GuidedDecoderConfig(widths=(4, 4, 4, 4), latent_blocks=1)


def gbuffer_config(**kw) -> GuidedDecoderConfig:
    """The inverse renderer's guided G-buffer decoder (issue 12): the same network reading the
    joint G-buffer decoder's output and the input frames at full resolution (runtime/guided.py
    GBUFFER_GUIDE_LAYOUT) and all five latents + masks, refining the nine G-buffer code channels."""
    from diffren.runtime.contract import FORWARD_COND_CHANNELS, GBUFFER_DECODER_CHANNELS
    from diffren.runtime.models.gbuffer_decoders import GBUFFER_GUIDE_CHANNELS

    base = dict(guide_channels=GBUFFER_GUIDE_CHANNELS, latent_channels=FORWARD_COND_CHANNELS,
                out_channels=sum(GBUFFER_DECODER_CHANNELS.values()), out_min=-1.0, out_max=1.0)
    base.update(kw)
    return GuidedDecoderConfig(**base)
