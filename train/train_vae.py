"""Train the VAE on every image kind (RGB, five G-buffers, three env encodings).

Loss (LDM's AutoencoderKL without the GAN/LPIPS terms): per-sample summed L1 (or L2)
reconstruction + ``kl_weight`` (1e-6) × per-sample summed KL, averaged over the batch;
Adam. Random square crops (default 64 px) of random images across all kinds.

Checkpoints (``OUT/vae.safetensors`` + ``vae.json`` through train/checkpoint.py) every
``ckpt_every`` steps and at the end; the optimizer and RNG state go to ``vae.state.pt``
(``torch.save`` of state dicts only) so a run resumes where it stopped. Every checkpoint
carries ``extra["latent_scale"]`` = 1 / std of posterior means over a fixed sample of full
images across kinds (SD-style), and the run's command, data dir, steps and seed. The loss
log is ``vae.log.csv``; the held-out reconstruction PSNR per kind goes to
``vae.eval.json`` and the checkpoint's ``extra["eval_psnr"]``.

This module also holds the bookkeeping the denoiser trainer shares (threads, resumable
state, CSV log, run info).
"""
from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.errors import DiffrenError

from . import data as D

VAE_NAME = "vae"


# --------------------------------------------------------------------------- shared bookkeeping


def set_threads(threads: int | None) -> None:
    if threads:
        torch.set_num_threads(int(threads))
        try:
            torch.set_num_interop_threads(int(threads))
        except RuntimeError:  # already set in this process
            pass


def run_info(command: list[str] | None, data: str, steps: int, seed: int, **more) -> dict:
    """What every checkpoint records about the run that made it."""
    return {
        "command": list(command) if command is not None else list(sys.argv),
        "data": str(Path(data).resolve()),
        "steps": int(steps),
        "seed": int(seed),
        "torch": torch.__version__,
        **more,
    }


def state_path(out: Path, name: str) -> Path:
    return Path(out) / f"{name}.state.pt"


def save_state(out: Path, name: str, state: dict) -> None:
    """Optimizer / raw-weights / RNG state for resuming, written atomically."""
    p = state_path(out, name)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, p)


def load_state(out: Path, name: str) -> dict | None:
    p = state_path(out, name)
    if not p.is_file():
        return None
    return torch.load(p, map_location="cpu", weights_only=True)


def rng_state(rng: np.random.Generator) -> dict:
    s = rng.bit_generator.state
    # ints beyond 64 bits are not tensors; store them as decimal strings (weights_only load)
    return {"bit_generator": s["bit_generator"], "state": str(s["state"]["state"]), "inc": str(s["state"]["inc"]),
            "has_uint32": int(s["has_uint32"]), "uinteger": int(s["uinteger"])}


def set_rng_state(rng: np.random.Generator, d: dict) -> None:
    rng.bit_generator.state = {"bit_generator": d["bit_generator"],
                               "state": {"state": int(d["state"]), "inc": int(d["inc"])},
                               "has_uint32": int(d["has_uint32"]), "uinteger": int(d["uinteger"])}


class CSVLog:
    """Appends rows to ``path`` (header written once); rows past ``resume_step`` from an
    interrupted run are dropped on resume so the log has each step once."""

    def __init__(self, path: Path, fields: list[str], resume_step: int = 0):
        self.path = Path(path)
        self.fields = fields
        if self.path.is_file() and resume_step > 0:
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
            self._rewrite(rows)
        elif not self.path.is_file() or resume_step == 0:
            self._rewrite([])

    def _rewrite(self, rows):
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, self.fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore").writerow(
                {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
            )


def open_in_latent_space(out: Path, name: str, vae_id: str, vae_dir: Path, new_model, describe: str):
    """A model trained into a VAE's latent space (tiny VAE, G-buffer decoder): resumed from
    ``out/name`` (checkpoint + optional ``name.state.pt``), refusing one made for another latent
    space, or ``new_model()`` → (model, config). Returns (model, config, step, state | None)."""
    from .checkpoint import load_checkpoint

    if not (out / f"{name}.json").is_file():
        model, cfg = new_model()
        D.log(f"new {describe} ({sum(p.numel() for p in model.parameters()) / 1e6:.3f} M parameters) "
              f"in the latent space of {vae_dir / VAE_NAME} ({vae_id})")
        return model, cfg, 0, None
    state = load_state(out, name)
    model, cfg, extra = load_checkpoint(out, name)
    if extra.get("latent_id") != vae_id:
        raise DiffrenError(f"{out / name}: made in the latent space of VAE {extra.get('latent_id')}, but "
                           f"{vae_dir / VAE_NAME} is {vae_id}; use a new --out")
    step = int(extra.get("step", 0))
    if state is not None:
        if step != int(state["step"]):
            raise DiffrenError(f"{out}: {name}.json is at step {step}, {name}.state.pt at {state['step']}")
        model.load_state_dict(state["model"])
    D.log(f"resuming {out / name} at step {step}")
    return model, cfg, step, state


def restore_run_state(state: dict | None, opt, rng: np.random.Generator) -> None:
    """Optimizer and RNG streams of a resumed run (``state`` from :func:`load_state`; None: fresh)."""
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        set_rng_state(rng, state["rng"])
        torch.set_rng_state(state["torch_rng"])


def optimizer_step(opt, loss, what: str, step: int, params=None, grad_clip: float = 0.0, hint: str = "lower --lr") -> None:
    """One optimiser step on ``loss``: refuse a non-finite loss (naming ``what`` and the step),
    zero the grads, backward, clip the grad norm of ``params`` to ``grad_clip`` (if > 0), step."""
    if not torch.isfinite(loss):
        raise DiffrenError(f"{what} loss is {loss.item()} at step {step}; {hint}")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    opt.step()


def progress(total: int, initial: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, file=sys.stderr, dynamic_ncols=True, mininterval=1.0)


def psnr01(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-image PSNR (dB) of images in [0, 1], ``[N, C, H, W]`` → ``[N]``."""
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2, axis=(1, 2, 3))
    return 10.0 * np.log10(1.0 / np.maximum(mse, 1e-12))


# --------------------------------------------------------------------------- VAE


def small_vae_config():
    """A tiny VAE for tests (same structure, 8× down, 4 latent channels)."""
    from .vae import VAEConfig

    return VAEConfig(base_channels=8, channel_mult=(1, 1, 2, 2), mid_attention=False)


@dataclass
class VAETrainArgs:
    data: str  # clip directory or image cache
    out: str  # checkpoint directory
    steps: int = 20000
    seed: int = 0
    batch: int = 8
    threads: int | None = 1
    small: bool = False
    lr: float = 2e-4
    crop: int | None = 64  # random square crop; None/0 = full frames
    loss: str = "l1"  # "l1" or "l2"
    kl_weight: float = 1e-6
    ckpt_every: int = 500
    log_every: int = 10
    cache: str | None = None  # image cache dir (default <data>.cache)
    workers: int = 1  # processes reading EXRs while building the cache
    eval_data: str | None = None  # held-out clip dir / cache; default: hold out clips of `data`
    holdout: float = 0.05  # fraction (or count ≥ 1) of clips held out when eval_data is None
    eval_clips: int = 16
    eval_frames: int = 2  # frames per held-out clip per kind (evenly spaced)
    scale_images: int = 288  # images across kinds for the latent-scale estimate
    decoder_from: str | None = None  # fine-tune only the decoder of the VAE in this checkpoint dir
    command: list[str] | None = None
    progress: bool = True


def _vae_encode_fn(vae, batch: int = 16):
    @torch.no_grad()
    def encode(imgs: np.ndarray) -> np.ndarray:
        outs = []
        for s in range(0, len(imgs), batch):
            mean, _ = vae.encode(torch.from_numpy(np.ascontiguousarray(imgs[s : s + batch], np.float32)))
            outs.append(mean.numpy())
        return np.concatenate(outs)

    return encode


def eval_split(store: D.ClipStore, eval_data, holdout: float, seed: int, eval_clips: int, workers: int = 1):
    """(train clip ids, held-out store, its clip ids ≤ ``eval_clips``): every clip of ``store``
    trains when ``eval_data`` (a clip dir or image cache) is given; otherwise ``holdout``
    (a fraction, or a count ≥ 1; at least one clip when there are two) is held out of it."""
    if eval_data:
        eval_store = D.resolve_image_cache(eval_data, None, workers=workers)
        return list(range(len(store))), eval_store, list(range(len(eval_store)))[:eval_clips]
    train_ids, eval_ids = D.split_clips(len(store), holdout, seed)
    if len(store) >= 2 and not eval_ids:
        train_ids, eval_ids = D.split_clips(len(store), 1, seed)
    return train_ids, store, eval_ids[:eval_clips]


def fixed_images(store: D.ClipStore, clip_ids: list[int], n: int, seed: int) -> np.ndarray:
    """A fixed sample of full images spread evenly over kinds (for the latent scale)."""
    sampler = D.VAEImageSampler(store, clip_ids)
    rng = np.random.default_rng(seed + 1_000_003)
    per = max(1, n // len(sampler.kinds))
    out = []
    for k in sampler.kinds:
        rows = sampler.by_kind[k]
        pick = rng.choice(rows, size=min(per, len(rows)), replace=False)
        out.append(np.asarray(store.arrays[k][np.sort(pick)], np.float32))
    return np.concatenate(out)


def measure_latent_scale(vae, images: np.ndarray) -> float:
    """SD-style latent scale: 1 / std of posterior means (all elements pooled)."""
    was = vae.training
    vae.eval()
    z = _vae_encode_fn(vae)(images)
    vae.train(was)
    std = float(np.std(z.astype(np.float64)))
    if not math.isfinite(std) or std <= 0:
        raise DiffrenError(f"latent std {std} is not usable for a latent scale")
    return 1.0 / std


@torch.no_grad()
def evaluate_vae(vae, store: D.ClipStore, clip_ids: list[int], frames_per_clip: int = 2, batch: int = 16) -> dict:
    """Reconstruction PSNR per kind on full frames of ``clip_ids``: images in [−1, 1] mapped
    to [0, 1] (for rgb that is exactly the tone-mapped image), mean over images, in dB."""
    was = vae.training
    vae.eval()
    res = {}
    for k in D.KINDS:
        vals = []
        for i in clip_ids:
            if not store.has(i, k):
                continue
            n = store.clips[i].frames
            fs = np.unique(np.linspace(0, n - 1, max(1, min(frames_per_clip, n))).round().astype(int))
            imgs = np.asarray(store.rows(k, i)[fs], np.float32)
            for s in range(0, len(imgs), batch):
                x = torch.from_numpy(imgs[s : s + batch])
                mean, _ = vae.encode(x)
                rec = vae.decode(mean).clamp(-1, 1).numpy()
                vals.append(psnr01((imgs[s : s + batch] + 1) * 0.5, (rec + 1) * 0.5))
        if vals:
            v = np.concatenate(vals)
            res[k] = {"psnr": float(np.mean(v)), "images": int(len(v))}
    vae.train(was)
    return res


def train_vae(a: VAETrainArgs) -> dict:
    """Train (or resume) the VAE; returns a summary (steps, s/step, latent scale, PSNR)."""
    from .checkpoint import load_checkpoint, read_checkpoint_meta, save_checkpoint
    from .vae import VAE, VAEConfig

    set_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    store = D.resolve_image_cache(a.data, a.cache, workers=a.workers)
    train_ids, eval_store, eval_ids = eval_split(store, a.eval_data, a.holdout, a.seed, a.eval_clips, a.workers)
    sampler = D.VAEImageSampler(store, train_ids)
    scale_imgs = fixed_images(store, train_ids, a.scale_images, a.seed)

    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    step = 0
    resume = (out / f"{VAE_NAME}.json").is_file()
    state = load_state(out, VAE_NAME) if resume else None
    if resume:
        vae, cfg, extra = load_checkpoint(out, VAE_NAME)
        step = int(extra.get("step", 0))
        if state is None:  # weights only (e.g. a copied checkpoint): never overwrite them with a new model
            log_msg = f"resuming {out / VAE_NAME} at step {step} from its weights (no {VAE_NAME}.state.pt: fresh Adam)"
        else:
            if step != int(state["step"]):
                raise DiffrenError(f"{out}: {VAE_NAME}.json is at step {step}, {VAE_NAME}.state.pt at {state['step']}")
            vae.load_state_dict(state["model"])
            log_msg = f"resuming {out / VAE_NAME} at step {step}"
    elif a.decoder_from:
        vae, cfg, init_extra = load_checkpoint(a.decoder_from, VAE_NAME)
        log_msg = (f"decoder fine-tune of {Path(a.decoder_from) / VAE_NAME} (step {init_extra.get('step')}); "
                   "encoder frozen, so its latents stay valid")
    else:
        cfg = small_vae_config() if a.small else VAEConfig()
        vae = VAE(cfg)
        log_msg = f"new VAE ({sum(p.numel() for p in vae.parameters()) / 1e6:.2f} M parameters)"
    D.log(log_msg)
    # A decoder-only run keeps the encoder (and so every latent and every denoiser trained on
    # them) of the VAE it started from: latent_id names that VAE, latent_scale is its scale.
    frozen = None
    if resume and a.decoder_from and "latent_id" not in extra:
        raise DiffrenError(f"{out / VAE_NAME}: already holds a full VAE run; use a new --out for --decoder-from")
    if resume and "latent_id" in extra:
        frozen = {k: extra[k] for k in ("latent_id", "latent_scale", "decoder_from")}
    elif a.decoder_from:
        frozen = {"latent_id": D.vae_identity(a.decoder_from, VAE_NAME),
                  "latent_scale": float(read_checkpoint_meta(a.decoder_from, VAE_NAME)["extra"]["latent_scale"]),
                  "decoder_from": str(Path(a.decoder_from).resolve())}
    if frozen is not None:
        vae.encoder.requires_grad_(False)
    vae.train()
    if frozen is not None:
        vae.encoder.eval()  # no dropout/norm-statistics drift in the frozen half
    opt = torch.optim.Adam([p for p in vae.parameters() if p.requires_grad], lr=a.lr)
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        set_rng_state(rng, state["rng"])
        torch.set_rng_state(state["torch_rng"])
        gen.set_state(state["gen_rng"])
    elif step > 0:  # resumed from weights only: fresh but distinct streams
        rng = np.random.default_rng([a.seed, step])
        gen = torch.Generator().manual_seed(a.seed * 1_000_003 + step)
    logf = CSVLog(out / f"{VAE_NAME}.log.csv", ["step", "loss", "rec", "kl", "l1_per_px", "sec_per_step", "time"], step)
    info = run_info(a.command, a.data, a.steps, a.seed, trainer="vae", args=_jsonable(asdict(a)))
    crop = a.crop or None

    def checkpoint(final: bool = False):
        extra = {
            **info,
            "step": step,
            "latent_scale": frozen["latent_scale"] if frozen else measure_latent_scale(vae, scale_imgs),
            "latent_scale_images": int(len(scale_imgs)),
            **(frozen or {}),
            "kinds": list(D.KINDS),
            "image_cache": str(store.path),
            "train_clips": len(train_ids),
        }
        if final and eval_ids:
            ev = evaluate_vae(vae, eval_store, eval_ids, a.eval_frames)
            extra["eval_psnr"] = {k: v["psnr"] for k, v in ev.items()}
            extra["eval_clips"] = [eval_store.clips[i].name for i in eval_ids]
            (out / f"{VAE_NAME}.eval.json").write_text(json.dumps(
                {"step": step, "eval_data": str(eval_store.path), "clips": extra["eval_clips"], "psnr": ev}, indent=1))
        # state first: a crash between the two leaves a mismatch that resume reports
        save_state(out, VAE_NAME, {"step": step, "model": vae.state_dict(), "optimizer": opt.state_dict(),
                                   "rng": rng_state(rng), "torch_rng": torch.get_rng_state(), "gen_rng": gen.get_state()})
        save_checkpoint(out, VAE_NAME, vae, cfg, extra)
        return extra

    t_start = time.perf_counter()
    t_last, n_last = time.perf_counter(), 0
    times = []
    bar = progress(a.steps, step, "vae") if a.progress else None
    extra = None
    while step < a.steps:
        t0 = time.perf_counter()
        x_np, _ = sampler.sample(a.batch, rng, crop)
        x = torch.from_numpy(x_np)
        recon, mean, logvar = vae(x, generator=gen)
        err = (recon - x).abs() if a.loss == "l1" else (recon - x) ** 2
        rec = err.sum(dim=(1, 2, 3)).mean()
        kl = vae.kl(mean, logvar).mean()
        loss = rec + a.kl_weight * kl
        optimizer_step(opt, loss, "VAE", step)
        step += 1
        dt = time.perf_counter() - t0
        times.append(dt)
        n_last += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4g}", l1=f"{(recon - x).abs().mean().item():.4f}",
                            sps=f"{1 / max(dt, 1e-9):.2f}")
        if step % a.log_every == 0 or step == a.steps:
            now = time.perf_counter()
            logf.write({"step": step, "loss": loss.item(), "rec": rec.item(), "kl": kl.item(),
                        "l1_per_px": (recon - x).abs().mean().item(), "sec_per_step": (now - t_last) / n_last,
                        "time": time.time()})
            t_last, n_last = now, 0
        if step % a.ckpt_every == 0 and step < a.steps:
            checkpoint()
    if bar is not None:
        bar.close()
    if extra is None:
        extra = checkpoint(final=True)
    summary = {
        "step": step,
        "sec_per_step": float(np.median(times)) if times else None,
        "seconds": time.perf_counter() - t_start,
        "latent_scale": extra["latent_scale"],
        "eval_psnr": extra.get("eval_psnr"),
    }
    D.log(f"vae: step {step}, latent_scale {extra['latent_scale']:.4f}"
          + (f", {summary['sec_per_step']:.3f} s/step" if times else ""))
    if extra.get("eval_psnr"):
        D.log("held-out PSNR (dB): " + ", ".join(f"{k} {v:.2f}" for k, v in extra["eval_psnr"].items()))
    return summary


def _jsonable(d):
    return json.loads(json.dumps(d, default=str))


# --------------------------------------------------------------------------- latent cache


def load_vae(ckpt_dir: str | os.PathLike, name: str = VAE_NAME):
    """(vae in eval mode, latent_scale, vae_id) from a VAE checkpoint directory."""
    from .checkpoint import load_checkpoint

    ckpt_dir = Path(ckpt_dir)
    if not (ckpt_dir / f"{name}.json").is_file():
        raise DiffrenError(f"{ckpt_dir / name}.json: VAE checkpoint not found (train it with `diffren train vae`)")
    vae, cfg, extra = load_checkpoint(ckpt_dir, name)
    if "latent_scale" not in extra:
        raise DiffrenError(f"{ckpt_dir / name}.json: no latent_scale in the checkpoint's extra")
    vae.eval()
    return vae, float(extra["latent_scale"]), D.vae_identity(ckpt_dir, name)


def build_latents(image_cache: D.ClipStore, vae_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                  threads: int | None = 1, progress: bool = True) -> D.ClipStore:
    """Encode an image cache with a trained VAE into a latent cache (incremental)."""
    set_threads(threads)
    vae, scale, vid = load_vae(vae_dir)
    out = Path(out) if out is not None else D.default_latent_dir(image_cache, vid)
    return D.build_latent_cache(image_cache, _vae_encode_fn(vae), scale, out, vid, progress=progress)
