"""Train the latent video denoisers on a latent cache (train/data.py): never runs the VAE.

Modes (checkpoint names in OUT):

* ``inverse`` → ``inverse``: x0 = scaled latent of one G-buffer, cond = scaled RGB-video
  latent, domain = the buffer's index in GBUFFERS, drawn uniformly per clip among the
  buffers the clip has; EDM loss (log-normal σ).
* ``forward`` → ``forward`` + ``env_encoder``: x0 = scaled RGB latent, cond = per G-buffer
  (GBUFFERS order) 4 latent channels + 1 mask channel, each buffer dropped (zeros, mask 0)
  with probability ``cond_dropout`` (and always when the clip lacks it); env features =
  EnvEncoder(ldr ‖ log ‖ dir latents), trained jointly with the UNet; EDM loss.
* ``inverse-det`` → ``inverse_det``: starts from the ``inverse`` checkpoint; the one-step
  deterministic variant: at σ = SIGMA_DET the denoiser output D(x_σ; σ) is regressed to
  x0 with an L2 loss. x_σ = 0 by default, as runtime/pipeline.py runs it (Garcia et al.
  2024, arXiv 2409.11355: the single step sees no noise); ``det_input="noise"`` trains
  on x_σ = σ·ε instead (what one Euler step from σ_max = SIGMA_DET would see).

Adam with a short linear warm-up and gradient-norm clipping; an EMA of the weights is
what the checkpoint holds (``name.safetensors`` / ``name.json`` via train/checkpoint.py);
the raw weights, optimizer and RNG state go to ``name.state.pt`` so a run resumes.
Batches are ``batch`` clips × ``frames`` consecutive frames (a random window of longer clips).
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from runtime.edm import P_MEAN, P_STD, SIGMA_DATA, SIGMA_DET
from runtime.errors import DiffrenError
from runtime.formats import GBUFFERS

from . import data as D
from .train_vae import (CSVLog, build_latents, load_state, optimizer_step, progress, rng_state, run_info, save_state,
                        set_rng_state, set_threads)

MODES = ("inverse", "forward", "inverse-det")
CKPT_NAME = {"inverse": "inverse", "forward": "forward", "inverse-det": "inverse_det"}
ENV_NAME = "env_encoder"


@dataclass
class DenoiserTrainArgs:
    mode: str  # one of MODES
    data: str  # latent cache, image cache, or clip directory
    out: str  # checkpoint directory
    steps: int = 20000
    seed: int = 0
    batch: int = 2  # clips per batch
    frames: int = 8  # frames per clip window
    threads: int | None = 1
    small: bool = False
    lr: float = 1e-4
    warmup: int = 100  # linear lr warm-up steps
    grad_clip: float = 1.0  # max gradient norm (0 = off)
    ema: float = 0.999  # EMA decay (with the usual (1+t)/(10+t) warm-up)
    cond_dropout: float = 0.05  # forward: per-buffer condition dropout
    ckpt_every: int = 500
    log_every: int = 10
    vae: str | None = None  # dir with the VAE checkpoint (default: out)
    init: str | None = None  # inverse-det: dir with the inverse checkpoint (default: out)
    cache: str | None = None  # image cache (when data is a clip dir)
    latents: str | None = None  # latent cache dir (default <image cache>.latents/<vae id>)
    workers: int = 1
    det_input: str = "zeros"  # inverse-det: x_σ fed at σ_det, "zeros" (runtime/pipeline.py) or "noise" (σ_det·ε)
    command: list[str] | None = None
    progress: bool = True


# --------------------------------------------------------------------------- configs


def small_unet_config(mode: str, env_channels=None):
    from .unet import UNetConfig

    kw = dict(channels=(16, 32), attention_levels=(False, True), temporal_levels=(True, True), head_channels=8,
              emb_channels=32, fourier_channels=16)
    if mode == "forward":
        return UNetConfig.forward(env_channels=env_channels, **kw)
    return UNetConfig.inverse(**kw)


def small_env_config(n_levels: int):
    from .env_encoder import EnvEncoderConfig

    return EnvEncoderConfig(channels=tuple([8, 16, 16][:n_levels]))


# --------------------------------------------------------------------------- EMA


class EMA:
    """Exponential moving average of a module's parameters and buffers."""

    def __init__(self, model: torch.nn.Module, decay: float, ema_model: torch.nn.Module | None = None):
        self.decay = float(decay)
        self.model = ema_model if ema_model is not None else copy.deepcopy(model)
        self.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1.0 + step) / (10.0 + step))
        for pe, p in zip(self.model.parameters(), model.parameters()):
            pe.lerp_(p.detach(), 1.0 - d)
        for be, b in zip(self.model.buffers(), model.buffers()):
            be.copy_(b)


# --------------------------------------------------------------------------- data


def resolve_latents(a: DenoiserTrainArgs) -> D.ClipStore:
    """``a.data`` as a latent cache (used as is), or image cache / clip dir (encoded with the VAE)."""
    p = Path(a.data)
    if (p / "index.json").is_file():
        fmt = json.loads((p / "index.json").read_text()).get("format")
        if fmt == D.LATENT_CACHE_FORMAT:
            return D.open_latent_cache(p)
    image_cache = D.resolve_image_cache(p, a.cache, workers=a.workers)
    return D.open_latent_cache(build_latents(image_cache, a.vae or a.out, a.latents, a.threads, a.progress).path)


class Batches:
    """Torch batches for one mode from a latent cache."""

    def __init__(self, store: D.ClipStore, mode: str, frames: int, cond_dropout: float):
        self.mode = mode
        self.cond_dropout = cond_dropout
        if mode == "forward":
            self.kinds = ("rgb",) + GBUFFERS + D.ENV_KINDS
            require = ("rgb",) + D.ENV_KINDS
        else:
            self.kinds = ("rgb",) + GBUFFERS
            require = ("rgb",)
        self.batcher = D.ClipBatcher(store, frames, require)
        if mode != "forward":
            self.batcher.ids = [i for i in self.batcher.ids if any(store.has(i, g) for g in GBUFFERS)]
            if not self.batcher.ids:
                raise DiffrenError(f"{store.path}: no clip with RGB and at least one G-buffer")

    def sample(self, batch: int, rng: np.random.Generator) -> dict:
        lat, present = self.batcher.sample(batch, rng, self.kinds)
        if self.mode == "forward":
            keep = present[:, 1 : 1 + len(GBUFFERS)] & (rng.random((batch, len(GBUFFERS))) >= self.cond_dropout)
            return {
                "x0": torch.from_numpy(lat["rgb"]),
                "cond": torch.from_numpy(D.forward_cond(lat, keep)),
                "env": torch.from_numpy(D.env_input(lat)),
                "keep": keep,
            }
        # inverse: one G-buffer per clip, uniformly among those the clip has
        doms = np.empty(batch, np.int64)
        for b in range(batch):
            have = np.flatnonzero(present[b, 1 : 1 + len(GBUFFERS)])
            doms[b] = have[int(rng.integers(len(have)))]
        x0 = np.stack([lat[GBUFFERS[d]][b] for b, d in enumerate(doms)])
        return {"x0": torch.from_numpy(x0), "cond": torch.from_numpy(lat["rgb"]), "domain": torch.from_numpy(doms)}


# --------------------------------------------------------------------------- training


def _lr_at(step: int, a: DenoiserTrainArgs) -> float:
    return a.lr * min(1.0, (step + 1) / max(1, a.warmup))


def train_denoiser(a: DenoiserTrainArgs) -> dict:
    """Train (or resume) one of the denoisers; returns a summary (steps, s/step, last loss)."""
    from .checkpoint import load_checkpoint, save_checkpoint
    from .edm import EDMDenoiser, edm_loss
    from .env_encoder import EnvEncoder, EnvEncoderConfig
    from .unet import SpatioTemporalUNet, UNetConfig

    if a.mode not in MODES:
        raise DiffrenError(f"unknown mode '{a.mode}'; choose one of {', '.join(MODES)}")
    set_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    name = CKPT_NAME[a.mode]
    store = resolve_latents(a)
    batches = Batches(store, a.mode, a.frames, a.cond_dropout)
    latent_scale = float(store.index["latent_scale"])
    vae_id = store.index["vae_id"]

    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    step = 0
    resume = (out / f"{name}.json").is_file()
    state = load_state(out, name) if resume else None
    env_raw = env_ema_model = None
    if resume:
        ema_unet, ucfg, extra = load_checkpoint(out, name)
        step = int(extra["step"])
        if extra.get("vae_id") not in (None, vae_id):
            raise DiffrenError(f"{out / name}: was trained on latents of VAE {extra.get('vae_id')}, the data's "
                               f"latents are of VAE {vae_id}; resume with the same VAE or use a new --out")
        if state is not None and step != int(state["step"]):
            raise DiffrenError(f"{out}: {name}.json is at step {step}, {name}.state.pt at {state['step']}")
        unet = copy.deepcopy(ema_unet)
        if state is not None:
            unet.load_state_dict(state["model"])
        if a.mode == "forward":
            env_ema_model, ecfg, _ = load_checkpoint(out, ENV_NAME)
            env_raw = copy.deepcopy(env_ema_model)
            if state is not None:
                env_raw.load_state_dict(state["env_model"])
        D.log(f"resuming {out / name} at step {step}" + ("" if state is not None else
              f" from its EMA weights (no {name}.state.pt: fresh Adam)"))
    elif a.mode == "inverse-det":
        init = Path(a.init or a.out)
        if not (init / "inverse.json").is_file():
            raise DiffrenError(f"{init / 'inverse'}.json: the inverse checkpoint to start from is missing "
                               f"(train it with `diffren train inverse`, or pass --init DIR)")
        ema_unet, ucfg, init_extra = load_checkpoint(init, "inverse")
        if init_extra.get("vae_id") not in (None, vae_id):
            raise DiffrenError(f"{init / 'inverse'}: trained on latents of VAE {init_extra.get('vae_id')}, "
                               f"the data's latents are of VAE {vae_id}")
        unet = copy.deepcopy(ema_unet)
        D.log(f"inverse-det: starting from {init / 'inverse'} (step {init_extra.get('step')})")
    else:
        if a.mode == "forward":
            ecfg = EnvEncoderConfig()
            if a.small:
                ecfg = small_env_config(len(small_unet_config("inverse").channels))
            env_raw = EnvEncoder(ecfg)
            env_ch = tuple(ecfg.channels)
            ucfg = small_unet_config("forward", env_ch) if a.small else UNetConfig.forward(env_channels=env_ch)
        else:
            ucfg = small_unet_config("inverse") if a.small else UNetConfig.inverse()
        unet = SpatioTemporalUNet(ucfg)
    ema = EMA(unet, a.ema, ema_model=ema_unet if (resume or a.mode == "inverse-det") else None)
    env_ema = EMA(env_raw, a.ema, ema_model=env_ema_model) if env_raw is not None else None
    unet.train()
    if env_raw is not None:
        env_raw.train()
    params = list(unet.parameters()) + (list(env_raw.parameters()) if env_raw is not None else [])
    opt = torch.optim.Adam(params, lr=a.lr)
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        set_rng_state(rng, state["rng"])
        torch.set_rng_state(state["torch_rng"])
        gen.set_state(state["gen_rng"])
    elif step > 0:  # resumed from weights only: fresh but distinct streams
        rng = np.random.default_rng([a.seed, step])
        gen = torch.Generator().manual_seed(a.seed * 1_000_003 + step)
    n_params = sum(p.numel() for p in params)
    D.log(f"{a.mode}: {n_params / 1e6:.2f} M trainable parameters, {len(batches.batcher.ids)} clips, "
          f"batch {a.batch}×{a.frames} frames")
    denoiser = EDMDenoiser(unet)
    logf = CSVLog(out / f"{name}.log.csv", ["step", "loss", "lr", "sec_per_step", "time"], step)
    info = run_info(a.command, a.data, a.steps, a.seed, trainer=a.mode, args=json.loads(json.dumps(asdict(a), default=str)),
                    vae_id=vae_id, latent_scale=latent_scale, latent_cache=str(store.path), gbuffers=list(GBUFFERS),
                    frames=a.frames, sigma_data=SIGMA_DATA, p_mean=P_MEAN, p_std=P_STD)
    if a.mode == "inverse-det":
        info["sigma_det"] = SIGMA_DET
        info["det_input"] = a.det_input
        info["init"] = str(Path(a.init or a.out).resolve() / "inverse")

    def checkpoint():
        extra = {**info, "step": step}
        st = {"step": step, "model": unet.state_dict(), "optimizer": opt.state_dict(), "rng": rng_state(rng),
              "torch_rng": torch.get_rng_state(), "gen_rng": gen.get_state()}
        if env_raw is not None:
            st["env_model"] = env_raw.state_dict()
        save_state(out, name, st)
        if env_ema is not None:
            save_checkpoint(out, ENV_NAME, env_ema.model, env_raw.config, {**extra, "for": name})
        save_checkpoint(out, name, ema.model, ucfg, extra)

    def loss_of(b: dict) -> torch.Tensor:
        if a.mode == "forward":
            feats = env_raw(b["env"])
            return edm_loss(denoiser, b["x0"], b["cond"], env_feats=feats, generator=gen)
        if a.mode == "inverse":
            return edm_loss(denoiser, b["x0"], b["cond"], domain=b["domain"], generator=gen)
        x0 = b["x0"]
        if a.det_input == "zeros":
            x_in = torch.zeros_like(x0)
        else:
            x_in = SIGMA_DET * torch.randn(x0.shape, generator=gen)
        pred = denoiser(x_in, SIGMA_DET, b["cond"], domain=b["domain"])
        return torch.mean((pred - x0) ** 2)

    t_start = time.perf_counter()
    t_last, n_last, times, last = time.perf_counter(), 0, [], float("nan")
    bar = progress(a.steps, step, a.mode) if a.progress else None
    while step < a.steps:
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, a)
        b = batches.sample(a.batch, rng)
        loss = loss_of(b)
        optimizer_step(opt, loss, a.mode, step, params, a.grad_clip)
        step += 1
        ema.update(unet, step)
        if env_ema is not None:
            env_ema.update(env_raw, step)
        last = loss.item()
        dt = time.perf_counter() - t0
        times.append(dt)
        n_last += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{last:.4g}", sps=f"{1 / max(dt, 1e-9):.2f}")
        if step % a.log_every == 0 or step == a.steps:
            now = time.perf_counter()
            logf.write({"step": step, "loss": last, "lr": opt.param_groups[0]["lr"],
                        "sec_per_step": (now - t_last) / n_last, "time": time.time()})
            t_last, n_last = now, 0
        if step % a.ckpt_every == 0 or step == a.steps:
            checkpoint()
    if bar is not None:
        bar.close()
    if not times:
        D.log(f"{out / name}: already at step {step} ≥ --steps {a.steps}; nothing to do")
    summary = {"step": step, "loss": last, "sec_per_step": float(np.median(times)) if times else None,
               "seconds": time.perf_counter() - t_start}
    D.log(f"{a.mode}: step {step}, last loss {last:.4g}"
          + (f", {summary['sec_per_step']:.3f} s/step" if times else ""))
    return summary
