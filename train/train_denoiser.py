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
With ``frames_mix`` (e.g. ``"1,2,4,8"`` or weighted ``"1:1,8:3"``) each step draws one window
length F from the list and takes round(batch·frames/F) clips, so every step holds about
batch × frames frames; the draw depends only on (seed, step), the same on every rank.

``device`` (cpu | cuda) holds the models, batches and EMA; checkpoints and the state file
are written from CPU copies, so resuming and export do not care where a run trained.
``precision="bf16"`` runs the forward passes under torch.autocast(bfloat16) (weights,
optimizer and EMA stay float32; on the CPU attention uses the math SDPA backend, whose bf16
backward is faster there than the flash kernel's: results/bf16.md).

Under ``torchrun`` (WORLD_SIZE > 1, train/distributed.py) the UNet (and the env encoder) are
wrapped in DistributedDataParallel, every rank draws its own data and noise (streams of
(seed, rank); rank 0 keeps the single-process streams), the logged loss is the ranks' mean,
and only rank 0 writes the log, the checkpoints and the progress bar. The state file keeps
every rank's RNG streams, so a resume with the same number of ranks continues each.
"""
from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.diffusion.edm import P_MEAN, P_STD, SIGMA_DATA, SIGMA_DET
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS

from . import data as D
from . import distributed as DI
from .ema import EMA  # noqa: F401  (train/train_lora.py imports it from here too)
from .train_vae import (CSVLog, build_latents, load_state, optimizer_step, progress, rng_state, run_info, save_state,
                        set_rng_state, set_threads)

MODES = ("inverse", "forward", "inverse-det")
PRECISIONS = ("fp32", "bf16")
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
    frames_mix: str | None = None  # window lengths per step, "1,2,4,8" or "1:1,8:3" (None: always `frames`)
    device: str = "cpu"  # cpu | cuda (cuda:LOCAL_RANK under torchrun)
    precision: str = "fp32"  # fp32 | bf16 (torch.autocast)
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


def parse_frames_mix(spec: str | None, frames: int) -> list[tuple[int, float]]:
    """``"1,2,4,8"`` (equal weights) or ``"1:1,8:3"`` → [(window length, probability)];
    ``None`` → [(frames, 1.0)]."""
    if spec is None or not str(spec).strip():
        return [(int(frames), 1.0)]
    out: dict[int, float] = {}
    for part in str(spec).split(","):
        part = part.strip()
        if not part:
            continue
        f, _, w = part.partition(":")
        try:
            n, wt = int(f), float(w) if w else 1.0
        except ValueError:
            raise DiffrenError(f"--frames-mix {spec!r}: '{part}' is not FRAMES or FRAMES:WEIGHT") from None
        if n < 1 or not (wt >= 0 and np.isfinite(wt)):
            raise DiffrenError(f"--frames-mix {spec!r}: window lengths must be ≥ 1 and weights ≥ 0")
        out[n] = out.get(n, 0.0) + wt
    total = sum(out.values())
    if not out or total <= 0:
        raise DiffrenError(f"--frames-mix {spec!r}: no window length with a positive weight")
    return [(n, w / total) for n, w in sorted(out.items()) if w > 0]


class WindowMix:
    """Per step: a window length F and the clips per batch, about ``batch × frames`` frames in all.

    The draw depends only on (seed, step), so it is the same on every rank and after a resume;
    with a single length it is (frames, batch) on every step and draws nothing.
    """

    def __init__(self, spec: str | None, batch: int, frames: int, seed: int):
        self.mix = parse_frames_mix(spec, frames)
        self.budget = int(batch) * int(frames)
        self.batch, self.frames, self.seed = int(batch), int(frames), int(seed)
        self.lengths = [n for n, _ in self.mix]
        self.p = np.array([w for _, w in self.mix])

    def batch_for(self, n: int) -> int:
        return self.batch if n == self.frames else max(1, int(round(self.budget / n)))

    def at(self, step: int) -> tuple[int, int]:
        if len(self.lengths) == 1:
            n = self.lengths[0]
        else:
            draw = np.random.default_rng([self.seed, 0x77696E, step])  # "win": a stream apart from the data's
            n = self.lengths[int(draw.choice(len(self.lengths), p=self.p))]
        return n, self.batch_for(n)

    def describe(self) -> str:
        if len(self.lengths) == 1:
            return f"batch {self.batch_for(self.lengths[0])}×{self.lengths[0]} frames"
        return "windows " + ", ".join(f"{self.batch_for(n)}×{n} (p {w:.2f})" for n, w in self.mix)


class Batches:
    """Torch batches for one mode from a latent cache (one ClipBatcher per window length)."""

    def __init__(self, store: D.ClipStore, mode: str, frames: int | list[int], cond_dropout: float):
        self.mode = mode
        self.cond_dropout = cond_dropout
        if mode == "forward":
            self.kinds = ("rgb",) + GBUFFERS + D.ENV_KINDS
            require = ("rgb",) + D.ENV_KINDS
        else:
            self.kinds = ("rgb",) + GBUFFERS
            require = ("rgb",)
        lengths = [int(frames)] if isinstance(frames, int) else [int(f) for f in frames]
        self.batchers: dict[int, D.ClipBatcher] = {}
        for n in lengths:
            b = D.ClipBatcher(store, n, require)
            if mode != "forward":
                b.ids = [i for i in b.ids if any(store.has(i, g) for g in GBUFFERS)]
                if not b.ids:
                    raise DiffrenError(f"{store.path}: no clip with RGB and at least one G-buffer"
                                       + (f" and ≥ {n} frames" if len(lengths) > 1 else ""))
            self.batchers[n] = b
        self.batcher = self.batchers[max(lengths)]  # the longest windows: the fewest usable clips

    @property
    def n_clips(self) -> int:
        return len(set().union(*(b.ids for b in self.batchers.values())))

    def sample(self, batch: int, rng: np.random.Generator, frames: int | None = None) -> dict:
        batcher = self.batcher if frames is None else self.batchers[int(frames)]
        lat, present = batcher.sample(batch, rng, self.kinds)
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


def _seed(*parts: int) -> int:
    """A 63-bit torch seed from integers (distinct streams per rank / resume point)."""
    return int(np.random.SeedSequence([int(x) for x in parts]).generate_state(1, np.uint64)[0] >> 1)


def _cpu(obj):
    """``obj`` (a state dict, possibly nested) with every tensor as a CPU copy."""
    if torch.is_tensor(obj):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_cpu(v) for v in obj)
    return obj


#: test hook: when set to a directory, every rank saves its final raw weights and local losses there
RANK_DUMP_ENV = "DIFFREN_RANK_DUMP"


def train_denoiser(a: DenoiserTrainArgs) -> dict:
    """Train (or resume) one of the denoisers; returns a summary (steps, s/step, last loss)."""
    if a.mode not in MODES:
        raise DiffrenError(f"unknown mode '{a.mode}'; choose one of {', '.join(MODES)}")
    if a.precision not in PRECISIONS:
        raise DiffrenError(f"--precision {a.precision}: choose one of {', '.join(PRECISIONS)}")
    parse_frames_mix(a.frames_mix, a.frames)  # refuse a bad spec before any process group exists
    dist = DI.setup(a.device)
    try:
        return _train(a, dist)
    finally:
        DI.cleanup(dist)


def _train(a: DenoiserTrainArgs, dist: DI.Dist) -> dict:
    import contextlib

    from .checkpoint import load_checkpoint, save_checkpoint
    from .edm import EDMDenoiser, edm_loss, sample_training_sigma
    from .env_encoder import EnvEncoder, EnvEncoderConfig
    from .unet import SpatioTemporalUNet, UNetConfig

    set_threads(a.threads)
    main, rank, dev = dist.is_main, dist.rank, dist.device
    log = D.log if main else (lambda msg: None)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    name = CKPT_NAME[a.mode]
    mix = WindowMix(a.frames_mix, a.batch, a.frames, a.seed)
    if main:  # rank 0 builds (or updates) the caches; the others open them once they are there
        store = resolve_latents(a)
    DI.barrier(dist)
    if not main:
        store = resolve_latents(a)
    batches = Batches(store, a.mode, mix.lengths if a.frames_mix else a.frames, a.cond_dropout)
    latent_scale = float(store.index["latent_scale"])
    vae_id = store.index["vae_id"]

    torch.manual_seed(a.seed)  # the same initial weights on every rank
    # rank 0: the single-process streams; other ranks: their own (seed, rank) streams
    rng = np.random.default_rng(a.seed if rank == 0 else [a.seed, rank])
    gen = torch.Generator().manual_seed(a.seed if rank == 0 else _seed(a.seed, rank))
    # the noise ε is drawn on the device (σ stays on the CPU stream `gen`); on CPU both are `gen`
    noise_gen = gen if dev.type == "cpu" else torch.Generator(dev).manual_seed(_seed(a.seed, rank, 1))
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
        log(f"resuming {out / name} at step {step}" + ("" if state is not None else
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
        log(f"inverse-det: starting from {init / 'inverse'} (step {init_extra.get('step')})")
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
    unet.to(dev)
    if env_raw is not None:
        env_raw.to(dev)
    # DDP broadcasts rank 0's weights at wrapping: the EMA copies below start from those
    unet_run = DI.wrap(unet, dist)
    env_run = DI.wrap(env_raw, dist) if env_raw is not None else None
    ema_init = ema_unet.to(dev) if (resume or a.mode == "inverse-det") else None
    ema = EMA(unet, a.ema, ema_model=ema_init)
    env_ema = EMA(env_raw, a.ema, ema_model=env_ema_model.to(dev) if env_ema_model is not None else None) \
        if env_raw is not None else None
    unet.train()
    if env_raw is not None:
        env_raw.train()
    params = list(unet.parameters()) + (list(env_raw.parameters()) if env_raw is not None else [])
    opt = torch.optim.Adam(params, lr=a.lr)
    if state is not None:
        opt.load_state_dict(state["optimizer"])  # moves the moments to the parameters' device
        mine = state
        if dist.distributed:
            ranks = state.get("ranks")
            mine = ranks[rank] if ranks is not None and len(ranks) == dist.world else (state if rank == 0 else None)
        if mine is not None:
            set_rng_state(rng, mine["rng"])
            torch.set_rng_state(mine["torch_rng"])
            gen.set_state(mine["gen_rng"])
            if noise_gen is not gen:
                if mine.get("noise_device") == dev.type:
                    noise_gen.set_state(mine["noise_rng"])
                else:
                    noise_gen.manual_seed(_seed(a.seed, rank, 1, step))
        else:  # a rank the saved run did not have: fresh but distinct streams
            rng = np.random.default_rng([a.seed, step, rank])
            gen = torch.Generator().manual_seed(_seed(a.seed, step, rank))
            noise_gen = gen if dev.type == "cpu" else noise_gen.manual_seed(_seed(a.seed, rank, 1, step))
    elif step > 0:  # resumed from weights only: fresh but distinct streams
        rng = np.random.default_rng([a.seed, step] if rank == 0 else [a.seed, step, rank])
        gen = torch.Generator().manual_seed(a.seed * 1_000_003 + step if rank == 0 else _seed(a.seed, step, rank))
        noise_gen = gen if dev.type == "cpu" else noise_gen.manual_seed(_seed(a.seed, rank, 1, step))
    n_params = sum(p.numel() for p in params)
    log(f"{a.mode}: {n_params / 1e6:.2f} M trainable parameters, {batches.n_clips} clips, {mix.describe()}"
        + (f", {dist.world} ranks" if dist.distributed else "") + f", {dev}, {a.precision}")
    denoiser = EDMDenoiser(unet_run)
    logf = CSVLog(out / f"{name}.log.csv", ["step", "loss", "lr", "sec_per_step", "time"], step) if main else None
    info = run_info(a.command, a.data, a.steps, a.seed, trainer=a.mode, args=json.loads(json.dumps(asdict(a), default=str)),
                    vae_id=vae_id, latent_scale=latent_scale, latent_cache=str(store.path), gbuffers=list(GBUFFERS),
                    frames=a.frames, sigma_data=SIGMA_DATA, p_mean=P_MEAN, p_std=P_STD)
    info.update(frames_mix=[[n, w] for n, w in mix.mix], world_size=dist.world, device=dev.type, precision=a.precision)
    if a.mode == "inverse-det":
        info["sigma_det"] = SIGMA_DET
        info["det_input"] = a.det_input
        info["init"] = str(Path(a.init or a.out).resolve() / "inverse")

    def checkpoint():
        mine = {"rng": rng_state(rng), "torch_rng": torch.get_rng_state(), "gen_rng": gen.get_state()}
        if noise_gen is not gen:
            mine.update(noise_rng=noise_gen.get_state(), noise_device=dev.type)
        ranks = DI.gather_objects(mine, dist)  # every rank's streams, so that a resume continues each
        if main:
            extra = {**info, "step": step}
            st = {"step": step, "model": _cpu(unet.state_dict()), "optimizer": _cpu(opt.state_dict()), **mine}
            if dist.distributed:
                st["ranks"] = ranks
            if env_raw is not None:
                st["env_model"] = _cpu(env_raw.state_dict())
            save_state(out, name, st)
            if env_ema is not None:
                save_checkpoint(out, ENV_NAME, env_ema.model, env_raw.config, {**extra, "for": name})
            save_checkpoint(out, name, ema.model, ucfg, extra)
        DI.barrier(dist)

    def autocast():
        if a.precision != "bf16":
            return contextlib.nullcontext()
        stack = contextlib.ExitStack()
        stack.enter_context(torch.autocast(device_type=dev.type, dtype=torch.bfloat16))
        if dev.type == "cpu":  # the CPU flash-attention kernel's bf16 backward is slow (results/bf16.md)
            from torch.nn.attention import SDPBackend, sdpa_kernel

            stack.enter_context(sdpa_kernel(SDPBackend.MATH))
        return stack

    def loss_of(b: dict) -> torch.Tensor:
        with autocast():
            if a.mode == "forward":
                feats = env_run(b["env"])
                sigma = sample_training_sigma(b["x0"].shape[0], gen)
                return edm_loss(denoiser, b["x0"], b["cond"], env_feats=feats, generator=noise_gen, sigma=sigma)
            if a.mode == "inverse":
                sigma = sample_training_sigma(b["x0"].shape[0], gen)
                return edm_loss(denoiser, b["x0"], b["cond"], domain=b["domain"], generator=noise_gen, sigma=sigma)
            x0 = b["x0"]
            if a.det_input == "zeros":
                x_in = torch.zeros_like(x0)
            else:
                x_in = SIGMA_DET * torch.randn(x0.shape, generator=noise_gen, device=x0.device)
            pred = denoiser(x_in, SIGMA_DET, b["cond"], domain=b["domain"])
            return torch.mean((pred.float() - x0) ** 2)

    dump = os.environ.get(RANK_DUMP_ENV)
    local_losses: list[float] = []
    t_start = time.perf_counter()
    t_last, n_last, times, last = time.perf_counter(), 0, [], float("nan")
    bar = progress(a.steps, step, a.mode) if (a.progress and main) else None
    while step < a.steps:
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, a)
        n_frames, n_clips = mix.at(step)
        b = batches.sample(n_clips, rng, n_frames if a.frames_mix else None)
        b = {k: v.to(dev, non_blocking=True) if torch.is_tensor(v) else v for k, v in b.items()}
        loss = loss_of(b)
        last = DI.mean_scalar(loss.detach(), dist)  # one rank's NaN makes every rank stop here
        if not np.isfinite(last):
            raise DiffrenError(f"{a.mode} loss is {last} at step {step}; lower --lr")
        if dump:
            local_losses.append(loss.item())
        optimizer_step(opt, loss, a.mode, step, params, a.grad_clip)
        step += 1
        ema.update(unet, step)
        if env_ema is not None:
            env_ema.update(env_raw, step)
        dt = time.perf_counter() - t0
        times.append(dt)
        n_last += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{last:.4g}", sps=f"{1 / max(dt, 1e-9):.2f}")
        if logf is not None and (step % a.log_every == 0 or step == a.steps):
            now = time.perf_counter()
            logf.write({"step": step, "loss": last, "lr": opt.param_groups[0]["lr"],
                        "sec_per_step": (now - t_last) / n_last, "time": time.time()})
            t_last, n_last = now, 0
        if step % a.ckpt_every == 0 or step == a.steps:
            checkpoint()
    if bar is not None:
        bar.close()
    if dump:
        d = {"rank": rank, "world": dist.world, "losses": local_losses, "model": _cpu(unet.state_dict()),
             "ema": _cpu(ema.model.state_dict())}
        if env_raw is not None:
            d["env_model"] = _cpu(env_raw.state_dict())
        torch.save(d, Path(dump) / f"rank{rank}.pt")
    if not times:
        log(f"{out / name}: already at step {step} ≥ --steps {a.steps}; nothing to do")
    summary = {"step": step, "loss": last, "sec_per_step": float(np.median(times)) if times else None,
               "seconds": time.perf_counter() - t_start}
    if dist.distributed:
        summary.update(rank=rank, world_size=dist.world)
    log(f"{a.mode}: step {step}, last loss {last:.4g}" + (f", {summary['sec_per_step']:.3f} s/step" if times else ""))
    return summary
