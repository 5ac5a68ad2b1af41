"""Spatio-temporal UNet F_θ on video latents (DESIGN §4; the paper's SVD-based denoisers, scaled down).

Both denoisers are this network:

* inverse: x = c_in·x_σ (noisy G-buffer latent) ‖ cond = scaled RGB-video latent; a learned
  domain embedding (one per G-buffer, index into GBUFFERS) is added to the time embedding;
  the det. model may also read the frames at full resolution (``pixel_channels``, a patch stem);
* forward: x = c_in·x_σ (noisy RGB latent) ‖ cond = 5 × (4 G-buffer latent channels + mask);
  cross-attention at every level (encoder, middle, decoder) to the env encoder's feature
  map of that level, tokens = that level's h_l·w_l positions of the same frame.

Layout: x, cond [B, F, C, h, w]; internally images are flattened to N = B·F for the
spatial layers and to S = B·h·w sequences of F frames for temporal attention.
Levels use ceil-halving (stride-2 conv, pad 1) so any even latent size works; the decoder
crops upsampled maps to the skip's size. The EDM preconditioning is *not* in here (train/edm.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from diffren.runtime.contract import FORWARD_COND_CHANNELS, LATENT_CHANNELS
from diffren.runtime.io.formats import GBUFFERS

from .layers import (
    Attention, Downsample, ResBlock, SpatialSelfAttention, Upsample, group_norm, image_to_tokens, tokens_to_image,
)


@dataclass(frozen=True)
class UNetConfig:
    in_channels: int = LATENT_CHANNELS  # channels of the (preconditioned) noisy latent x
    cond_channels: int = LATENT_CHANNELS  # channels of the concatenated condition (4 inverse, 25 forward)
    out_channels: int = LATENT_CHANNELS  # channels of F_x
    channels: tuple[int, ...] = (32, 64, 128)  # width per level; level l runs at ceil(h/2^l)
    n_res_blocks: int = 1  # ResBlocks per encoder level (decoder: one more, as ADM)
    attention_levels: tuple[bool, ...] = (False, True, True)  # spatial self-attention per level
    temporal_levels: tuple[bool, ...] = (True, True, True)  # temporal attention (over F) per level
    head_channels: int = 32  # channels per attention head (all attention types)
    emb_channels: int = 256  # width of the time (+ domain) embedding
    fourier_channels: int = 64  # sinusoidal features of c_noise fed to the embedding MLP
    fourier_max_freq: float = 64.0  # highest angular frequency of those features (lowest is 0.5)
    n_domains: int = 0  # learned domain embeddings (inverse: len(GBUFFERS) = 5; forward: 0)
    env_channels: tuple[int, ...] | None = None  # env-feature channels per level (forward) or None
    dropout: float = 0.0  # dropout inside ResBlocks
    # full-resolution pixel condition (the det. inverse model, issue 12): cond carries, after its
    # cond_channels latent channels, pixel_channels more: the input frames' encodings space-to-depth
    # at the latent grid (runtime/guided.py det_pixel_cond). A patch stem (1×1 conv to
    # pixel_width, SiLU, 3×3 conv, zero-initialised) adds them to conv_in's output, so a model grown
    # from one without them (grow_pixel_stem) starts exactly where it was.
    pixel_channels: int = 0
    pixel_width: int = 64

    def __post_init__(self):
        L = len(self.channels)
        if len(self.attention_levels) != L or len(self.temporal_levels) != L:
            raise ValueError(f"attention_levels/temporal_levels need {L} entries (one per level)")
        if self.env_channels is not None and len(self.env_channels) != L:
            raise ValueError(f"env_channels needs {L} entries (one per level), got {self.env_channels}")
        if self.fourier_channels % 2:
            raise ValueError("fourier_channels must be even")
        for c in self.channels:
            if c % self.head_channels:
                raise ValueError(f"level width {c} not divisible by head_channels {self.head_channels}")

    @property
    def n_levels(self) -> int:
        return len(self.channels)

    @classmethod
    def inverse(cls, **kw) -> "UNetConfig":
        """The inverse renderer: cond = scaled RGB latent, one domain per G-buffer."""
        return cls(**{"cond_channels": LATENT_CHANNELS, "n_domains": len(GBUFFERS), **kw})

    @classmethod
    def forward(cls, env_channels: tuple[int, ...] = (32, 64, 64), **kw) -> "UNetConfig":
        """The forward renderer: cond = 5 × (latent + mask), cross-attention to env features."""
        return cls(**{"cond_channels": FORWARD_COND_CHANNELS, "n_domains": 0, "env_channels": env_channels, **kw})


def fourier_features(c_noise: torch.Tensor, n: int, max_freq: float) -> torch.Tensor:
    """c_noise [B] → [B, n]: cos/sin at n/2 geometric frequencies in [0.5, max_freq] rad per unit.

    c_noise = ¼ ln σ spans ≈ [−1.6, 1.6] for σ ∈ [0.002, 700]; the frequencies are chosen so
    the features separate neighbouring σ of a Karras schedule.
    """
    half = n // 2
    freqs = torch.exp(torch.linspace(math.log(0.5), math.log(max_freq), half, dtype=torch.float32))
    arg = c_noise.to(torch.float32)[:, None] * freqs[None, :]  # [B, n/2]
    return torch.cat([torch.cos(arg), torch.sin(arg)], dim=1)


class TemporalAttention(nn.Module):
    """Self-attention across frames at each spatial position: x [B·F, C, h, w] → same (residual).

    No frame-position encoding: the layer is equivariant to frame order, so windows of any
    length F (including 1) and any offset behave alike; order information comes from the
    per-frame conditions.
    """

    def __init__(self, channels: int, head_channels: int):
        super().__init__()
        self.attn = Attention(channels, head_channels)

    def forward(self, x: torch.Tensor, B: torch.Tensor | int) -> torch.Tensor:
        N, C, h, w = x.shape[0], x.shape[1], x.shape[2], x.shape[3]
        Fr = N // B
        t = x.reshape(B, Fr, C, h, w).permute(0, 3, 4, 1, 2)  # [B, F, C, h, w] → [B, h, w, F, C]
        t = t.reshape(B * h * w, Fr, C)  # [S = B·h·w, F, C]
        t = self.attn(t)  # [S, F, C]
        t = t.reshape(B, h, w, Fr, C).permute(0, 3, 4, 1, 2)  # → [B, F, C, h, w]
        return x + t.reshape(N, C, h, w)  # → [B·F, C, h, w]


class CrossAttention(nn.Module):
    """Each position of x [N, C, h, w] attends to the env tokens [N, M, C_env] of its frame."""

    def __init__(self, channels: int, head_channels: int, context_channels: int):
        super().__init__()
        self.attn = Attention(channels, head_channels, context_channels)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        t = image_to_tokens(x)  # [N, h·w, C]
        return x + tokens_to_image(self.attn(t, context), x)


class Block(nn.Module):
    """ResBlock → [spatial self-attn] → [env cross-attn] → [temporal attn], all at one level."""

    def __init__(self, c_in, c_out, cfg: UNetConfig, level: int):
        super().__init__()
        self.level = level
        self.res = ResBlock(c_in, c_out, cfg.emb_channels, cfg.dropout)
        hc = cfg.head_channels
        self.spatial = SpatialSelfAttention(c_out, hc) if cfg.attention_levels[level] else None
        self.cross = CrossAttention(c_out, hc, cfg.env_channels[level]) if cfg.env_channels is not None else None
        self.temporal = TemporalAttention(c_out, hc) if cfg.temporal_levels[level] else None

    def forward(self, x, emb, B, env_tokens):
        x = self.res(x, emb)
        if self.spatial is not None:
            x = self.spatial(x)
        if self.cross is not None:
            x = self.cross(x, env_tokens[self.level])
        if self.temporal is not None:
            x = self.temporal(x, B)
        return x


class SpatioTemporalUNet(nn.Module):
    """F_θ(x, c_noise, cond[, domain][, env_feats]) → F_x, all video tensors [B, F, C, h, w]."""

    def __init__(self, cfg: UNetConfig = UNetConfig.inverse()):
        super().__init__()
        self.config = cfg
        chs, E = cfg.channels, cfg.emb_channels
        # ---- time (+ domain) embedding
        self.emb_mlp = nn.Sequential(nn.Linear(cfg.fourier_channels, E), nn.SiLU(), nn.Linear(E, E))
        self.domain_emb = nn.Embedding(cfg.n_domains, E) if cfg.n_domains > 0 else None
        # ---- encoder
        self.conv_in = nn.Conv2d(cfg.in_channels + cfg.cond_channels, chs[0], 3, padding=1)
        self.pixel_stem = None
        if cfg.pixel_channels:
            self.pixel_stem = nn.Sequential(nn.Conv2d(cfg.pixel_channels, cfg.pixel_width, 1), nn.SiLU(),
                                            nn.Conv2d(cfg.pixel_width, chs[0], 3, padding=1))
            nn.init.zeros_(self.pixel_stem[2].weight)
            nn.init.zeros_(self.pixel_stem[2].bias)
        self.down_blocks = nn.ModuleList()
        skip_chs = [chs[0]]
        c = chs[0]
        for lvl, c_out in enumerate(chs):
            for _ in range(cfg.n_res_blocks):
                self.down_blocks.append(Block(c, c_out, cfg, lvl))
                c = c_out
                skip_chs.append(c)
            if lvl < len(chs) - 1:
                self.down_blocks.append(Downsample(c))
                skip_chs.append(c)
        # ---- middle
        L = len(chs) - 1
        self.mid1 = Block(c, c, cfg, L)
        self.mid2 = Block(c, c, cfg, L)
        # ---- decoder
        self.up_blocks = nn.ModuleList()
        for lvl in reversed(range(len(chs))):
            for _ in range(cfg.n_res_blocks + 1):
                self.up_blocks.append(Block(c + skip_chs.pop(), chs[lvl], cfg, lvl))
                c = chs[lvl]
            if lvl > 0:
                self.up_blocks.append(Upsample(c))
        assert not skip_chs
        self.norm_out = group_norm(c)
        self.conv_out = nn.Conv2d(c, cfg.out_channels, 3, padding=1)
        nn.init.zeros_(self.conv_out.weight)  # F_x = 0 at init: D(x) = c_skip·x (EDM/ADM practice)
        nn.init.zeros_(self.conv_out.bias)

    def _check(self, x, c_noise, cond, domain, env_feats):
        cfg = self.config
        if x.dim() != 5 or x.shape[2] != cfg.in_channels:
            raise ValueError(f"x must be [B, F, {cfg.in_channels}, h, w], got {tuple(x.shape)}")
        C = cfg.cond_channels + cfg.pixel_channels
        if cond.shape[:2] != x.shape[:2] or cond.shape[3:] != x.shape[3:] or cond.shape[2] != C:
            raise ValueError(f"cond must be [B, F, {C}, h, w] = {tuple(x.shape[:2])}+…, got {tuple(cond.shape)}")
        if c_noise.shape != (x.shape[0],):
            raise ValueError(f"c_noise must be [B] = [{x.shape[0]}], got {tuple(c_noise.shape)}")
        if (cfg.n_domains > 0) != (domain is not None):
            raise ValueError(f"domain is {'required' if cfg.n_domains else 'not accepted'} "
                             f"(n_domains = {cfg.n_domains})")
        if domain is not None and (domain.shape != (x.shape[0],) or domain.dtype != torch.int64):
            raise ValueError(f"domain must be int64 [B], got {domain.dtype} {tuple(domain.shape)}")
        if (cfg.env_channels is not None) != (env_feats is not None):
            raise ValueError(f"env_feats is {'required' if cfg.env_channels else 'not accepted'}")
        if env_feats is not None:
            if len(env_feats) != cfg.n_levels:
                raise ValueError(f"need {cfg.n_levels} env feature maps, got {len(env_feats)}")
            for lvl, e in enumerate(env_feats):
                if e.dim() != 5 or e.shape[:2] != x.shape[:2] or e.shape[2] != cfg.env_channels[lvl]:
                    raise ValueError(f"env_feats[{lvl}] must be [B, F, {cfg.env_channels[lvl]}, h_l, w_l], "
                                     f"got {tuple(e.shape)}")

    def forward(self, x, c_noise, cond, domain=None, env_feats=None):
        if not torch.jit.is_tracing():
            self._check(x, c_noise, cond, domain, env_feats)
        B, Fr, h, w = x.shape[0], x.shape[1], x.shape[3], x.shape[4]
        N = B * Fr
        # ---- embedding [B, E] → per image [N, E]
        emb = self.emb_mlp(fourier_features(c_noise, self.config.fourier_channels, self.config.fourier_max_freq))
        if self.domain_emb is not None:
            emb = emb + self.domain_emb(domain)  # the paper's domain embedding, added to the time embedding
        E = emb.shape[1]
        emb = emb[:, None, :].expand(B, Fr, E).reshape(N, E)  # [B, E] → [B, F, E] → [N, E]
        # ---- env tokens per level: [B, F, C_l, h_l, w_l] → [N, h_l·w_l, C_l]
        env_tokens = None
        if env_feats is not None:
            env_tokens = [e.reshape(N, e.shape[2], -1).transpose(1, 2) for e in env_feats]
        # ---- encoder
        pix = None
        if self.pixel_stem is not None:  # cond = RGB latent ‖ pixel condition
            Cc = self.config.cond_channels
            cond, pix = cond[:, :, :Cc], cond[:, :, Cc:]
        hx = torch.cat([x, cond], dim=2).reshape(N, -1, h, w)  # [B, F, C_x+C_c, h, w] → [N, C_x+C_c, h, w]
        hx = self.conv_in(hx)  # [N, C0, h, w]
        if pix is not None:  # the full-resolution frames, patch-embedded at the latent grid
            hx = hx + self.pixel_stem(pix.reshape(N, self.config.pixel_channels, h, w))
        skips = [hx]
        for blk in self.down_blocks:
            hx = blk(hx) if isinstance(blk, Downsample) else blk(hx, emb, B, env_tokens)
            skips.append(hx)
        # ---- middle
        hx = self.mid2(self.mid1(hx, emb, B, env_tokens), emb, B, env_tokens)
        # ---- decoder
        for blk in self.up_blocks:
            if isinstance(blk, Upsample):
                nxt = skips[-1]
                hx = blk(hx)[:, :, : nxt.shape[2], : nxt.shape[3]]  # [N, C, 2h_l, 2w_l] → crop to the skip
            else:
                hx = blk(torch.cat([hx, skips.pop()], dim=1), emb, B, env_tokens)
        out = self.conv_out(F.silu(self.norm_out(hx)))  # [N, C_out, h, w]
        return out.reshape(B, Fr, self.config.out_channels, h, w)  # → [B, F, C_out, h, w]


def grow_pixel_stem(unet: SpatioTemporalUNet, pixel_channels: int, pixel_width: int = 64) -> SpatioTemporalUNet:
    """``unet`` (no pixel condition) → the same network with a zero-initialised pixel stem
    (UNetConfig.pixel_channels): its output equals ``unet``'s for any pixel condition."""
    import dataclasses

    if unet.config.pixel_channels:
        raise ValueError(f"the UNet already reads {unet.config.pixel_channels} pixel channels")
    cfg = dataclasses.replace(unet.config, pixel_channels=int(pixel_channels), pixel_width=int(pixel_width))
    grown = SpatioTemporalUNet(cfg)
    missing, unexpected = grown.load_state_dict(unet.state_dict(), strict=False)
    if unexpected or any(not k.startswith("pixel_stem.") for k in missing):
        raise ValueError(f"grow_pixel_stem: state mismatch {missing} {unexpected}")
    return grown
