"""End-to-end fine-tuning of the inverse renderer's det. path through its decoders (issue 12, part 2).

E2E fine-tuning (Garcia et al., WACV 2025; Lotus): the det. one-step model is trained with the
task losses *where the buffers live*, on what the deployed decompose path produces from it:

    RGB frames (exposure-normalised) → the bundle's RGB encoder (frozen, the deployed one)
      → D(0; σ_det, cond, domain=k) for the five buffers  (the det. UNet: trained)
      → the joint G-buffer decoder                        (frozen: keeps the latents decodable
                                                           by every other decoding path)
      → the guided G-buffer decoder on the full-resolution frames (trained)
      → the nine G-buffer codes.

Losses on covered pixels (train/train_guided_gbuffer.py loss_fn: L1 of the albedo sRGB,
roughness, metallic and depth codes, angular 1 − cos + L1 for normals), plus a scale-invariant
albedo term (per-channel least-squares scale, as si-PSNR) and a scale/shift-invariant depth term
(per frame, MiDaS), on the guided output and, weighted ``base_weight``, on the joint decoder's
output too (so that the joint and per-buffer decoding paths do not drift from the latents they
were trained on).

Anchored buffers (``anchor`` = a checkpoint directory, ``anchor_buffers``): for those buffers the
target is not the truth but the output of the chain built from the anchor's checkpoints (frozen),
computed on the same batch: a distillation term that keeps them where the anchor had them while
the other buffers are tuned (``anchor_latent`` > 0 adds an MSE between those buffers' det. latents
and the anchor's, so that every decoding path keeps them too). Measured reason (TRAINING.md stage
5): with the truth as target, the held-out roughness and metallic RMSE rose (0.200 → 0.226, 0.214 →
0.248) while normals improved; roughness and metallic are per-object constants that 800 clips let
the shared UNet memorise.

Pixel condition (``pixel_cond``, stage 8 on): the det. UNet is grown by a zero-initialised patch stem
(train/unet.py grow_pixel_stem) that reads the frames themselves, space-to-depth at the latent grid
(runtime/models/det_condition.py det_pixel_cond, the same encodings the guided decoder reads), so that the model
starts exactly where it was and its first layer sees pixels the 8×, 4-channel latent drops; the stem
has its own learning rate (``lr_pixel``). Measured (runtime/assets/bundle/TRAINING.md stage 8): it
fits the training clips better and the held-out ones no better, with 985 clips.

Windows of 1–8 frames are mixed (``frames_mix``) at a constant 8 frames per step, so the
per-frame variant is trained as well as the video model. EMA of both trained models; resumable.

``diffren train inverse-e2e --cache GGCACHE --bundle BUNDLE --ckpt CKPT --out OUT --steps N``:
GGCACHE is a ``diffren train guided-gbuffer-cache`` (its normalised frames, coverage and target
codes are used), BUNDLE the bundle whose RGB encoder makes the condition (the deployed one),
CKPT the checkpoints to start from (inverse_det, gbuffer_decoder, guided_gbuffer_decoder).
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from diffren.runtime.contract import GBUFFER_DECODER_SLICES, LATENT_CHANNELS
from diffren.runtime.stages.ensemble import mirror_frames, mirror_normals
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.encodings import frame_encodings

from .ema import EMA
from .guided_common import cosine_lr, crop_origin
from .train_guided_gbuffer import loss_fn as code_loss, scalar_mse
from .train_vae import (
    CSVLog, _jsonable, load_state, optimizer_step, progress, rng_state, run_info, save_state, set_rng_state,
    set_threads,
)

UNET_NAME = "inverse_det"
JOINT_NAME = "gbuffer_decoder"
GUIDED_NAME = "guided_gbuffer_decoder"
STATE_NAME = "inverse_e2e"
_S = GBUFFER_DECODER_SLICES


@dataclass
class E2EArgs:
    cache: str
    bundle: str
    ckpt: str
    out: str
    eval_cache: str | None = None
    steps: int = 4000
    seed: int = 0
    frames_per_step: int = 8
    frames_mix: str = "8:0.5,4:0.2,2:0.15,1:0.15"  # window length: probability
    crop: int = 64  # decoder crop in pixels (multiple of 8; 0 = whole frames)
    lr_unet: float = 2e-5
    lr_decoder: float = 2e-4
    warmup: int = 100
    ema: float = 0.999
    grad_clip: float = 1.0
    base_weight: float = 0.5
    si_weight: float = 0.5
    ssi_weight: float = 0.5
    scalar_l2: float = 0.0  # weight of an MSE term on roughness and metallic (their metric is an RMSE)
    scalar_l1: float = 1.0  # weight of their L1 term (0: the MSE alone)
    angle: bool = False  # normals' angular term: the angle itself (train_guided_gbuffer.normal_angle), not 1 − cos
    anchor: str | None = None  # checkpoint dir whose chain gives the targets of anchor_buffers (module docstring)
    anchor_buffers: str = "roughness,metallic"
    anchor_latent: float = 0.0  # weight of an MSE between the anchored buffers' det. latents and the anchor's
    pixel_cond: bool = False  # the det. UNet also reads the full-resolution frames (train/unet.py grow_pixel_stem)
    pixel_width: int = 64  # its patch stem's width
    lr_pixel: float = 3e-4  # learning rate of the (new, zero-initialised) patch stem
    augment: bool = False  # mirror windows (normal x negated) with p = ½ (E2EClips)
    threads: int | None = 1
    max_clips: int | None = None
    eval_clips: int = 16
    ckpt_every: int = 250
    log_every: int = 10
    command: list[str] | None = None
    progress: bool = True


def parse_mix(spec: str, frames_per_step: int) -> tuple[np.ndarray, np.ndarray]:
    """``"8:0.5,4:0.2,…"`` → (window lengths, probabilities); each length divides frames_per_step."""
    try:
        pairs = [(int(a), float(b)) for a, b in (p.split(":") for p in spec.split(",") if p.strip())]
    except ValueError:
        raise DiffrenError(f"frames mix '{spec}': expected LENGTH:PROBABILITY pairs, e.g. 8:0.5,1:0.5") from None
    if not pairs or any(n < 1 or frames_per_step % n or p < 0 for n, p in pairs) or sum(p for _, p in pairs) <= 0:
        raise DiffrenError(f"frames mix '{spec}': lengths must divide {frames_per_step}, probabilities ≥ 0")
    n = np.asarray([a for a, _ in pairs])
    p = np.asarray([b for _, b in pairs], np.float64)
    return n, p / p.sum()


class E2EClips:
    """The cache's clips in memory: the deployed RGB condition ``[F, 4, h, w]`` (the bundle's
    encoder, computed once here; with ``augment`` also that of the mirrored frames), the frames as
    cached (float16, normalised HDR: their encodings are made per window, which keeps 2,000 clips
    within ~7 GB), target codes and coverage.

    Augmentation (``augment``, :meth:`sample`): each window is mirrored left-right with p = ½ (every
    buffer mirrored, the normal's camera-space x negated: OpenGL axes, x right, DESIGN §3.2): another
    clip the same renderer could have made, a mirrored scene under a mirrored env map. Windows are not
    reversed in time: the chain has no frame-position encoding (train/unet.py TemporalAttention; every
    other layer is per frame), so a reversed window gives the reversed output and the same loss
    (tests/test_e2e_inverse.py test_chain_is_frame_order_equivariant). The shipped stage-9 run drew a
    reversal too, which changed nothing but its random stream."""

    def __init__(self, files: list[Path], bundle: str, threads: int = 1, show_progress: bool = True,
                 pixel: bool = False, augment: bool = False):
        from diffren.runtime.models.bundle import load_bundle
        from diffren.runtime.models.codec import LatentCodec

        if not files:
            raise DiffrenError("inverse-e2e: no cached clips")
        self.pixel, self.augment = bool(pixel), bool(augment)
        codec = LatentCodec(load_bundle(bundle, threads=threads))
        self.clips = []
        bar = progress(len(files), 0, "inverse-e2e: encode clips") if show_progress else None
        for f in files:
            z = np.load(f)
            rgb = np.clip(np.asarray(z["rgb"], np.float32), 0.0, 65504.0)
            cond, pads = codec.encode_rgb(rgb)
            if any(pads):
                raise DiffrenError(f"{f}: frames of {rgb.shape[1:3]} need padding; inverse-e2e takes multiples of 8")
            c = {"cond": cond[0].astype(np.float32), "rgb": rgb.astype(np.float16),
                 "target": np.asarray(z["target"]), "alpha": np.asarray(z["alpha"]), "name": f.stem}
            if self.augment:
                c["cond_mirror"] = codec.encode_rgb(mirror_frames(rgb))[0][0].astype(np.float32)
            self.clips.append(c)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        self.encoder = codec.encoder_graph

    @staticmethod
    def frames(c: dict, f0: int = 0, n: int | None = None, mirror: bool = False) -> np.ndarray:
        """The guided decoder's frame encodings ``[n, H, W, 6]`` (float32) of frames f0…f0+n."""
        rgb = np.asarray(c["rgb"][f0:None if n is None else f0 + n], np.float32)
        return frame_encodings(mirror_frames(rgb) if mirror else rgb).astype(np.float32)

    def cond(self, c: dict, f0: int, n: int, mirror: bool = False, enc: np.ndarray | None = None) -> np.ndarray:
        """The det. UNet's condition of frames f0…f0+n of clip ``c``: the RGB latent ``[n, 4, h, w]``,
        and with ``pixel`` the frames space-to-depth after it (runtime/models/det_condition.py det_pixel_cond);
        ``enc``: those frames' :meth:`frames`, where the caller has them already."""
        from diffren.runtime.contract import VAE_DOWNSAMPLE
        from diffren.runtime.models.det_condition import space_to_depth

        lat = c["cond_mirror" if mirror else "cond"][f0:f0 + n]
        if not self.pixel:
            return lat
        enc = self.frames(c, f0, n, mirror) if enc is None else enc
        return np.concatenate([lat, space_to_depth(enc, VAE_DOWNSAMPLE)], 1)

    def sample(self, rng: np.random.Generator, window: int, clips: int, crop: int) -> dict:
        """``clips`` windows of ``window`` frames, one decoder crop (aligned to the latent grid) per window
        (with ``augment``, each mirrored with p = ½: class docstring)."""
        conds, frames, targets, alphas, crops, augs = [], [], [], [], [], []
        for _ in range(clips):
            c = self.clips[int(rng.integers(len(self.clips)))]
            F, _, h, w = c["cond"].shape
            n = min(window, F)
            f0 = int(rng.integers(F - n + 1))
            mirror = bool(rng.random() < 0.5) if self.augment else False
            d = c["rgb"].shape[1] // h
            y, x, cl = crop_origin(rng, h, w, d, crop)
            sl = (slice(f0, f0 + n), slice(d * y, d * (y + cl)), slice(d * x, d * (x + cl)))
            enc = self.frames(c, f0, n, mirror)  # once: the decoder's frames and the pixel condition
            cond = self.cond(c, f0, n, mirror, enc)
            target = np.asarray(c["target"][f0:f0 + n], np.float32)
            alpha = np.asarray(c["alpha"][f0:f0 + n])
            if mirror:
                target, alpha = mirror_target(target), mirror_frames(alpha)
            conds.append(cond)
            frames.append(enc[:, sl[1], sl[2]])
            targets.append(target[:, sl[1], sl[2]])
            alphas.append(alpha[:, sl[1], sl[2]])
            crops.append((y, x, cl))
            augs.append(mirror)
        t = lambda a, perm: torch.from_numpy(np.ascontiguousarray(np.stack(a).astype(np.float32))).permute(*perm)  # noqa: E731
        return {"cond": t(conds, (0, 1, 2, 3, 4)),                      # [B, n, 4, h, w]
                "frames": t(frames, (0, 1, 4, 2, 3)).flatten(0, 1),     # [B·n, 6, H', W']
                "target": t(targets, (0, 1, 4, 2, 3)).flatten(0, 1),    # [B·n, 9, H', W']
                "alpha": t(alphas, (0, 1, 4, 2, 3)).flatten(0, 1),      # [B·n, 1, H', W']
                "crops": crops, "augment": augs}                          # mirrored, per window


def mirror_target(target: np.ndarray) -> np.ndarray:
    """Target codes ``[..., H, W, 9]`` of a left-right mirrored image (runtime/ensemble.py's convention:
    every buffer mirrored, the camera-space normal's x negated; the normal code is xyz as is). Depth,
    albedo and the scalars are unchanged by a mirror."""
    t = np.array(mirror_frames(target), np.float32)
    t[..., _S["normal"]] = mirror_normals(target[..., _S["normal"]])
    return t


def pack_latents(lat: torch.Tensor) -> torch.Tensor:
    """Det. latents ``[B, 5, n, 4, h, w]`` (GBUFFERS order) → the joint decoder's input
    ``[B·n, 25, h, w]`` (runtime/encodings.py pack_gbuffer_latents: 4 latent channels then a
    mask of ones per buffer)."""
    B, K, n, C, h, w = lat.shape
    ones = torch.ones(B, K, n, 1, h, w, dtype=lat.dtype)
    return torch.cat([lat, ones], 3).permute(0, 2, 1, 3, 4, 5).reshape(B * n, K * (C + 1), h, w)


class E2EChain(torch.nn.Module):
    """RGB condition → det. latents → joint codes → guided codes (module docstring)."""

    def __init__(self, unet, joint, guided, sigma_det: float):
        super().__init__()
        from .edm import EDMDenoiser

        self.denoiser, self.joint, self.guided, self.sigma_det = EDMDenoiser(unet), joint, guided, float(sigma_det)

    def latents(self, cond: torch.Tensor) -> torch.Tensor:
        """``cond [B, n, 4(+pixel), h, w]`` → the five buffers' latents ``[B, 5, n, 4, h, w]`` (x = 0 at σ_det)."""
        B, n, _, h, w = cond.shape
        K = len(GBUFFERS)
        c = cond.repeat_interleave(K, 0)
        dom = torch.arange(K).repeat(B)
        x = torch.zeros(B * K, n, LATENT_CHANNELS, h, w, dtype=cond.dtype)
        lat = self.denoiser(x, self.sigma_det, c, domain=dom)
        return lat.reshape(B, K, n, LATENT_CHANNELS, h, w)

    def decode(self, packed: torch.Tensor, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        base = self.joint(packed)
        return base, self.guided(packed, torch.cat([base, frames], 1))

    def forward(self, cond, frames, crops=None, return_latents: bool = False):
        lat = self.latents(cond)
        packed = pack_latents(lat)
        if crops is not None:
            n = cond.shape[1]
            packed = torch.stack([packed[i * n:(i + 1) * n, :, y:y + cl, x:x + cl]
                                  for i, (y, x, cl) in enumerate(crops)]).flatten(0, 1)
        base, codes = self.decode(packed, frames)
        return (base, codes, lat) if return_latents else (base, codes)


def si_albedo_loss(pred: torch.Tensor, target: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """L1 of the albedo in [0, 1] after the per-image, per-channel least-squares scale (si-PSNR's)."""
    p, t = (pred[:, _S["albedo"]] + 1) / 2, (target[:, _S["albedo"]] + 1) / 2
    s = (p * t * cov).sum((2, 3), keepdim=True) / ((p * p * cov).sum((2, 3), keepdim=True)).clamp_min(1e-6)
    return ((s * p - t).abs() * cov).sum() / (3 * cov.sum()).clamp_min(1.0)


def ssi_depth_loss(pred: torch.Tensor, target: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """L1 of the depth code after the per-image least-squares scale and shift (MiDaS)."""
    p, t = pred[:, _S["depth"]], target[:, _S["depth"]]
    n = cov.sum((2, 3), keepdim=True).clamp_min(1.0)
    mp, mt = (p * cov).sum((2, 3), keepdim=True) / n, (t * cov).sum((2, 3), keepdim=True) / n
    var = (((p - mp) ** 2) * cov).sum((2, 3), keepdim=True)
    s = (((p - mp) * (t - mt)) * cov).sum((2, 3), keepdim=True) / var.clamp_min(1e-6)
    return ((s * (p - mp) + mt - t).abs() * cov).sum() / cov.sum().clamp_min(1.0)


def anchored_target(target: torch.Tensor, anchor_codes: torch.Tensor, buffers: tuple[str, ...]) -> torch.Tensor:
    """``target`` with the code channels of ``buffers`` replaced by the anchor chain's output."""
    t = target.clone()
    for b in buffers:
        t[:, _S[b]] = anchor_codes[:, _S[b]]
    return t


def parse_anchor_buffers(spec: str) -> tuple[str, ...]:
    names = tuple(b.strip() for b in spec.split(",") if b.strip())
    bad = [b for b in names if b not in _S]
    if bad or not names:
        raise DiffrenError(f"--anchor-buffers '{spec}': choose from {', '.join(_S)}")
    return names


def task_loss(codes, target, alpha, si_weight: float, ssi_weight: float, scalar_l2: float = 0.0,
              angle: bool = False, scalar_l1: float = 1.0) -> torch.Tensor:
    cov = (alpha > 0.5).float()
    loss = (code_loss(codes, target, alpha, angle, scalar_l1=scalar_l1) + si_weight * si_albedo_loss(codes, target, cov)
            + ssi_weight * ssi_depth_loss(codes, target, cov))
    return loss + scalar_l2 * scalar_mse(codes, target, cov) if scalar_l2 else loss


@torch.no_grad()
def evaluate(chain: E2EChain, clips: E2EClips) -> dict:
    """Held-out metrics of whole clips (all frames in one window, whole frames decoded): the
    guided and joint outputs' albedo PSNR / si-PSNR (display values), normal angular error,
    roughness / metallic RMSE, on covered pixels."""
    from diffren.runtime.eval.metrics import si_psnr

    from .train_guided_gbuffer import code_metrics, mean_reports

    chain.eval()
    acc: dict[str, list] = {"guided": [], "joint": []}
    for c in clips.clips:
        cond = torch.from_numpy(clips.cond(c, 0, c["cond"].shape[0]))[None]
        frames = torch.from_numpy(clips.frames(c)).permute(0, 3, 1, 2)
        base, guided = chain(cond, frames)
        t = np.asarray(c["target"], np.float32)
        cov = np.asarray(c["alpha"], np.float32)[..., 0] > 0.5
        for name, out in (("guided", guided), ("joint", base)):
            p = out.permute(0, 2, 3, 1).numpy()
            p[..., _S["albedo"]] = np.clip(p[..., _S["albedo"]], -1.0, 1.0)  # albedo as displayed
            row = code_metrics(p, t, cov)
            row["albedo_si_psnr"] = float(si_psnr((p[..., _S["albedo"]] + 1) / 2, (t[..., _S["albedo"]] + 1) / 2, cov))
            acc[name].append(row)
    chain.train()
    chain.joint.eval()
    return mean_reports(acc)


def _load_models(a: E2EArgs, out: Path):
    """(unet, joint, guided, ema_unet, ema_guided, {name: checkpoint extra}, state or None, step)."""
    from .checkpoint import load_checkpoint

    state = load_state(out, STATE_NAME)
    src = out if state is not None else Path(a.ckpt)
    for name in (UNET_NAME, GUIDED_NAME):
        if not (src / f"{name}.json").is_file():
            raise DiffrenError(f"{src / name}.json: missing (the checkpoints to fine-tune; `diffren train recover`)")
    if not (Path(a.ckpt) / f"{JOINT_NAME}.json").is_file():
        raise DiffrenError(f"{Path(a.ckpt) / JOINT_NAME}.json: missing (the joint G-buffer decoder)")
    ema_unet, _, unet_extra = load_checkpoint(src, UNET_NAME)
    ema_guided, _, guided_extra = load_checkpoint(src, GUIDED_NAME)
    joint, _, _ = load_checkpoint(Path(a.ckpt), JOINT_NAME)
    if a.pixel_cond and not ema_unet.config.pixel_channels:  # grown here; a resumed run has it already
        from diffren.runtime.contract import DET_PIXEL_CHANNELS

        from .unet import grow_pixel_stem

        ema_unet = grow_pixel_stem(ema_unet, DET_PIXEL_CHANNELS, a.pixel_width)
    if ema_unet.config.pixel_channels and not a.pixel_cond:
        raise DiffrenError(f"{src / UNET_NAME}: reads the pixel condition; pass --pixel-cond")
    unet, guided = copy.deepcopy(ema_unet), copy.deepcopy(ema_guided)
    step = 0
    if state is not None:
        unet.load_state_dict(state["unet"])
        guided.load_state_dict(state["guided"])
        step = int(state["step"])
    for m in (ema_unet, ema_guided, joint):
        m.eval()
        for p in m.parameters():
            p.requires_grad_(False)
    return unet, joint, guided, ema_unet, ema_guided, {UNET_NAME: unet_extra, GUIDED_NAME: guided_extra}, state, step


def train_inverse_e2e(a: E2EArgs) -> dict:
    from diffren.runtime.models.bundle import load_bundle

    from .checkpoint import save_checkpoint

    set_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    windows, probs = parse_mix(a.frames_mix, a.frames_per_step)
    if a.crop % 8:
        raise DiffrenError(f"--crop {a.crop}: must be a multiple of 8 (the latent grid)")
    files = sorted(Path(a.cache).glob("clip_*.npz"))[:a.max_clips]
    if len(files) < 2:
        raise DiffrenError(f"{a.cache}: needs at least 2 cached clips (`diffren train guided-gbuffer-cache`)")
    eval_files = sorted(Path(a.eval_cache).glob("clip_*.npz"))[:a.eval_clips] if a.eval_cache else []
    sigma_det = load_bundle(a.bundle).sigma_det
    unet, joint, guided, ema_unet, ema_guided, extras, state, step = _load_models(a, out)
    unet_extra = extras[UNET_NAME]
    # what export reads from the guided decoder's record (its input exposure) carries over
    guided_keep = {k: v for k, v in extras[GUIDED_NAME].items() if k in ("rgb_exposure_reference", "cache")}
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    stem = [p for n, p in unet.named_parameters() if n.startswith("pixel_stem.")]
    body = [p for n, p in unet.named_parameters() if not n.startswith("pixel_stem.")]
    groups = [{"params": body, "lr": a.lr_unet, "base": a.lr_unet},
              {"params": list(guided.parameters()), "lr": a.lr_decoder, "base": a.lr_decoder}]
    if stem:
        groups.append({"params": stem, "lr": a.lr_pixel, "base": a.lr_pixel})
    opt = torch.optim.Adam(groups)
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        set_rng_state(rng, state["rng"])
        torch.set_rng_state(state["torch_rng"])
    train = E2EClips(files, a.bundle, a.threads or 1, a.progress, pixel=a.pixel_cond, augment=a.augment)
    held = E2EClips(eval_files, a.bundle, a.threads or 1, a.progress, pixel=a.pixel_cond) if eval_files else None
    chain = E2EChain(unet, joint, guided, sigma_det).train()
    chain.joint.eval()
    anchor_chain, anchor_buffers = None, ()
    if a.anchor:
        from .checkpoint import load_checkpoint

        anchor_buffers = parse_anchor_buffers(a.anchor_buffers)
        for name in (UNET_NAME, GUIDED_NAME):
            if not (Path(a.anchor) / f"{name}.json").is_file():
                raise DiffrenError(f"--anchor {a.anchor}: no {name}.json")
        anchor_unet = load_checkpoint(Path(a.anchor), UNET_NAME)[0]
        if a.pixel_cond and not anchor_unet.config.pixel_channels:  # a zero stem: the anchor's own output
            from .unet import grow_pixel_stem

            anchor_unet = grow_pixel_stem(anchor_unet, unet.config.pixel_channels, unet.config.pixel_width)
        anchor_chain = E2EChain(anchor_unet, joint,
                                load_checkpoint(Path(a.anchor), GUIDED_NAME)[0], sigma_det).eval()
        for p in anchor_chain.parameters():
            p.requires_grad_(False)
    ema_chain = E2EChain(ema_unet, joint, ema_guided, sigma_det)
    emas = [(EMA(unet, a.ema, ema_model=ema_unet), unet), (EMA(guided, a.ema, ema_model=ema_guided), guided)]
    params = list(unet.parameters()) + list(guided.parameters())
    info = run_info(a.command, a.cache, a.steps, a.seed, trainer="inverse-e2e", args=_jsonable(asdict(a)),
                    init=str(Path(a.ckpt).resolve()), anchor=str(Path(a.anchor).resolve()) if a.anchor else None,
                    train_clips=len(files), encoder_graph=train.encoder,
                    sigma_det=sigma_det, **{k: unet_extra[k] for k in ("vae_id", "latent_scale", "det_input")
                                             if k in unet_extra})
    start_eval = None
    if held is not None and state is None:
        start_eval = evaluate(ema_chain, held)
        (out / "inverse_e2e.start_eval.json").write_text(json.dumps(start_eval, indent=1))
    elif (out / "inverse_e2e.start_eval.json").is_file():
        start_eval = json.loads((out / "inverse_e2e.start_eval.json").read_text())
    logf = CSVLog(out / f"{STATE_NAME}.log.csv", ["step", "loss", "window", "lr", "sec_per_step", "time"], step)

    def checkpoint(final: bool = False) -> dict:
        rec = {**info, "step": step}
        if final and held is not None:
            rec["eval"] = {"start": start_eval, "end": evaluate(ema_chain, held)}
            (out / "inverse_e2e.eval.json").write_text(json.dumps({"step": step, **rec["eval"]}, indent=1))
        save_state(out, STATE_NAME, {"step": step, "unet": unet.state_dict(), "guided": guided.state_dict(),
                                     "optimizer": opt.state_dict(), "rng": rng_state(rng),
                                     "torch_rng": torch.get_rng_state()})
        save_checkpoint(out, UNET_NAME, ema_unet, ema_unet.config, {**unet_extra, **rec, "e2e": True})
        save_checkpoint(out, GUIDED_NAME, ema_guided, ema_guided.config, {**guided_keep, **rec, "e2e": True})
        return rec

    t_start, t_last, n_last, times = time.perf_counter(), time.perf_counter(), 0, []
    bar = progress(a.steps, step, "inverse-e2e") if a.progress else None
    while step < a.steps:
        t0 = time.perf_counter()
        scale = cosine_lr(step, SimpleNamespace(lr=1.0, warmup=a.warmup, steps=a.steps))  # shared shape, per group
        for g in opt.param_groups:
            g["lr"] = g["base"] * scale
        n = int(rng.choice(windows, p=probs))
        b = train.sample(rng, n, a.frames_per_step // n, a.crop)
        base, codes, lat = chain(b["cond"], b["frames"], b["crops"], return_latents=True)
        t_guided = t_base = b["target"]
        latent_term = 0.0
        if anchor_chain is not None:
            with torch.no_grad():
                a_base, a_codes, a_lat = anchor_chain(b["cond"], b["frames"], b["crops"], return_latents=True)
            t_guided = anchored_target(b["target"], a_codes, anchor_buffers)
            t_base = anchored_target(b["target"], a_base, anchor_buffers)
            if a.anchor_latent:
                idx = [GBUFFERS.index(x) for x in anchor_buffers]
                latent_term = a.anchor_latent * ((lat[:, idx] - a_lat[:, idx]) ** 2).mean()
        loss = (task_loss(codes, t_guided, b["alpha"], a.si_weight, a.ssi_weight, a.scalar_l2, a.angle, a.scalar_l1)
                + a.base_weight * task_loss(base, t_base, b["alpha"], a.si_weight, a.ssi_weight, a.scalar_l2, a.angle,
                                            a.scalar_l1)
                + latent_term)
        optimizer_step(opt, loss, "inverse e2e", step, params, a.grad_clip)
        for ema, m in emas:
            ema.update(m, step)
        step += 1
        times.append(time.perf_counter() - t0)
        n_last += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}", n=n)
        if step % a.log_every == 0 or step == a.steps:
            now = time.perf_counter()
            logf.write({"step": step, "loss": loss.item(), "window": n, "lr": opt.param_groups[0]["lr"],
                        "sec_per_step": (now - t_last) / n_last, "time": time.time()})
            t_last, n_last = now, 0
        if step % a.ckpt_every == 0 and step < a.steps:
            checkpoint()
    if bar is not None:
        bar.close()
    rec = checkpoint(final=True)
    return {"step": step, "sec_per_step": float(np.median(times)) if times else None,
            "seconds": time.perf_counter() - t_start, "eval": rec.get("eval")}
