"""SD-style convolutional VAE (Rombach et al. 2022, arXiv 2112.10752, LDM's AutoencoderKL), small.

One VAE serves RGB frames, every G-buffer and the three env encodings (DESIGN §4), each
turned into a 3-channel image in [−1, 1] first (runtime/encodings.py). 8× downsampling to
4 latent channels; fully convolutional, so any H, W that are multiples of 8 work.

Shapes: x [N, 3, H, W] → mean, logvar [N, 4, H/8, W/8] → recon [N, 3, H, W].
The latent scale (so that scaled latents have ~unit variance) is measured by the trainer
after training and stored in the checkpoint's extra["latent_scale"]; the VAE itself works
on *unscaled* latents, as do the exported vae_encoder / vae_decoder graphs.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from diffren.runtime.contract import LATENT_CHANNELS, VAE_DOWNSAMPLE

from .layers import Downsample, ResBlock, SpatialSelfAttention, Upsample, group_norm


@dataclass(frozen=True)
class VAEConfig:
    image_channels: int = 3  # channels of the encoded images (RGB, or a G-buffer as 3 channels)
    latent_channels: int = LATENT_CHANNELS  # z channels (contract: 4)
    base_channels: int = 32  # channels at full resolution
    channel_mult: tuple[int, ...] = (1, 2, 2, 3)  # per level; len − 1 downsamplings (4 levels → 8×); ~2.0M params
    n_res_blocks: int = 1  # ResBlocks per level (encoder and decoder alike)
    mid_attention: bool = True  # one self-attention block in the middle (lowest resolution)
    head_channels: int = 0  # channels per head of the mid attention; 0 = one head (as LDM's VAE)
    logvar_min: float = -30.0  # posterior log-variance clamp (as LDM's DiagonalGaussian)
    logvar_max: float = 20.0

    def __post_init__(self):
        if 2 ** (len(self.channel_mult) - 1) != VAE_DOWNSAMPLE:
            raise ValueError(f"channel_mult {self.channel_mult} gives 2^{len(self.channel_mult) - 1}× "
                             f"downsampling; the contract needs {VAE_DOWNSAMPLE}×")
        if self.latent_channels != LATENT_CHANNELS:
            raise ValueError(f"latent_channels must be {LATENT_CHANNELS} (runtime/contract.py)")


@dataclass(frozen=True)
class StudyVAEConfig(VAEConfig):
    """A VAEConfig *outside* the contract, for latent-space studies only
    (experiments/latent_space_study.py): any downsampling 2^(len(channel_mult) − 1) and any
    number of latent channels. It cannot reach a bundle: checkpoints are loaded through
    train/checkpoint.py's registry, which rebuilds a plain VAEConfig (so the contract check
    above refuses such a checkpoint), and nothing in train/ or export/ constructs this class."""

    def __post_init__(self):
        if len(self.channel_mult) < 1 or self.latent_channels < 1:
            raise ValueError("StudyVAEConfig needs at least one level and one latent channel")


class _Mid(nn.Module):
    """ResBlock → (self-attention) → ResBlock at the lowest resolution."""

    def __init__(self, c: int, attention: bool, head_channels: int):
        super().__init__()
        self.res1 = ResBlock(c, c)
        self.attn = SpatialSelfAttention(c, head_channels or c) if attention else nn.Identity()
        self.res2 = ResBlock(c, c)

    def forward(self, x):
        return self.res2(self.attn(self.res1(x)))


class Encoder(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        chs = [cfg.base_channels * m for m in cfg.channel_mult]
        self.conv_in = nn.Conv2d(cfg.image_channels, chs[0], 3, padding=1)
        self.levels = nn.ModuleList()
        c = chs[0]
        for i, c_out in enumerate(chs):
            blocks = nn.ModuleList()
            for _ in range(cfg.n_res_blocks):
                blocks.append(ResBlock(c, c_out))
                c = c_out
            down = Downsample(c) if i < len(chs) - 1 else nn.Identity()
            self.levels.append(nn.ModuleDict({"blocks": blocks, "down": down}))
        self.mid = _Mid(c, cfg.mid_attention, cfg.head_channels)
        self.norm_out = group_norm(c)
        self.conv_out = nn.Conv2d(c, 2 * cfg.latent_channels, 3, padding=1)  # mean ‖ logvar

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(x)  # [N, C0, H, W]
        for level in self.levels:
            for block in level["blocks"]:
                h = block(h)
            h = level["down"](h)  # [N, C_i, H/2^(i+1), W/2^(i+1)] (last level: unchanged)
        h = self.mid(h)  # [N, C_L, H/8, W/8]
        return self.conv_out(F.silu(self.norm_out(h)))  # [N, 2·4, H/8, W/8]


class Decoder(nn.Module):
    def __init__(self, cfg: VAEConfig):
        super().__init__()
        chs = [cfg.base_channels * m for m in cfg.channel_mult]
        c = chs[-1]
        self.conv_in = nn.Conv2d(cfg.latent_channels, c, 3, padding=1)
        self.mid = _Mid(c, cfg.mid_attention, cfg.head_channels)
        self.levels = nn.ModuleList()
        for i in reversed(range(len(chs))):
            blocks = nn.ModuleList()
            for _ in range(cfg.n_res_blocks + 1):  # one more than the encoder, as LDM
                blocks.append(ResBlock(c, chs[i]))
                c = chs[i]
            up = Upsample(c) if i > 0 else nn.Identity()
            self.levels.append(nn.ModuleDict({"blocks": blocks, "up": up}))
        self.norm_out = group_norm(c)
        self.conv_out = nn.Conv2d(c, cfg.image_channels, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.mid(self.conv_in(z))  # [N, C_L, h, w]
        for level in self.levels:
            for block in level["blocks"]:
                h = block(h)
            h = level["up"](h)  # ×2 spatially except after the last (full-resolution) level
        return self.conv_out(F.silu(self.norm_out(h)))  # [N, 3, H, W]


class VAE(nn.Module):
    """AutoencoderKL-style VAE: ``encode`` → (mean, logvar), ``decode`` z → image."""

    def __init__(self, cfg: VAEConfig = VAEConfig()):
        super().__init__()
        self.config = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [N, 3, H, W] in [−1, 1] → posterior mean, logvar, each [N, 4, H/8, W/8] (unscaled)."""
        if not torch.jit.is_tracing() and (x.dim() != 4 or x.shape[1] != self.config.image_channels):
            raise ValueError(f"VAE.encode expects [N, {self.config.image_channels}, H, W], got {tuple(x.shape)}")
        moments = self.encoder(x)  # [N, 2·4, h, w]
        C = self.config.latent_channels
        mean, logvar = moments[:, :C], moments[:, C:]
        return mean, logvar.clamp(self.config.logvar_min, self.config.logvar_max)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z [N, 4, h, w] (unscaled) → image [N, 3, 8h, 8w] (nominally [−1, 1], not clamped)."""
        return self.decoder(z)

    @staticmethod
    def sample(mean: torch.Tensor, logvar: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Reparameterised posterior sample z = mean + exp(½ logvar)·ε."""
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + torch.exp(0.5 * logvar) * eps

    @staticmethod
    def kl(mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
        """KL(q(z|x) ‖ N(0, I)) per sample, summed over latent elements: [N]."""
        return 0.5 * torch.sum(mean**2 + logvar.exp() - 1.0 - logvar, dim=(1, 2, 3))

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None):
        """x → (recon, mean, logvar); recon decodes a posterior sample (the mean in eval mode)."""
        mean, logvar = self.encode(x)
        z = self.sample(mean, logvar, generator) if self.training else mean
        return self.decode(z), mean, logvar
