"""Small building blocks shared by the VAE, the UNet and the env encoder.

Everything here is ONNX-exportable with dynamic batch and spatial sizes: reshapes are
built from ``x.shape`` at call time, never from Python constants of the example input.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def group_norm(channels: int, max_groups: int = 32, min_group_channels: int = 4, eps: float = 1e-6) -> nn.GroupNorm:
    """GroupNorm with the most groups (≤ ``max_groups``) of ≥ ``min_group_channels`` channels each.

    SD's 32 groups on wide layers; narrow layers keep ≥ 4 channels per group, so that a
    1×1 feature map (small inputs at the lowest level) is not normalised to zero.
    """
    limit = max(1, min(max_groups, channels // min_group_channels))
    g = max(d for d in range(1, limit + 1) if channels % d == 0)
    return nn.GroupNorm(g, channels, eps=eps)


class Downsample(nn.Module):
    """Stride-2 3×3 conv: [N, C, h, w] → [N, C, ceil(h/2), ceil(w/2)]."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class Upsample(nn.Module):
    """Nearest ×2 then 3×3 conv: [N, C, h, w] → [N, C, 2h, 2w] (cropped by the caller if odd)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class ResBlock(nn.Module):
    """Pre-activation residual block (GroupNorm → SiLU → conv, twice), optional embedding.

    ``emb`` [N, E] is projected and added between the two convs (ADM / SD style).
    """

    def __init__(self, c_in: int, c_out: int, emb_channels: int = 0, dropout: float = 0.0):
        super().__init__()
        self.norm1 = group_norm(c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.emb = nn.Linear(emb_channels, c_out) if emb_channels > 0 else None
        self.norm2 = group_norm(c_out)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor | None = None) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))  # [N, C_out, h, w]
        if self.emb is not None:
            h = h + self.emb(F.silu(emb))[:, :, None, None]  # [N, C_out] → [N, C_out, 1, 1]
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        return self.skip(x) + h


class Attention(nn.Module):
    """Multi-head attention on token sequences: ``x`` [S, L, C] attends to ``context`` [S, M, C_ctx].

    Self-attention when ``context`` is None. Pre-LayerNorm on query and context; the caller
    adds the residual. Heads: C = n_heads · head_channels.
    """

    def __init__(self, channels: int, head_channels: int, context_channels: int | None = None):
        super().__init__()
        if channels % head_channels:
            raise ValueError(f"channels {channels} not divisible by head_channels {head_channels}")
        self.n_heads = channels // head_channels
        self.head_channels = head_channels
        self.norm = nn.LayerNorm(channels)
        self.cross = context_channels is not None
        self.norm_ctx = nn.LayerNorm(context_channels) if self.cross else None
        kv_in = context_channels if self.cross else channels
        self.to_q = nn.Linear(channels, channels)
        self.to_kv = nn.Linear(kv_in, 2 * channels)
        self.proj = nn.Linear(channels, channels)

    def _heads(self, t: torch.Tensor) -> torch.Tensor:
        # [S, L, nh·hc] → [S, L, nh, hc] → [S, nh, L, hc]
        S, L = t.shape[0], t.shape[1]
        return t.reshape(S, L, self.n_heads, self.head_channels).transpose(1, 2)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        S, L, C = x.shape[0], x.shape[1], x.shape[2]
        xn = self.norm(x)
        ctx = self.norm_ctx(context) if self.cross else xn
        q = self._heads(self.to_q(xn))  # [S, nh, L, hc]
        k, v = self.to_kv(ctx).chunk(2, dim=-1)  # each [S, M, C]
        out = F.scaled_dot_product_attention(q, self._heads(k), self._heads(v))  # [S, nh, L, hc]
        out = out.transpose(1, 2).reshape(S, L, C)  # [S, nh, L, hc] → [S, L, C]
        return self.proj(out)


def image_to_tokens(x: torch.Tensor) -> torch.Tensor:
    """[N, C, h, w] → [N, h·w, C]."""
    N, C = x.shape[0], x.shape[1]
    return x.reshape(N, C, -1).transpose(1, 2)


def tokens_to_image(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """[N, h·w, C] → [N, C, h, w] with h, w taken from ``like`` [N, C, h, w]."""
    return t.transpose(1, 2).reshape(like.shape)


class SpatialSelfAttention(nn.Module):
    """Self-attention over the h·w positions of each image: x [N, C, h, w] → same (residual)."""

    def __init__(self, channels: int, head_channels: int):
        super().__init__()
        self.attn = Attention(channels, head_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = image_to_tokens(x)  # [N, h·w, C]
        return x + tokens_to_image(self.attn(t), x)
