"""Train the G-buffer decoder (train/tiny_vae.py GBufferDecoder) in a trained VAE's latent space.

``diffren train gbuffer-decoder --data DIR --out CKPT_DIR [--vae VAE_DIR]`` reads the image
cache of DIR and its latent cache under the VAE (built if missing: the cache the denoisers
train on). Each sample is one frame with all five G-buffers: their scaled latents, each with
its mask, in the forward condition layout; each buffer is kept with probability ``keep``
(at least one; the all-present case, the runtime's usual one, with probability
``p_all``), a dropped buffer's latent is zeros with mask 0. Loss: L1 between the decoded and
the true buffer images (runtime/encodings.py gbuffer_encode; the scalars as one channel)
over the kept buffers, on random aligned crops (``crop`` pixels, ``crop/8`` latents).

Adam, warm-up then cosine decay to 10 % of ``lr``. Checkpoint ``gbuffer_decoder``
(safetensors + JSON, resumable via ``gbuffer_decoder.state.pt``); the JSON records the VAE's
latent-space identity (``latent_id``) and ``latent_scale``. At the end the held-out report
``gbuffer_decoder.eval.json`` gives, per buffer, the PSNR of the joint decoder with all
buffers present, with the buffer alone, and (when ``VAE_DIR`` holds ``vae_tiny``) of the
tiny VAE's per-buffer decoder on the same latents.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.contract import GBUFFER_DECODER_CHANNELS, GBUFFER_DECODER_SLICES
from diffren.runtime.encodings import pack_gbuffer_latents
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS

from . import data as D
from .train_vae import (
    CSVLog, _jsonable, build_latents, eval_split, load_vae, open_in_latent_space, optimizer_step, progress, psnr01,
    restore_run_state, rng_state, run_info, save_state, set_threads,
)

NAME = "gbuffer_decoder"


@dataclass
class GBufferDecoderTrainArgs:
    data: str  # clip directory or image cache
    out: str  # checkpoint directory (gbuffer_decoder.*)
    vae: str | None = None  # dir of the full VAE (default: out)
    steps: int = 4000
    seed: int = 0
    batch: int = 16
    threads: int | None = 1
    lr: float = 1e-3
    warmup: int = 100
    crop: int = 64  # pixels, multiple of 8; 0 = full frames
    keep: float = 0.7  # per-buffer keep probability of a partial sample
    p_all: float = 0.5  # probability that a sample has every buffer
    small: bool = False  # a few channels (tests)
    ckpt_every: int = 500
    log_every: int = 10
    cache: str | None = None
    latents: str | None = None
    workers: int = 1
    eval_data: str | None = None
    holdout: float = 0.05
    eval_clips: int = 32
    eval_frames: int = 2
    command: list[str] | None = None
    progress: bool = True


def small_config():
    from .tiny_vae import GBufferDecoderConfig

    return GBufferDecoderConfig(channels=(8, 8, 8), blocks=(1, 1, 1))


def _lr_at(step: int, a: GBufferDecoderTrainArgs) -> float:
    warm = min(1.0, (step + 1) / max(1, a.warmup))
    t = min(1.0, step / max(1, a.steps))
    return a.lr * warm * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * t)))


def frame_rows(store: D.ClipStore, clip_ids: list[int], frames_per_clip: int | None = None) -> np.ndarray:
    """Rows (frames) of clips that carry all five G-buffers; ``frames_per_clip``: evenly spaced."""
    rows = []
    for i in clip_ids:
        if not all(store.has(i, b) for b in GBUFFERS):
            continue
        n = store.clips[i].frames
        fs = range(n) if frames_per_clip is None else np.unique(
            np.linspace(0, n - 1, max(1, min(frames_per_clip, n))).round().astype(int))
        rows.extend(store.clips[i].start + int(f) for f in fs)
    return np.asarray(rows, np.int64)


def targets(images: dict[str, np.ndarray]) -> np.ndarray:
    """Buffer images ``{b: [N, 3, H, W]}`` → the decoder's target ``[N, 9, H, W]`` (scalars: channel 0)."""
    return np.concatenate([np.asarray(images[b][:, :GBUFFER_DECODER_CHANNELS[b]], np.float32) for b in GBUFFERS], axis=1)


def channel_mask(keep: np.ndarray) -> np.ndarray:
    """``keep [N, 5]`` → per output channel ``[N, 9, 1, 1]``."""
    return np.repeat(keep, [GBUFFER_DECODER_CHANNELS[b] for b in GBUFFERS], axis=1)[:, :, None, None].astype(np.float32)


class FrameSampler:
    """Random frames with all five buffers: (images ``[n, 9, H, W]``, scaled latents by buffer)."""

    def __init__(self, images: D.ClipStore, latents: D.ClipStore, clip_ids: list[int]):
        if [c.name for c in images.clips] != [c.name for c in latents.clips]:
            raise DiffrenError(f"{latents.path} does not hold the clips of {images.path} in order; rebuild it")
        self.images, self.latents = images, latents
        self.rows = frame_rows(images, clip_ids)
        if not len(self.rows):
            raise DiffrenError(f"{images.path}: no frame carries all of {', '.join(GBUFFERS)}")

    def get(self, rows) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        rows = np.sort(np.asarray(rows))
        img = targets({b: self.images.arrays[b][rows] for b in GBUFFERS})
        lat = {b: np.asarray(self.latents.arrays[b][rows], np.float32) for b in GBUFFERS}
        return img, lat

    def sample(self, batch: int, rng: np.random.Generator, crop: int):
        img, lat = self.get(self.rows[rng.integers(len(self.rows), size=batch)])
        h, w = lat[GBUFFERS[0]].shape[-2:]
        d = img.shape[-1] // w
        cl = crop // d if crop else h
        if cl < min(h, w):
            io, lo = [], {b: [] for b in GBUFFERS}
            for i in range(batch):
                y, x = int(rng.integers(h - cl + 1)), int(rng.integers(w - cl + 1))
                io.append(img[i, :, d * y:d * (y + cl), d * x:d * (x + cl)])
                for b in GBUFFERS:
                    lo[b].append(lat[b][i, :, y:y + cl, x:x + cl])
            img, lat = np.stack(io), {b: np.stack(v) for b, v in lo.items()}
        return img, lat


def draw_keep(batch: int, rng: np.random.Generator, keep: float, p_all: float) -> np.ndarray:
    """``[batch, 5]`` of 0/1: all ones with probability ``p_all``, else each 1 with ``keep`` (≥ one 1)."""
    k = (rng.random((batch, len(GBUFFERS))) < keep).astype(np.float32)
    k[rng.random(batch) < p_all] = 1.0
    empty = k.sum(axis=1) == 0
    k[empty, rng.integers(len(GBUFFERS), size=int(empty.sum()))] = 1.0
    return k


@torch.no_grad()
def evaluate(dec, images: D.ClipStore, latents: D.ClipStore, clip_ids: list[int], latent_scale: float,
             tiny=None, frames_per_clip: int = 2, batch: int = 16) -> dict:
    """Per buffer PSNR (dB, [−1, 1] mapped to [0, 1]) on held-out frames: the joint decoder with
    every buffer present ("joint"), with the buffer alone ("alone"), and the tiny VAE's
    per-buffer decoder on the same latents ("tiny")."""
    dec.eval()
    sampler = FrameSampler(images, latents, clip_ids)
    rows = frame_rows(images, clip_ids, frames_per_clip)
    vals = {b: {"joint": [], "alone": [], "tiny": []} for b in GBUFFERS}
    for s in range(0, len(rows), batch):
        img, lat = sampler.get(rows[s:s + batch])
        n = len(img)
        ref = (img + 1) * 0.5
        full = dec(torch.from_numpy(pack_gbuffer_latents(lat, np.ones((n, len(GBUFFERS)), np.float32)))).clamp(-1, 1).numpy()
        for k, b in enumerate(GBUFFERS):
            one = np.zeros((n, len(GBUFFERS)), np.float32)
            one[:, k] = 1
            alone = dec(torch.from_numpy(pack_gbuffer_latents(lat, one))).clamp(-1, 1).numpy()
            sl = GBUFFER_DECODER_SLICES[b]
            vals[b]["joint"].append(psnr01(ref[:, sl], (full[:, sl] + 1) * 0.5))
            vals[b]["alone"].append(psnr01(ref[:, sl], (alone[:, sl] + 1) * 0.5))
            if tiny is not None:
                t = tiny.decode(torch.from_numpy(lat[b]) / latent_scale).clamp(-1, 1)
                if GBUFFER_DECODER_CHANNELS[b] == 1:  # the runtime reads a scalar as the mean of the 3 (gbuffer_decode)
                    t = t.mean(1, keepdim=True)
                vals[b]["tiny"].append(psnr01(ref[:, sl], (t.numpy() + 1) * 0.5))
    res = {b: {k: float(np.mean(np.concatenate(v))) for k, v in d.items() if v} for b, d in vals.items()}
    for b in res:
        res[b]["frames"] = int(len(rows))
    return res


def train_gbuffer_decoder(a: GBufferDecoderTrainArgs) -> dict:
    from .checkpoint import load_checkpoint, save_checkpoint
    from .tiny_vae import GBufferDecoder, GBufferDecoderConfig

    set_threads(a.threads)
    if a.crop and a.crop % 8:
        raise DiffrenError(f"--crop must be a multiple of 8, got {a.crop}")
    if not (0.0 < a.keep <= 1.0 and 0.0 <= a.p_all <= 1.0):
        raise DiffrenError(f"--keep must be in (0, 1] and --p-all in [0, 1], got {a.keep}, {a.p_all}")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    vae_dir = Path(a.vae or a.out)
    vae, latent_scale, vae_id = load_vae(vae_dir)
    del vae
    images = D.resolve_image_cache(a.data, a.cache, workers=a.workers)
    latents = D.open_latent_cache(build_latents(images, vae_dir, a.latents, a.threads, a.progress).path)
    train_ids, eval_store, eval_ids = eval_split(images, a.eval_data, a.holdout, a.seed, a.eval_clips, a.workers)
    eval_lat = latents if eval_store is images else D.open_latent_cache(
        build_latents(eval_store, vae_dir, None, a.threads, a.progress).path)
    sampler = FrameSampler(images, latents, train_ids)

    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)

    def new_model():
        cfg = small_config() if a.small else GBufferDecoderConfig()
        return GBufferDecoder(cfg), cfg

    dec, cfg, step, state = open_in_latent_space(out, NAME, vae_id, vae_dir, new_model, "G-buffer decoder")
    D.log(f"{NAME}: {len(sampler.rows)} training frames")
    dec.train()
    opt = torch.optim.Adam(dec.parameters(), lr=a.lr)
    restore_run_state(state, opt, rng)
    logf = CSVLog(out / f"{NAME}.log.csv", ["step", "loss", "lr", "sec_per_step", "time"], step)
    info = run_info(a.command, a.data, a.steps, a.seed, trainer=NAME, args=_jsonable(asdict(a)))
    tiny = None
    if (vae_dir / "vae_tiny.json").is_file():
        tiny = load_checkpoint(vae_dir, "vae_tiny")[0].eval()

    def checkpoint(final: bool = False):
        extra = {**info, "step": step, "latent_scale": latent_scale, "latent_id": vae_id,
                 "vae": str((vae_dir / "vae").resolve()), "image_cache": str(images.path),
                 "latent_cache": str(latents.path), "train_clips": len(train_ids), "train_frames": int(len(sampler.rows))}
        if final and eval_ids:
            ev = evaluate(dec, eval_store, eval_lat, eval_ids, latent_scale, tiny, a.eval_frames)
            dec.train()
            extra["eval"] = ev
            (out / f"{NAME}.eval.json").write_text(json.dumps(
                {"step": step, "eval_data": str(eval_store.path),
                 "clips": [eval_store.clips[i].name for i in eval_ids], "psnr": ev}, indent=1))
        save_state(out, NAME, {"step": step, "model": dec.state_dict(), "optimizer": opt.state_dict(),
                               "rng": rng_state(rng), "torch_rng": torch.get_rng_state()})
        save_checkpoint(out, NAME, dec, cfg, extra)
        return extra

    t_start = time.perf_counter()
    t_last, n_last = time.perf_counter(), 0
    times = []
    bar = progress(a.steps, step, NAME) if a.progress else None
    while step < a.steps:
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, a)
        img, lat = sampler.sample(a.batch, rng, a.crop)
        keep = draw_keep(a.batch, rng, a.keep, a.p_all)
        pred = dec(torch.from_numpy(pack_gbuffer_latents(lat, keep)))
        w = torch.from_numpy(channel_mask(keep))
        loss = ((pred - torch.from_numpy(img)).abs() * w).sum() / (w.sum() * img.shape[-2] * img.shape[-1])
        optimizer_step(opt, loss, "G-buffer decoder", step)
        step += 1
        dt = time.perf_counter() - t0
        times.append(dt)
        n_last += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(l1=f"{loss.item():.4f}")
        if step % a.log_every == 0 or step == a.steps:
            now = time.perf_counter()
            logf.write({"step": step, "loss": loss.item(), "lr": opt.param_groups[0]["lr"],
                        "sec_per_step": (now - t_last) / n_last, "time": time.time()})
            t_last, n_last = now, 0
        if step % a.ckpt_every == 0 and step < a.steps:
            checkpoint()
    if bar is not None:
        bar.close()
    extra = checkpoint(final=True)
    summary = {"step": step, "sec_per_step": float(np.median(times)) if times else None,
               "seconds": time.perf_counter() - t_start, "eval": extra.get("eval")}
    D.log(f"{NAME}: step {step}" + (f", {summary['sec_per_step']:.3f} s/step" if times else ""))
    for b, v in (extra.get("eval") or {}).items():
        D.log(f"  {b}: joint {v['joint']:.2f} dB, alone {v['alone']:.2f}" + (f", tiny VAE {v['tiny']:.2f}" if "tiny" in v else ""))
    return summary
