"""Environment-map encoder E_env (DESIGN §4; paper §4.2 "Lighting Conditioning").

Input: the three env encodings (ldr ‖ log ‖ dir, runtime/encodings.py ``env_encodings``)
of each frame, each projected to the frame's resolution and VAE-encoded, *scaled* latents
concatenated: env [B, F, 12, h, w]. A small conv pyramid turns them into one feature map
per UNet level, env_feat_l [B, F, C_l, ceil(h/2^l), ceil(w/2^l)], which the forward UNet's
cross-attention layers read (tokens = the h_l·w_l positions of the same frame).
Per-frame: no mixing across frames (the UNet's temporal layers do that).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from diffren.runtime.contract import ENV_CHANNELS

from .layers import Downsample, ResBlock, group_norm


@dataclass(frozen=True)
class EnvEncoderConfig:
    in_channels: int = ENV_CHANNELS  # 3 encodings × 4 latent channels (contract)
    channels: tuple[int, ...] = (32, 64, 64)  # feature width per level = the UNet's env_channels
    n_res_blocks: int = 1  # ResBlocks per level

    @property
    def n_levels(self) -> int:
        return len(self.channels)


class EnvEncoder(nn.Module):
    """env [B, F, 12, h, w] → [env_feat_0 [B, F, C_0, h, w], env_feat_1 [B, F, C_1, ⌈h/2⌉, ⌈w/2⌉], …]."""

    def __init__(self, cfg: EnvEncoderConfig = EnvEncoderConfig()):
        super().__init__()
        self.config = cfg
        chs = cfg.channels
        self.conv_in = nn.Conv2d(cfg.in_channels, chs[0], 3, padding=1)
        self.downs = nn.ModuleList()
        self.levels = nn.ModuleList()
        self.outs = nn.ModuleList()
        c = chs[0]
        for lvl, c_out in enumerate(chs):
            self.downs.append(Downsample(c) if lvl > 0 else nn.Identity())
            blocks = []
            for _ in range(cfg.n_res_blocks):
                blocks.append(ResBlock(c, c_out))
                c = c_out
            self.levels.append(nn.Sequential(*blocks))
            # per-level output head: normalised, then a 1×1 projection (features, not a residual stream)
            self.outs.append(nn.Sequential(group_norm(c), nn.SiLU(), nn.Conv2d(c, c, 1)))

    def forward(self, env: torch.Tensor) -> list[torch.Tensor]:
        if not torch.jit.is_tracing() and (env.dim() != 5 or env.shape[2] != self.config.in_channels):
            raise ValueError(f"env must be [B, F, {self.config.in_channels}, h, w], got {tuple(env.shape)}")
        B, Fr, C, h, w = env.shape[0], env.shape[1], env.shape[2], env.shape[3], env.shape[4]
        x = self.conv_in(env.reshape(B * Fr, C, h, w))  # [B, F, 12, h, w] → [N, 12, h, w] → [N, C_0, h, w]
        feats = []
        for down, level, out in zip(self.downs, self.levels, self.outs):
            x = level(down(x))  # [N, C_l, h_l, w_l]
            f = out(x)
            feats.append(f.reshape(B, Fr, f.shape[1], f.shape[2], f.shape[3]))  # → [B, F, C_l, h_l, w_l]
        return feats
