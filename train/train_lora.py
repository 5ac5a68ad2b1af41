"""Fine-tune the forward renderer on synthetic + pseudo-labelled real clips with a real-domain LoRA.

The paper (§4.4): the forward renderer is trained on synthetic data and auto-labelled
real data; a LoRA Δθ "only active when training on real data" absorbs what is specific
to the (imperfectly labelled) real domain. The combined objective is

    L(θ, Δθ) = E_synth ‖D_θ(x_σ; c) − x‖²_λ + w · E_real ‖D_{θ+Δθ}(x_σ; c) − x‖²_λ

(each term the EDM loss of train/edm.py, log-normal σ, λ(σ) weighting). Every step here
draws one synthetic batch (LoRA off) and one real batch (LoRA on) and takes one Adam
step on their sum, so each step is an unbiased step on L.

Base weights: **trained** by default (θ = forward UNet + env encoder, from the
``forward`` / ``env_encoder`` checkpoints of ``--init``), as in the paper's objective:
the synthetic term keeps θ a clean-data renderer (that term, not freezing, is what
prevents forgetting), and only Δθ is real-only, so export can dial the real domain in
with ``--lora-scale`` (0 = θ alone). The co-trained θ is stored *inside* the
``forward_lora`` checkpoint, never over ``forward``, so the synthetic-only model stays
on disk. ``freeze_base=True`` trains Δθ alone (cheaper: no synthetic backward pass; the
synthetic loss is then only evaluated at log steps, as a monitor).

Checkpoint ``OUT/forward_lora.{safetensors,json}`` (train/lora.py): EMA of the LoRA
A/B (+ of θ when trained) and the config (rank, alpha, targets) and provenance;
``OUT/forward_lora.state.pt`` holds the raw weights, Adam and RNG state for resuming.
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.diffusion.edm import P_MEAN, P_STD, SIGMA_DATA
from diffren.runtime.errors import DiffrenError

from . import data as D
from .lora import LORA_NAME, LoRAAdapters, LoRAConfig, attach, load_forward_lora, save_forward_lora
from .train_denoiser import EMA, ENV_NAME, Batches, DenoiserTrainArgs, resolve_latents
from .train_vae import (CSVLog, load_state, optimizer_step, progress, rng_state, run_info, save_state, set_rng_state,
                        set_threads)


@dataclass
class LoRATrainArgs:
    data: str  # synthetic clips / caches (as `diffren train forward --data`)
    real: str  # pseudo-labelled real clips / caches (`diffren train pseudo-label --out`)
    out: str  # checkpoint directory receiving forward_lora
    init: str | None = None  # dir with forward + env_encoder (+ vae) to start from (default: out)
    steps: int = 2000
    seed: int = 0
    batch: int = 2  # clips per batch, for each domain
    frames: int = 8
    threads: int | None = 1
    lr: float = 5e-5  # base θ (a fine-tune of a trained model)
    lora_lr: float = 1e-4  # Δθ
    warmup: int = 50
    grad_clip: float = 1.0
    ema: float = 0.999
    cond_dropout: float = 0.05
    rank: int = 4
    alpha: float | None = None  # default: rank (α/r = 1)
    targets: tuple[str, ...] = ("attn", "res")
    freeze_base: bool = False
    real_weight: float = 1.0  # w in the combined loss
    ckpt_every: int = 500
    log_every: int = 10
    vae: str | None = None  # dir with the VAE (default: init)
    cache: str | None = None
    latents: str | None = None
    real_cache: str | None = None
    real_latents: str | None = None
    workers: int = 1
    command: list[str] | None = None
    progress: bool = True


def _store(data, init, vae, cache, latents, a: LoRATrainArgs) -> D.ClipStore:
    da = DenoiserTrainArgs(mode="forward", data=data, out=init, vae=vae or init, cache=cache, latents=latents,
                           threads=a.threads, workers=a.workers, progress=a.progress)
    return resolve_latents(da)


def _lr_at(step: int, base: float, warmup: int) -> float:
    return base * min(1.0, (step + 1) / max(1, warmup))


def train_forward_lora(a: LoRATrainArgs) -> dict:
    """Train (or resume) the forward model's real-domain LoRA; returns a summary."""
    from .checkpoint import load_checkpoint
    from .edm import EDMDenoiser, edm_loss

    set_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    init = Path(a.init or a.out)
    for n in ("forward", ENV_NAME):
        if not (init / f"{n}.json").is_file():
            raise DiffrenError(f"{init / n}.json: the forward model to fine-tune is missing "
                               f"(train it with `diffren train forward`, or pass --init DIR)")
    synth = _store(a.data, str(init), a.vae, a.cache, a.latents, a)
    real = _store(a.real, str(init), a.vae, a.real_cache, a.real_latents, a)
    vae_id = synth.index["vae_id"]
    if real.index["vae_id"] != vae_id:
        raise DiffrenError(f"synthetic latents are of VAE {vae_id}, real latents of VAE {real.index['vae_id']}")
    synth_b = Batches(synth, "forward", a.frames, a.cond_dropout)
    real_b = Batches(real, "forward", a.frames, a.cond_dropout)

    unet, ucfg, fextra = load_checkpoint(init, "forward")
    env, ecfg, _ = load_checkpoint(init, ENV_NAME)
    if fextra.get("vae_id") not in (None, vae_id):
        raise DiffrenError(f"{init / 'forward'}: trained on latents of VAE {fextra.get('vae_id')}, the data's "
                           f"latents are of VAE {vae_id}")
    lcfg = LoRAConfig(rank=a.rank, alpha=float(a.alpha if a.alpha is not None else a.rank), targets=tuple(a.targets))
    torch.manual_seed(a.seed)  # before the adapters: A's random init is part of the seeded run
    adapters = LoRAAdapters(unet, lcfg)

    rng = np.random.default_rng(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    step = 0
    resume = (out / f"{LORA_NAME}.json").is_file()
    state = load_state(out, LORA_NAME) if resume else None
    ema_ad = copy.deepcopy(adapters)
    ema_unet = ema_env = None
    if resume:
        lo = load_forward_lora(out)
        if lo["config"] != lcfg:
            raise DiffrenError(f"{out / LORA_NAME}.json has LoRA {lo['config'].to_dict()}, this run asks for "
                               f"{lcfg.to_dict()}; use the same --rank/--alpha/--targets or a new --out")
        if bool(lo["base"] is not None) == bool(a.freeze_base):
            raise DiffrenError(f"{out / LORA_NAME}: was trained with base {'trained' if lo['base'] is not None else 'frozen'}"
                               f"; resume with the same --freeze-base setting")
        step = int(lo["extra"]["step"])
        if state is not None and step != int(state["step"]):
            raise DiffrenError(f"{out}: {LORA_NAME}.json is at step {step}, {LORA_NAME}.state.pt at {state['step']}")
        ema_ad.load_lora_state(lo["tensors"])
        if lo["base"] is not None:
            ema_unet, ema_env = copy.deepcopy(unet), copy.deepcopy(env)
            ema_unet.load_state_dict(lo["base"])
            ema_env.load_state_dict(lo["env"])
            unet.load_state_dict(lo["base"])
            env.load_state_dict(lo["env"])
        adapters.load_lora_state(lo["tensors"])
        if state is not None:
            adapters.load_lora_state(state["lora"])
            if not a.freeze_base:
                unet.load_state_dict(state["model"])
                env.load_state_dict(state["env_model"])
        D.log(f"resuming {out / LORA_NAME} at step {step}" + ("" if state is not None else " from its EMA weights"))
    # EMAs are made before the hooks go on (a deep copy would carry them)
    ema_l = EMA(adapters, a.ema, ema_model=ema_ad)
    base_emas = []
    if not a.freeze_base:
        base_emas = [(EMA(unet, a.ema, ema_model=ema_unet), unet), (EMA(env, a.ema, ema_model=ema_env), env)]
    hooks = attach(unet, adapters)
    base_params = [] if a.freeze_base else list(unet.parameters()) + list(env.parameters())
    for p in list(unet.parameters()) + list(env.parameters()):
        p.requires_grad_(not a.freeze_base)
    groups = [{"params": list(adapters.parameters()), "lr": a.lora_lr, "base_lr": a.lora_lr}]
    if base_params:
        groups.append({"params": base_params, "lr": a.lr, "base_lr": a.lr})
    opt = torch.optim.Adam(groups)
    params = [p for g in groups for p in g["params"]]
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        set_rng_state(rng, state["rng"])
        torch.set_rng_state(state["torch_rng"])
        gen.set_state(state["gen_rng"])
    elif step > 0:
        rng = np.random.default_rng([a.seed, step])
        gen = torch.Generator().manual_seed(a.seed * 1_000_003 + step)
    unet.train()
    env.train()
    denoiser = EDMDenoiser(unet)
    n_lora = sum(p.numel() for p in adapters.parameters())
    D.log(f"forward-lora: {len(adapters.paths)} LoRA layers, {n_lora / 1e3:.1f} k LoRA parameters (rank {lcfg.rank}, "
          f"α {lcfg.alpha}); base {'frozen' if a.freeze_base else f'trained ({sum(p.numel() for p in base_params) / 1e6:.2f} M)'}; "
          f"{len(synth_b.batcher.ids)} synthetic + {len(real_b.batcher.ids)} real clips, batch {a.batch}×{a.frames} each")
    logf = CSVLog(out / f"{LORA_NAME}.log.csv", ["step", "loss", "loss_synth", "loss_real", "lr", "sec_per_step",
                                                  "time"], step)
    info = run_info(a.command, a.data, a.steps, a.seed, trainer="forward-lora",
                    args=json.loads(json.dumps(asdict(a), default=str)), real=str(Path(a.real).resolve()),
                    init=str((init / "forward").resolve()), init_step=fextra.get("step"), vae_id=vae_id,
                    latent_cache=str(synth.path), real_latent_cache=str(real.path), frames=a.frames,
                    sigma_data=SIGMA_DATA, p_mean=P_MEAN, p_std=P_STD, freeze_base=bool(a.freeze_base),
                    real_weight=float(a.real_weight))

    def checkpoint():
        extra = {**info, "step": step}
        st = {"step": step, "lora": adapters.lora_state(), "optimizer": opt.state_dict(), "rng": rng_state(rng),
              "torch_rng": torch.get_rng_state(), "gen_rng": gen.get_state()}
        if not a.freeze_base:
            st["model"], st["env_model"] = unet.state_dict(), env.state_dict()
        save_state(out, LORA_NAME, st)
        save_forward_lora(out, ema_l.model, extra,
                          base_net=base_emas[0][0].model if base_emas else None,
                          env_encoder=base_emas[1][0].model if base_emas else None)

    def domain_loss(b: dict, lora_on: bool) -> torch.Tensor:
        with hooks.enabled(lora_on):
            return edm_loss(denoiser, b["x0"], b["cond"], env_feats=env(b["env"]), generator=gen)

    t_start = time.perf_counter()
    t_last, n_last, times = time.perf_counter(), 0, []
    last = {"loss": float("nan"), "loss_synth": float("nan"), "loss_real": float("nan")}
    bar = progress(a.steps, step, "forward-lora") if a.progress else None
    while step < a.steps:
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, g["base_lr"], a.warmup)
        bs, br = synth_b.sample(a.batch, rng), real_b.sample(a.batch, rng)
        log_now = (step + 1) % a.log_every == 0 or step + 1 == a.steps
        l_real = domain_loss(br, True)
        if a.freeze_base:  # no trainable parameter sees the synthetic term: a monitor only
            l_synth = None
            if log_now:
                with torch.no_grad():
                    l_synth = domain_loss(bs, False)
            loss = a.real_weight * l_real
        else:
            l_synth = domain_loss(bs, False)
            loss = l_synth + a.real_weight * l_real
        optimizer_step(opt, loss, "forward-lora", step, params, a.grad_clip, hint="lower --lr / --lora-lr")
        step += 1
        ema_l.update(adapters, step)
        for e, m in base_emas:
            e.update(m, step)
        last = {"loss": loss.item(), "loss_real": l_real.item(),
                "loss_synth": l_synth.item() if l_synth is not None else float("nan")}
        dt = time.perf_counter() - t0
        times.append(dt)
        n_last += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(real=f"{last['loss_real']:.4g}", synth=f"{last['loss_synth']:.4g}")
        if step % a.log_every == 0 or step == a.steps:
            now = time.perf_counter()
            logf.write({"step": step, **last, "lr": opt.param_groups[0]["lr"],
                        "sec_per_step": (now - t_last) / n_last, "time": time.time()})
            t_last, n_last = now, 0
        if step % a.ckpt_every == 0 or step == a.steps:
            checkpoint()
    if bar is not None:
        bar.close()
    hooks.detach()
    if not times:
        D.log(f"{out / LORA_NAME}: already at step {step} ≥ --steps {a.steps}; nothing to do")
    summary = {"step": step, **last, "sec_per_step": float(np.median(times)) if times else None,
               "seconds": time.perf_counter() - t_start, "lora_parameters": n_lora,
               "base": "frozen" if a.freeze_base else "trained"}
    D.log(f"forward-lora: step {step}, loss {last['loss']:.4g} (synth {last['loss_synth']:.4g}, "
          f"real {last['loss_real']:.4g})" + (f", {summary['sec_per_step']:.3f} s/step" if times else ""))
    return summary
