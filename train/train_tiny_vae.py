"""Train the tiny VAE (train/tiny_vae.py) into the latent space of a trained VAE.

``diffren train vae-tiny --data DIR --out CKPT_DIR [--vae VAE_DIR]`` reads the image cache
of DIR and its latent cache under the VAE (built if missing: the same cache the denoisers
train on), and trains, in one loss per step:

* the decoder on the full encoder's latents against the true images:
  L1(tiny_dec(z / latent_scale), image), on random aligned crops (``crop`` pixels, a
  multiple of 8, ``crop/8`` latents);
* the encoder onto the full encoder's posterior means, in scaled units (unit variance):
  ``enc_weight`` · MSE(tiny_enc(image) · latent_scale, z), on full frames (the full
  encoder's latents near a crop edge depend on pixels outside the crop).

Adam, linear warm-up then cosine decay to 10 % of ``lr``. Checkpoints ``vae_tiny``
(safetensors + JSON, resumable via ``vae_tiny.state.pt``); the JSON records the VAE it
was distilled from (``latent_id`` = its latent-space identity, ``latent_scale``). At the
end the held-out report ``vae_tiny.eval.json`` gives, per image kind, the PSNR of the
full VAE, of the tiny decoder on full latents, and of the tiny round trip.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.errors import DiffrenError

from . import data as D
from .train_vae import (
    VAE_NAME, CSVLog, _jsonable, build_latents, eval_split, load_vae, open_in_latent_space, optimizer_step, progress, psnr01,
    restore_run_state, rng_state, run_info, save_state, set_threads,
)

TINY_NAME = "vae_tiny"


@dataclass
class TinyVAETrainArgs:
    data: str  # clip directory or image cache
    out: str  # checkpoint directory (vae_tiny.*)
    vae: str | None = None  # dir of the full VAE (default: out)
    steps: int = 4000
    seed: int = 0
    batch: int = 16
    threads: int | None = 1
    lr: float = 1e-3
    warmup: int = 100
    crop: int = 64  # decoder crop (pixels, multiple of 8); 0 = full frames
    enc_weight: float = 1.0
    small: bool = False  # a few channels (tests)
    ckpt_every: int = 500
    log_every: int = 10
    cache: str | None = None
    latents: str | None = None
    workers: int = 1
    eval_data: str | None = None  # held-out clip dir / image cache (default: hold out clips of data)
    holdout: float = 0.05
    eval_clips: int = 32
    eval_frames: int = 1
    command: list[str] | None = None
    progress: bool = True


def small_tiny_config():
    from .tiny_vae import TinyVAEConfig

    return TinyVAEConfig(channels=(8, 8, 16), blocks=(1, 1, 1))


def _lr_at(step: int, a: TinyVAETrainArgs) -> float:
    warm = min(1.0, (step + 1) / max(1, a.warmup))
    t = min(1.0, step / max(1, a.steps))
    return a.lr * warm * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * t)))


class PairSampler:
    """Random (image, scaled latent) rows of the same frame across kinds, as VAEImageSampler."""

    def __init__(self, images: D.ClipStore, latents: D.ClipStore, clip_ids: list[int]):
        if [c.name for c in images.clips] != [c.name for c in latents.clips]:
            raise DiffrenError(f"{latents.path} does not hold the clips of {images.path} in order; rebuild it")
        self.images, self.latents = images, latents
        self.rows = D.VAEImageSampler(images, clip_ids).by_kind
        self.kinds = list(self.rows)

    def sample(self, batch: int, rng: np.random.Generator):
        idx = []
        for _ in range(batch):
            k = self.kinds[int(rng.integers(len(self.kinds)))]
            idx.append((k, int(self.rows[k][int(rng.integers(len(self.rows[k])))])))
        img = np.stack([np.asarray(self.images.arrays[k][r], np.float32) for k, r in idx])
        lat = np.stack([np.asarray(self.latents.arrays[k][r], np.float32) for k, r in idx])
        return img, lat


def _crop_pairs(img: np.ndarray, lat: np.ndarray, crop: int, rng: np.random.Generator):
    d = img.shape[-1] // lat.shape[-1]
    cl = crop // d
    h, w = lat.shape[-2:]
    if not crop or cl >= min(h, w):
        return img, lat
    io, lo = [], []
    for i in range(len(img)):
        y, x = int(rng.integers(h - cl + 1)), int(rng.integers(w - cl + 1))
        lo.append(lat[i, :, y:y + cl, x:x + cl])
        io.append(img[i, :, d * y:d * (y + cl), d * x:d * (x + cl)])
    return np.stack(io), np.stack(lo)


@torch.no_grad()
def evaluate_tiny(tiny, vae, latent_scale: float, store: D.ClipStore, clip_ids: list[int], frames_per_clip: int = 1,
                  batch: int = 16) -> dict:
    """Per kind: PSNR (dB, images in [−1, 1] mapped to [0, 1]) of the full VAE round trip,
    the tiny decoder on the full encoder's latents, and the tiny round trip; and the RMSE of
    the tiny encoder's latents against the full one's, in scaled units."""
    tiny.eval()
    res = {}
    for k in D.KINDS:
        imgs = []
        for i in clip_ids:
            if not store.has(i, k):
                continue
            n = store.clips[i].frames
            fs = np.unique(np.linspace(0, n - 1, max(1, min(frames_per_clip, n))).round().astype(int))
            imgs.append(np.asarray(store.rows(k, i)[fs], np.float32))
        if not imgs:
            continue
        imgs = np.concatenate(imgs)
        vals = {"full": [], "tiny_decoder": [], "tiny": []}
        sq = []
        for s in range(0, len(imgs), batch):
            x = torch.from_numpy(imgs[s:s + batch])
            ref01 = (imgs[s:s + batch] + 1) * 0.5
            z_full, _ = vae.encode(x)
            z_tiny, _ = tiny.encode(x)
            for key, img in (("full", vae.decode(z_full)), ("tiny_decoder", tiny.decode(z_full)),
                             ("tiny", tiny.decode(z_tiny))):
                vals[key].append(psnr01(ref01, (img.clamp(-1, 1).numpy() + 1) * 0.5))
            sq.append(((z_tiny - z_full) * latent_scale).pow(2).mean(dim=(1, 2, 3)).numpy())
        res[k] = {key: float(np.mean(np.concatenate(v))) for key, v in vals.items()}
        res[k]["latent_rmse"] = float(np.sqrt(np.mean(np.concatenate(sq))))
        res[k]["images"] = int(len(imgs))
    return res


def train_tiny_vae(a: TinyVAETrainArgs) -> dict:
    from .checkpoint import save_checkpoint
    from .tiny_vae import TinyVAE, TinyVAEConfig

    set_threads(a.threads)
    if a.crop and a.crop % 8:
        raise DiffrenError(f"--crop must be a multiple of 8, got {a.crop}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    vae_dir = Path(a.vae or a.out)
    vae, latent_scale, vae_id = load_vae(vae_dir)
    images = D.resolve_image_cache(a.data, a.cache, workers=a.workers)
    latents = D.open_latent_cache(build_latents(images, vae_dir, a.latents, a.threads, a.progress).path)
    train_ids, eval_store, eval_ids = eval_split(images, a.eval_data, a.holdout, a.seed, a.eval_clips, a.workers)
    sampler = PairSampler(images, latents, train_ids)

    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)

    def new_model():
        cfg = small_tiny_config() if a.small else TinyVAEConfig()
        return TinyVAE(cfg), cfg

    tiny, cfg, step, state = open_in_latent_space(out, TINY_NAME, vae_id, vae_dir, new_model, "tiny VAE")
    tiny.train()
    opt = torch.optim.Adam(tiny.parameters(), lr=a.lr)
    restore_run_state(state, opt, rng)
    logf = CSVLog(out / f"{TINY_NAME}.log.csv", ["step", "loss", "dec_l1", "enc_mse", "lr", "sec_per_step", "time"], step)
    info = run_info(a.command, a.data, a.steps, a.seed, trainer="vae_tiny", args=_jsonable(asdict(a)))

    def checkpoint(final: bool = False):
        extra = {**info, "step": step, "latent_scale": latent_scale, "latent_id": vae_id,
                 "distilled_from": str((vae_dir / VAE_NAME).resolve()), "kinds": list(D.KINDS),
                 "image_cache": str(images.path), "latent_cache": str(latents.path), "train_clips": len(train_ids)}
        if final and eval_ids:
            ev = evaluate_tiny(tiny, vae, latent_scale, eval_store, eval_ids, a.eval_frames)
            tiny.train()
            extra["eval"] = ev
            (out / f"{TINY_NAME}.eval.json").write_text(json.dumps(
                {"step": step, "eval_data": str(eval_store.path),
                 "clips": [eval_store.clips[i].name for i in eval_ids], "psnr": ev}, indent=1))
        save_state(out, TINY_NAME, {"step": step, "model": tiny.state_dict(), "optimizer": opt.state_dict(),
                                    "rng": rng_state(rng), "torch_rng": torch.get_rng_state()})
        save_checkpoint(out, TINY_NAME, tiny, cfg, extra)
        return extra

    t_start = time.perf_counter()
    t_last, n_last = time.perf_counter(), 0
    times = []
    bar = progress(a.steps, step, "vae-tiny") if a.progress else None
    while step < a.steps:
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, a)
        img_np, lat_np = sampler.sample(a.batch, rng)
        ci, cl = _crop_pairs(img_np, lat_np, a.crop, rng)
        dec_l1 = (tiny.decode(torch.from_numpy(cl) / latent_scale) - torch.from_numpy(ci)).abs().mean()
        enc_mse = (tiny.encode(torch.from_numpy(img_np))[0] * latent_scale - torch.from_numpy(lat_np)).pow(2).mean()
        loss = dec_l1 + a.enc_weight * enc_mse
        optimizer_step(opt, loss, "tiny VAE", step)
        step += 1
        dt = time.perf_counter() - t0
        times.append(dt)
        n_last += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(dec_l1=f"{dec_l1.item():.4f}", enc_mse=f"{enc_mse.item():.4f}")
        if step % a.log_every == 0 or step == a.steps:
            now = time.perf_counter()
            logf.write({"step": step, "loss": loss.item(), "dec_l1": dec_l1.item(), "enc_mse": enc_mse.item(),
                        "lr": opt.param_groups[0]["lr"], "sec_per_step": (now - t_last) / n_last, "time": time.time()})
            t_last, n_last = now, 0
        if step % a.ckpt_every == 0 and step < a.steps:
            checkpoint()
    if bar is not None:
        bar.close()
    extra = checkpoint(final=True)
    summary = {"step": step, "sec_per_step": float(np.median(times)) if times else None,
               "seconds": time.perf_counter() - t_start, "eval": extra.get("eval")}
    D.log(f"vae-tiny: step {step}" + (f", {summary['sec_per_step']:.3f} s/step" if times else ""))
    for k, v in (extra.get("eval") or {}).items():
        D.log(f"  {k}: full {v['full']:.2f} dB, tiny decoder {v['tiny_decoder']:.2f}, tiny {v['tiny']:.2f}, "
              f"latent RMSE {v['latent_rmse']:.3f}")
    return summary
