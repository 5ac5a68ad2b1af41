"""A tiny VAE for speed: the same latent space as the VAE, at a fraction of its cost.

After TAESD (Bohan, "Tiny AutoEncoder for Stable Diffusion", 2023): a plain conv encoder
and decoder (ReLU blocks, no norms, no attention) trained to reproduce the full VAE's
latent space, so every denoiser trained on the full VAE's latents works with it
unchanged. Two differences from TAESD, both for cost at our small sizes:

* the full-resolution stage is a pixel (un)shuffle: the encoder starts at H/2 from
  ``PixelUnshuffle(2)`` (3 → 12 channels) and the decoder ends with a 12-channel conv at
  H/2 and ``PixelShuffle(2)``, so no conv runs at full resolution;
* the decoder squashes its input with ``3·tanh(z/3)`` (as TAESD) so that a denoiser's
  off-manifold latent cannot blow up the image.

Training (train/train_tiny_vae.py) distils the encoder onto the full VAE's posterior means
and trains the decoder on the full encoder's latents against the true images. The
interface matches :class:`train.vae.VAE` where the export wrappers use it:
``encode(x) → (mean, None)`` (unscaled, as the VAE's posterior mean) and ``decode(z)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from diffren.runtime.contract import LATENT_CHANNELS, VAE_DOWNSAMPLE


@dataclass(frozen=True)
class TinyVAEConfig:
    image_channels: int = 3
    latent_channels: int = LATENT_CHANNELS
    channels: tuple[int, ...] = (24, 48, 64)  # at H/2, H/4, H/8 (the decoder mirrors them)
    blocks: tuple[int, ...] = (1, 1, 2)  # residual blocks per stage
    latent_clamp: float = 3.0  # decoder input ← c·tanh(z/c); 0 = off

    def __post_init__(self):
        if len(self.channels) != len(self.blocks):
            raise ValueError(f"channels {self.channels} and blocks {self.blocks} differ in length")
        if 2 ** len(self.channels) != VAE_DOWNSAMPLE:
            raise ValueError(f"{len(self.channels)} stages give 2^{len(self.channels)}× downsampling; "
                             f"the contract needs {VAE_DOWNSAMPLE}×")
        if self.latent_channels != LATENT_CHANNELS:
            raise ValueError(f"latent_channels must be {LATENT_CHANNELS} (runtime/contract.py)")


class TinyBlock(nn.Module):
    """TAESD's block: relu(x + conv(relu(conv(x)))), 3×3 convs, no normalisation."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class TinyEncoder(nn.Module):
    """image [N, 3, H, W] → latent [N, 4, H/8, W/8] (unscaled, as the VAE's posterior mean)."""

    def __init__(self, cfg: TinyVAEConfig):
        super().__init__()
        c = cfg.channels
        self.unshuffle = nn.PixelUnshuffle(2)
        self.conv_in = nn.Conv2d(4 * cfg.image_channels, c[0], 3, padding=1)
        self.stages = nn.ModuleList()
        for i, (ci, n) in enumerate(zip(c, cfg.blocks)):
            down = nn.Conv2d(c[i - 1], ci, 3, stride=2, padding=1) if i > 0 else nn.Identity()
            self.stages.append(nn.Sequential(down, *[TinyBlock(ci) for _ in range(n)]))
        self.conv_out = nn.Conv2d(c[-1], cfg.latent_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.conv_in(self.unshuffle(x)))  # [N, c0, H/2, W/2]
        for stage in self.stages:
            h = stage(h)  # H/2, H/4, H/8
        return self.conv_out(h)


class TinyDecoder(nn.Module):
    """latent [N, 4, h, w] (unscaled) → image [N, 3, 8h, 8w]."""

    def __init__(self, cfg: TinyVAEConfig):
        super().__init__()
        c = cfg.channels[::-1]  # H/8 → H/2
        n = cfg.blocks[::-1]
        self.clamp = float(cfg.latent_clamp)
        self.conv_in = nn.Conv2d(cfg.latent_channels, c[0], 3, padding=1)
        self.stages = nn.ModuleList()
        for i, (ci, k) in enumerate(zip(c, n)):
            up = nn.Conv2d(c[i - 1], ci, 3, padding=1) if i > 0 else nn.Identity()  # after a nearest ×2
            self.stages.append(nn.ModuleDict({"up": up, "blocks": nn.Sequential(*[TinyBlock(ci) for _ in range(k)])}))
        self.conv_out = nn.Conv2d(c[-1], 4 * cfg.image_channels, 3, padding=1)
        self.shuffle = nn.PixelShuffle(2)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if self.clamp > 0:
            z = self.clamp * torch.tanh(z / self.clamp)
        h = F.relu(self.conv_in(z))  # [N, c_L, h, w]
        for i, stage in enumerate(self.stages):
            if i > 0:
                h = F.relu(stage["up"](F.interpolate(h, scale_factor=2.0, mode="nearest")))
            h = stage["blocks"](h)
        return self.shuffle(self.conv_out(h))  # [N, 3, 8h, 8w]


class TinyVAE(nn.Module):
    """The tiny encoder + decoder pair; ``encode`` → (mean, None), ``decode`` z → image."""

    def __init__(self, cfg: TinyVAEConfig = TinyVAEConfig()):
        super().__init__()
        self.config = cfg
        self.encoder = TinyEncoder(cfg)
        self.decoder = TinyDecoder(cfg)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, None]:
        if not torch.jit.is_tracing() and (x.dim() != 4 or x.shape[1] != self.config.image_channels):
            raise ValueError(f"TinyVAE.encode expects [N, {self.config.image_channels}, H, W], got {tuple(x.shape)}")
        return self.encoder(x), None

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)



# --------------------------------------------------------------------------- the G-buffer decoder


@dataclass(frozen=True)
class GBufferDecoderConfig:
    """The five G-buffers decoded in one pass (runtime/contract.py ``gbuffer_decoder``).

    Input: the scaled latents of the buffers with one mask channel each (the forward
    model's condition layout, FORWARD_COND_CHANNELS); output: per buffer its
    GBUFFER_DECODER_CHANNELS images in [−1, 1] (the scalars as one channel)."""

    channels: tuple[int, ...] = (64, 48, 24)  # at H/8, H/4, H/2
    blocks: tuple[int, ...] = (2, 1, 1)
    latent_clamp: float = 4.0  # scaled latents ← c·tanh(z/c); 0 = off

    def __post_init__(self):
        if len(self.channels) != len(self.blocks):
            raise ValueError(f"channels {self.channels} and blocks {self.blocks} differ in length")
        if 2 ** len(self.channels) != VAE_DOWNSAMPLE:
            raise ValueError(f"{len(self.channels)} stages give 2^{len(self.channels)}× upsampling; "
                             f"the contract needs {VAE_DOWNSAMPLE}×")


class GBufferDecoder(nn.Module):
    """All G-buffers from their latents in one TAESD-style pass (a cost near one tiny decode).

    Decoding the five buffers one by one costs five decodes: in the one-step (det.)
    decomposition that is more than the denoiser call itself. This decoder reads the five
    latents together (with masks: any subset, a masked buffer's output is meaningless) and
    writes the nine output channels with the tiny decoder's layout: convs at H/8 … H/2, a
    pixel shuffle to full resolution. Trained on the full VAE's latents of true G-buffers
    (train/train_gbuffer_decoder.py), so it decodes the latent space every denoiser uses.
    """

    def __init__(self, cfg: GBufferDecoderConfig = GBufferDecoderConfig()):
        super().__init__()
        from diffren.runtime.contract import FORWARD_COND_CHANNELS, GBUFFER_DECODER_CHANNELS

        self.config = cfg
        self.in_channels = FORWARD_COND_CHANNELS
        self.out_channels = sum(GBUFFER_DECODER_CHANNELS.values())
        c, n = cfg.channels, cfg.blocks
        self.clamp = float(cfg.latent_clamp)
        self.conv_in = nn.Conv2d(self.in_channels, c[0], 3, padding=1)
        self.stages = nn.ModuleList()
        for i, (ci, k) in enumerate(zip(c, n)):
            up = nn.Conv2d(c[i - 1], ci, 3, padding=1) if i > 0 else nn.Identity()  # after a nearest ×2
            self.stages.append(nn.ModuleDict({"up": up, "blocks": nn.Sequential(*[TinyBlock(ci) for _ in range(k)])}))
        self.conv_out = nn.Conv2d(c[-1], 4 * self.out_channels, 3, padding=1)
        self.shuffle = nn.PixelShuffle(2)
        # which input channels are latents (the rest are masks), for the clamp
        lat = torch.ones(self.in_channels)
        lat[LATENT_CHANNELS::LATENT_CHANNELS + 1] = 0.0
        self.register_buffer("latent_channel", lat.view(1, -1, 1, 1), persistent=False)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        if not torch.jit.is_tracing() and (latents.dim() != 4 or latents.shape[1] != self.in_channels):
            raise ValueError(f"GBufferDecoder expects [N, {self.in_channels}, h, w], got {tuple(latents.shape)}")
        if self.clamp > 0:
            z = self.clamp * torch.tanh(latents / self.clamp)
            latents = self.latent_channel * z + (1 - self.latent_channel) * latents
        h = F.relu(self.conv_in(latents))
        for i, stage in enumerate(self.stages):
            if i > 0:
                h = F.relu(stage["up"](F.interpolate(h, scale_factor=2.0, mode="nearest")))
            h = stage["blocks"](h)
        return self.shuffle(self.conv_out(h))  # [N, 9, 8h, 8w]
