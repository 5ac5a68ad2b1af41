"""Train the inverse renderer's guided G-buffer decoder (train/guided_decoder.py gbuffer_config; issue 12).

``diffren train guided-gbuffer-cache --data DIR --bundle BUNDLE --cache CACHE`` runs the
deployed decompose path of BUNDLE on every clip (runtime/decompose.py: the input frames
exposure-normalised by manifest ``rgb_exposure_reference``, the RGB latent, the det. one-step
model for all five buffers) and stores per clip the packed latents, the joint decoder's output
(the guided decoder's starting point), the normalised frames, the coverage and the ground-truth
buffer codes (runtime/encodings.py gbuffer_encode, as the G-buffer decoder's targets).

``diffren train guided-gbuffer-decoder --cache CACHE --out CKPT_DIR`` fits the decoder with losses
where the buffers live (E2E fine-tuning, Garcia et al., WACV 2025): on covered pixels, L1 of the
albedo's sRGB code, of roughness, metallic and depth codes, and the angular term 1 − cos between
predicted and true normals; L1 of the normal code everywhere (its length is the estimated
coverage). Random aligned crops, Adam, cosine decay, EMA. The report gives held-out albedo PSNR,
normal angular error and roughness / metallic RMSE of the guided decoder and of its start (joint).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.contract import GBUFFER_DECODER_CHANNELS, GBUFFER_DECODER_SLICES
from diffren.runtime.errors import DiffrenError

from .guided_common import cache_files, crop_origin, fill_cache, fit

NAME = "guided_gbuffer_decoder"
_S = GBUFFER_DECODER_SLICES


def target_codes(clip) -> np.ndarray:
    """Ground-truth buffer codes ``[F, H, W, 9]`` of a clip (gbuffer_encode; scalars one channel)."""
    from diffren.runtime.encodings import depth_range, gbuffer_encode
    from diffren.runtime.io.formats import GBUFFERS

    a = clip.buffers["alpha"]
    parts = []
    for b in GBUFFERS:
        nf = depth_range(clip.buffers[b], a) if b == "depth" else None
        enc = gbuffer_encode(b, clip.buffers[b], nf, a if b == "depth" else None)
        parts.append(enc[..., :GBUFFER_DECODER_CHANNELS[b]])
    return np.concatenate(parts, -1)


def build_cache(data, bundle, cache, threads: int = 1, max_clips: int | None = None, show_progress: bool = True,
                shard: tuple[int, int] = (0, 1)) -> dict:
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.encodings import pack_gbuffer_latents
    from diffren.runtime.eval.evaluate import list_clips
    from diffren.runtime.io.formats import GBUFFERS, read_clip
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.runtime.diffusion.windows import crop_frames

    r = Renderer(load_bundle(bundle, threads=threads))
    if r.decomposer.exposure_reference is None:
        raise DiffrenError(f"{bundle}: the manifest needs rgb_exposure_reference (the input exposure to train at)")
    dirs = list_clips(data)[:max_clips]
    info = {"data": str(data), "bundle": str(bundle), "clips": len(dirs),
            "rgb_exposure_reference": r.decomposer.exposure_reference}

    def arrays_of(_k: int, d: Path) -> dict:
        clip = read_clip(d, load_env=False)
        rgb = clip.buffers["rgb"]
        k = r.decomposer.exposure_factor(rgb)
        rgb_n = rgb * np.float32(k)
        F = rgb.shape[0]
        cond, pads = r.codec.encode_rgb(rgb_n)
        cond = r.decomposer.condition(cond, rgb_n, det=True)
        lat = r.decomposer._sample_group(list(GBUFFERS), cond, F, "inverse_unet_det", 1, "euler", 0, True)
        packed = pack_gbuffer_latents({b: lat[j] for j, b in enumerate(GBUFFERS)})
        base = r.bundle.run("gbuffer_decoder", {"latents": packed})["gbuffers"]
        base = crop_frames(np.asarray(base, np.float32).transpose(0, 2, 3, 1), pads)
        return {"latents": packed.astype(np.float32), "base": base.astype(np.float16),
                "rgb": rgb_n.astype(np.float16), "alpha": clip.buffers["alpha"].astype(np.float16),
                "target": target_codes(clip).astype(np.float16), "k": np.float64(k)}

    return fill_cache(Path(cache), dirs, info, arrays_of, "guided G-buffer cache", show_progress, shard)


class CacheSampler:
    def __init__(self, files: list[Path]):
        from diffren.runtime.models.gbuffer_decoders import gbuffer_guide

        if not files:
            raise DiffrenError("guided G-buffer cache: no clips")
        self.clips = []
        for f in files:
            z = np.load(f)
            guide = gbuffer_guide(np.asarray(z["base"], np.float32), np.asarray(z["rgb"], np.float32)).astype(np.float16)
            self.clips.append((z["latents"], guide, np.asarray(z["target"]), np.asarray(z["alpha"])))

    def sample(self, batch: int, rng: np.random.Generator, crop: int):
        L, G, T, A = [], [], [], []
        for _ in range(batch):
            lat, guide, target, alpha = self.clips[int(rng.integers(len(self.clips)))]
            f = int(rng.integers(lat.shape[0]))
            h, w = lat.shape[-2:]
            d = guide.shape[1] // h
            y, x, cl = crop_origin(rng, h, w, d, crop)
            sl = (f, slice(d * y, d * (y + cl)), slice(d * x, d * (x + cl)))
            L.append(lat[f, :, y:y + cl, x:x + cl])
            G.append(guide[sl].transpose(2, 0, 1))
            T.append(target[sl].transpose(2, 0, 1))
            A.append(alpha[sl].transpose(2, 0, 1))
        as_t = lambda a: torch.from_numpy(np.ascontiguousarray(np.stack(a), np.float32))  # noqa: E731
        return as_t(L), as_t(G), as_t(T), as_t(A)


def normal_angle(pn: torch.Tensor, tn: torch.Tensor) -> torch.Tensor:
    """Angle (radians) between the normal codes ``[N, 3, H, W]``, as atan2(|a × b|, a · b): its
    gradient stays finite at 0 and π (acos's does not), and unlike 1 − cos it does not vanish as
    the error shrinks (d(1 − cos θ)/dθ = sin θ: 0.28 at 16°, where the angle's is 1)."""
    cross = torch.linalg.cross(pn, tn, dim=1)
    sin = (cross.square().sum(1, keepdim=True) + 1e-12).sqrt()
    return torch.atan2(sin, (pn * tn).sum(1, keepdim=True))


def scalar_mse(pred: torch.Tensor, target: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the roughness and metallic codes on covered pixels: L1 alone pulls an
    ambiguous scalar to its median (0 or 1 for metallic), which an RMSE punishes."""
    d = [(pred[:, _S[b]] - target[:, _S[b]]) ** 2 * cov for b in ("roughness", "metallic")]
    return sum(x.sum() for x in d) / (2 * cov.sum()).clamp_min(1.0)


def loss_fn(pred: torch.Tensor, target: torch.Tensor, alpha: torch.Tensor, angle: bool = False,
            scalar_l2: float = 0.0, scalar_l1: float = 1.0) -> torch.Tensor:
    """Task losses on the nine codes (module docstring); ``alpha [N, 1, H, W]``. ``angle``: the
    normals' angular term is the angle itself (:func:`normal_angle`) instead of 1 − cos;
    ``scalar_l2``: weight of an MSE on roughness and metallic beside their L1 (:func:`scalar_mse`);
    ``scalar_l1``: the weight of that L1 (0: the MSE alone, whose minimiser is the conditional mean
    an RMSE rewards, where L1's is the median: 0 or 1 for an ambiguous metal)."""
    cov = (alpha > 0.5).float()
    n_cov = cov.sum().clamp_min(1.0)

    def l1(b):
        return ((pred[:, _S[b]] - target[:, _S[b]]).abs() * cov).sum() / (n_cov * (_S[b].stop - _S[b].start))

    pn, tn = pred[:, _S["normal"]], target[:, _S["normal"]]
    if angle:
        angular = (normal_angle(pn, tn) * cov).sum() / n_cov
    else:
        cos = (pn * tn).sum(1, keepdim=True) / (pn.norm(dim=1, keepdim=True) * tn.norm(dim=1, keepdim=True)).clamp_min(1e-6)
        angular = ((1.0 - cos) * cov).sum() / n_cov
    normal_l1 = (pn - tn).abs().mean()
    loss = l1("albedo") + scalar_l1 * (l1("roughness") + l1("metallic")) + l1("depth") + normal_l1 + angular
    return loss + scalar_l2 * scalar_mse(pred, target, cov) if scalar_l2 else loss


@torch.no_grad()
def evaluate(model, files: list[Path]) -> dict:
    """Held-out metrics of the guided decoder and of its start (the joint decoder's output)."""
    from diffren.runtime.models.gbuffer_decoders import gbuffer_guide

    model.eval()
    acc = {"guided": [], "joint": []}
    for f in files:
        z = np.load(f)
        base = np.asarray(z["base"], np.float32)
        guide = gbuffer_guide(base, np.asarray(z["rgb"], np.float32))
        y = model(torch.from_numpy(z["latents"]), torch.from_numpy(guide.transpose(0, 3, 1, 2).copy())).numpy()
        t = np.asarray(z["target"], np.float32)
        cov = np.asarray(z["alpha"], np.float32)[..., 0] > 0.5
        for name, p in (("guided", y.transpose(0, 2, 3, 1)), ("joint", base)):
            acc[name].append(code_metrics(p, t, cov))
    model.train()
    return mean_reports(acc)


def code_metrics(p: np.ndarray, t: np.ndarray, cov: np.ndarray) -> dict:
    """Codes ``[n, H, W, 9]`` against the true codes on covered pixels ``cov [n, H, W]``: albedo
    PSNR (sRGB in [0, 1]), normal angular error (degrees), roughness / metallic RMSE."""
    pa, ta = (p[..., _S["albedo"]][cov] + 1) / 2, (t[..., _S["albedo"]][cov] + 1) / 2
    pn, tn = p[..., _S["normal"]][cov], t[..., _S["normal"]][cov]
    c = np.sum(pn * tn, -1) / np.maximum(np.linalg.norm(pn, axis=-1) * np.linalg.norm(tn, axis=-1), 1e-6)
    return {
        "albedo_psnr": float(-10 * np.log10(max(np.mean((pa - ta) ** 2), 1e-12))),
        "normal_angular_deg": float(np.degrees(np.arccos(np.clip(c, -1, 1))).mean()),
        "roughness_rmse": float(np.sqrt(np.mean(((p[..., _S["roughness"]][cov] - t[..., _S["roughness"]][cov]) / 2) ** 2))),
        "metallic_rmse": float(np.sqrt(np.mean(((p[..., _S["metallic"]][cov] - t[..., _S["metallic"]][cov]) / 2) ** 2))),
    }


def mean_reports(acc: dict[str, list[dict]]) -> dict:
    """``{decoder: [per-clip metrics]}`` → ``{decoder: {metric: mean over clips}}``."""
    return {k: {m: float(np.mean([r[m] for r in v])) for m in v[0]} for k, v in acc.items()}


@dataclass
class GuidedGBufferTrainArgs:
    cache: str
    out: str
    steps: int = 4000
    seed: int = 0
    batch: int = 8
    crop: int = 64
    lr: float = 1e-3
    warmup: int = 200
    ema: float = 0.999
    threads: int | None = 1
    eval_cache: str | None = None
    holdout: int = 24
    small: bool = False
    init: str | None = None  # checkpoint directory to fine-tune from (its weights and configuration)
    widths: tuple | None = None  # the decoder's widths at H, H/2, H/4, H/8 (None: gbuffer_config's)
    latent_blocks: int | None = None
    angle: bool = False  # normals' angular term: the angle (normal_angle) instead of 1 − cos
    scalar_l2: float = 0.0  # weight of an MSE on roughness and metallic
    ckpt_every: int = 500
    log_every: int = 10
    command: list[str] | None = None
    progress: bool = True


def train_guided_gbuffer_decoder(a: GuidedGBufferTrainArgs) -> dict:
    from .guided_decoder import gbuffer_config

    train_files, eval_files, info_cache = cache_files(a, "guided-gbuffer-cache")
    sampler = CacheSampler(train_files)

    def batch_loss(model, rng):
        lat, guide, target, alpha = sampler.sample(a.batch, rng, a.crop)
        return loss_fn(model(lat, guide), target, alpha, a.angle, a.scalar_l2)

    extra = {"cache": info_cache, "train_clips": len(train_files), "eval_clips": [f.stem for f in eval_files],
             "rgb_exposure_reference": info_cache.get("rgb_exposure_reference")}
    size = {}
    if a.widths:
        size["widths"] = tuple(a.widths)
    if a.latent_blocks is not None:
        size["latent_blocks"] = a.latent_blocks
    cfg = gbuffer_config(widths=(4, 4, 4, 4), latent_blocks=1) if a.small else gbuffer_config(**size)
    return fit(NAME, a, cfg, batch_loss, lambda ema: evaluate(ema, eval_files), extra,
               lambda step, ev: {"step": step, **ev})
