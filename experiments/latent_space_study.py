#!/usr/bin/env python
"""The latent space, measured (issue 11 part 4) → results/latent_space.md / .json.

For each candidate latent space a VAE of the shipped architecture family (train/vae.py,
LDM's AutoencoderKL, small; built from ``StudyVAEConfig``, the study-only escape from the
contract's 8×/4-channel check) is trained from scratch with the same objective as
``diffren train vae`` (per-sample summed L1 + 1e-6 × KL, Adam), the same seed, the same
number of steps and the *same* batches (random crops of the same RGB frames, drawn from one
numpy stream that does not depend on the model). Candidates:

* ``8x4``: 8× downsampling, 4 channels: the current latent space (channel_mult (1, 2, 2, 3));
* ``8x8``: 8×, 8 channels (same network, wider bottleneck);
* ``4x4``: 4×, 4 channels (channel_mult (1, 2, 2): one downsampling level fewer).

Measured per candidate:

* held-out RGB reconstruction PSNR in the tone-mapped display space the project's metrics
  use (runtime/encodings.py ``tonemap``: the VAE's RGB input is ``rgb_encode`` = 2·tonemap − 1,
  so (x + 1)/2 *is* the tone-mapped frame), runtime/metrics.py ``psnr`` per frame on full
  128² frames, mean over frames; also along training (every ``--eval-every`` steps) so the
  ranking's stability can be read off;
* VAE encoder / decoder time per 128² frame (one call on 8 frames, torch eager, 1 thread);
* the spatio-temporal UNet (train/unet.py, the shipped configs ``UNetConfig.forward()`` with
  the env encoder, and ``UNetConfig.inverse()``; in/out/cond channels adapted to the latent
  channels) at the latent shape the candidate implies: one training step (EDM loss,
  forward + backward + Adam) at batch 4 clips × 8 frames, and one inference step (the raw
  network, batch 1 × 8 frames, no grad; env features precomputed as the runtime does), with
  its GFLOP from torch's FLOP counter.

The shipped VAE (``--shipped``, /work/ckpt_final4/vae.*) is scored on the same held-out
frames as the reference for what longer training (and training on all nine kinds) gives.

    python experiments/latent_space_study.py --data /work/data/train2 --eval-data /work/data/eval \\
        --train-clips 300 --steps 1500 --batch 4 --crop 64 --threads 1 --work /work/study

Trained study VAEs and per-candidate results are kept under ``--work`` and reused when a
rerun asks for the same settings (so an interrupted run loses at most one candidate).
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from diffren.runtime.encodings import rgb_encode  # noqa: E402
from diffren.runtime.eval.metrics import psnr  # noqa: E402

#: key → (label, VAE channel_mult, latent channels). The first is the current latent space.
CANDIDATES: dict[str, tuple[str, tuple[int, ...], int]] = {
    "8x4": ("8×/4 ch (current)", (1, 2, 2, 3), 4),
    "8x8": ("8×/8 ch", (1, 2, 2, 3), 8),
    "4x4": ("4×/4 ch", (1, 2, 2), 4),
}
FRAME = 128  # the models' working resolution


# --------------------------------------------------------------------------- data


def load_rgb(data_dir: str | Path, max_clips: int | None = None, frames: int | None = None) -> tuple[np.ndarray, list[str]]:
    """RGB frames of the first ``max_clips`` clips of ``data_dir`` (sorted) as
    ``rgb_encode`` images [N, 3, H, W] float32 in [−1, 1]; ``frames``: that many evenly
    spaced frames per clip (default all)."""
    from diffren.runtime.io.formats import read_clip
    from diffren.train.data import list_clips

    clips = list_clips(data_dir)[:max_clips]
    if not clips:
        raise SystemExit(f"{data_dir}: no clips")
    out, names = [], []
    for c in clips:
        rgb = read_clip(c, buffers=("rgb",), load_env=False).buffers["rgb"]  # [F, H, W, 3] radiance
        n = rgb.shape[0]
        fs = np.arange(n) if frames is None else np.unique(np.linspace(0, n - 1, max(1, min(frames, n))).round().astype(int))
        out.append(np.moveaxis(rgb_encode(rgb[fs]), -1, 1).astype(np.float32))
        names.append(c.name)
    return np.concatenate(out), names


def sample_crops(images: np.ndarray, batch: int, rng: np.random.Generator, crop: int | None) -> np.ndarray:
    """A batch of random frames, each randomly cropped to ``crop``² (as train/data.py VAEImageSampler)."""
    out = []
    for _ in range(batch):
        img = images[int(rng.integers(len(images)))]
        H, W = img.shape[1:]
        if crop and crop < min(H, W):
            y, x = int(rng.integers(H - crop + 1)), int(rng.integers(W - crop + 1))
            img = img[:, y : y + crop, x : x + crop]
        out.append(np.asarray(img, np.float32))
    return np.stack(out)


# --------------------------------------------------------------------------- VAE


def candidate_config(key: str, **over):
    """The study VAE config of candidate ``key`` (``over``: e.g. smaller widths for tests)."""
    from diffren.train.vae import StudyVAEConfig

    _, mult, ch = CANDIDATES[key]
    return StudyVAEConfig(**{"channel_mult": mult, "latent_channels": ch, **over})


def downsampling(cfg) -> int:
    return 2 ** (len(cfg.channel_mult) - 1)


def n_params(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


@torch.no_grad()
def rgb_psnr(vae, images: np.ndarray, batch: int = 8) -> list[float]:
    """Per-frame reconstruction PSNR (dB) in the tone-mapped display space: posterior mean
    decoded, clamped to [−1, 1], both sides mapped (x + 1)/2 = tonemap(radiance)."""
    was = vae.training
    vae.eval()
    vals = []
    for s in range(0, len(images), batch):
        x = torch.from_numpy(np.ascontiguousarray(images[s : s + batch], np.float32))
        mean, _ = vae.encode(x)
        rec = vae.decode(mean).clamp(-1, 1).numpy()
        for t, r in zip(x.numpy(), rec):
            vals.append(psnr(np.moveaxis((r + 1) * 0.5, 0, -1), np.moveaxis((t + 1) * 0.5, 0, -1)))
    vae.train(was)
    return vals


@dataclass
class TrainSettings:
    steps: int = 1500
    batch: int = 4
    crop: int | None = 64
    lr: float = 2e-4
    kl_weight: float = 1e-6
    seed: int = 0
    log_every: int = 10
    eval_every: int = 500


def train_vae_rgb(cfg, images: np.ndarray, s: TrainSettings, eval_images: np.ndarray | None = None,
                  log=print) -> tuple[torch.nn.Module, dict]:
    """Train a VAE of ``cfg`` from scratch on ``images`` (the trainer's objective); returns
    (vae in eval mode, info: loss curve, PSNR curve, s/step)."""
    from diffren.train.vae import VAE

    torch.manual_seed(s.seed)
    vae = VAE(cfg)
    vae.train()
    opt = torch.optim.Adam(vae.parameters(), lr=s.lr)
    rng = np.random.default_rng(s.seed)  # the batches: identical for every candidate
    gen = torch.Generator().manual_seed(s.seed)
    curve, psnr_curve, times = [], [], []
    acc, n_acc = 0.0, 0
    t_start = time.perf_counter()
    for step in range(1, s.steps + 1):
        t0 = time.perf_counter()
        x = torch.from_numpy(sample_crops(images, s.batch, rng, s.crop))
        recon, mean, logvar = vae(x, generator=gen)
        rec = (recon - x).abs().sum(dim=(1, 2, 3)).mean()
        loss = rec + s.kl_weight * vae.kl(mean, logvar).mean()
        if not torch.isfinite(loss):
            raise RuntimeError(f"VAE loss is {loss.item()} at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
        acc += (recon - x).abs().mean().item()
        n_acc += 1
        if step % s.log_every == 0 or step == s.steps:
            curve.append([step, acc / n_acc])  # mean L1 per pixel ([−1, 1] units) since the last row
            acc, n_acc = 0.0, 0
        if eval_images is not None and s.eval_every and (step % s.eval_every == 0 or step == s.steps):
            p = float(np.mean(rgb_psnr(vae, eval_images)))
            psnr_curve.append([step, p])
            log(f"  step {step}: L1/px {curve[-1][1]:.4f}, held-out RGB PSNR {p:.2f} dB "
                f"({np.median(times[-s.eval_every:]):.3f} s/step)")
    vae.eval()
    return vae, {"loss_curve": curve, "psnr_curve": psnr_curve, "sec_per_step": float(np.median(times)),
                 "seconds": time.perf_counter() - t_start}


def curve_summary(curve: list[list[float]]) -> dict:
    """Mean L1/px over the first and last 10 % of logged rows, and the relative change
    between the means of the second-last and last 10 % (how flat the end is)."""
    v = np.asarray([c[1] for c in curve], np.float64)
    k = max(1, len(v) // 10)
    first, last = float(v[:k].mean()), float(v[-k:].mean())
    prev = float(v[-2 * k : -k].mean()) if len(v) >= 2 * k else first
    return {"first10": first, "last10": last, "last_decile_change": (last - prev) / prev if prev else 0.0}


@torch.no_grad()
def time_vae(vae, size: int = FRAME, frames: int = 8, repeats: int = 5) -> dict:
    """Encoder (posterior mean) and decoder ms per frame: one call on ``frames`` frames of
    ``size``², torch eager fp32, median of ``repeats`` after one warm-up."""
    vae.eval()
    x = torch.zeros(frames, vae.config.image_channels, size, size).uniform_(-1, 1)
    z, _ = vae.encode(x)
    vae.decode(z)
    enc, dec = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        z, _ = vae.encode(x)
        t1 = time.perf_counter()
        vae.decode(z)
        t2 = time.perf_counter()
        enc.append(t1 - t0)
        dec.append(t2 - t1)
    e, d = 1e3 * float(np.median(enc)) / frames, 1e3 * float(np.median(dec)) / frames
    return {"encode_ms_per_frame": e, "decode_ms_per_frame": d, "ms_per_frame": e + d}


# --------------------------------------------------------------------------- UNet


def unet_configs(latent_channels: int, small: bool = False) -> dict:
    """The shipped UNet configs with channels adapted to ``latent_channels`` C:
    forward (x C, cond 5·(C+1), env encoder input 3·C) and inverse (x C, cond C)."""
    from diffren.runtime.io.formats import GBUFFERS
    from diffren.train.env_encoder import EnvEncoderConfig
    from diffren.train.unet import UNetConfig

    C = latent_channels
    kw = {"in_channels": C, "out_channels": C}
    if small:  # tests only
        kw.update(channels=(8, 16), attention_levels=(False, True), temporal_levels=(True, True), head_channels=8,
                  emb_channels=16, fourier_channels=8)
        env = EnvEncoderConfig(in_channels=3 * C, channels=(8, 16))
    else:
        env = EnvEncoderConfig(in_channels=3 * C)
    return {
        "forward": (UNetConfig.forward(env_channels=tuple(env.channels), cond_channels=len(GBUFFERS) * (C + 1), **kw), env),
        "inverse": (UNetConfig.inverse(cond_channels=C, **kw), None),
    }


def _gflop(fn) -> float | None:
    try:
        from torch.utils.flop_counter import FlopCounterMode
    except ImportError:
        return None
    with FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops() / 1e9


def time_unet(latent_channels: int, h: int, w: int, batch: int = 4, frames: int = 8, train_steps: int = 3,
              infer_repeats: int = 5, small: bool = False, seed: int = 0) -> dict:
    """Per mode (forward, inverse): params, training s/step (EDM loss, forward + backward +
    Adam, ``batch`` clips × ``frames`` frames, median of ``train_steps`` after one warm-up),
    inference ms/step (the raw network on 1 clip × ``frames``, no grad, median of
    ``infer_repeats`` after one warm-up) and the inference step's GFLOP."""
    return {mode: _time_one_unet(ucfg, ecfg, latent_channels, h, w, batch, frames, train_steps, infer_repeats, seed)
            for mode, (ucfg, ecfg) in unet_configs(latent_channels, small).items()}


def _time_one_unet(ucfg, ecfg, C: int, h: int, w: int, batch: int, frames: int, train_steps: int, infer_repeats: int,
                   seed: int) -> dict:
    from diffren.runtime.io.formats import GBUFFERS
    from diffren.train.edm import EDMDenoiser, edm_loss
    from diffren.train.env_encoder import EnvEncoder
    from diffren.train.unet import SpatioTemporalUNet

    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    unet = SpatioTemporalUNet(ucfg)
    env = EnvEncoder(ecfg) if ecfg is not None else None
    params = list(unet.parameters()) + (list(env.parameters()) if env is not None else [])
    opt = torch.optim.Adam(params, lr=1e-4)
    den = EDMDenoiser(unet)

    def inputs(B):
        x0 = torch.randn(B, frames, C, h, w, generator=g)
        cond = torch.randn(B, frames, ucfg.cond_channels, h, w, generator=g)
        dom = torch.randint(0, len(GBUFFERS), (B,), generator=g) if ucfg.n_domains else None
        e = torch.randn(B, frames, ecfg.in_channels, h, w, generator=g) if env is not None else None
        return x0, cond, dom, e

    x0, cond, dom, e = inputs(batch)
    unet.train()
    times = []
    for i in range(train_steps + 1):
        t0 = time.perf_counter()
        feats = env(e) if env is not None else None
        loss = edm_loss(den, x0, cond, domain=dom, env_feats=feats, generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    unet.eval()
    x1, cond1, dom1, e1 = inputs(1)
    c_noise = torch.zeros(1)
    with torch.no_grad():
        feats1 = env(e1) if env is not None else None

        def step():
            return unet(x1, c_noise, cond1, dom1, feats1)

        step()
        inf = []
        for _ in range(infer_repeats):
            t0 = time.perf_counter()
            step()
            inf.append(time.perf_counter() - t0)
        gf = _gflop(step)
    return {"params": n_params(unet) + (n_params(env) if env is not None else 0),
            "train_s_per_step": float(np.median(times)), "infer_ms_per_step": 1e3 * float(np.median(inf)),
            "infer_gflop": gf}


# --------------------------------------------------------------------------- report


def cpu_flags() -> str:
    """``grep -o 'avx512[a-z_]*\\|amx[a-z_]*' /proc/cpuinfo | sort -u``, one line."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    return " ".join(sorted(set(re.findall(r"avx512[a-z_]*|amx[a-z_]*", text)))) or "none"


def run_candidate(key: str, images: np.ndarray, eval_images: np.ndarray, s: TrainSettings, work: Path | None = None,
                  vae_over: dict | None = None, unet_small: bool = False, unet_steps: int = 3, frame: int = FRAME,
                  log=print) -> dict:
    """Train, score and time one candidate (reusing ``work``/<key>.json when the settings match).
    ``frame``: the frame size whose latent the UNet is timed at and the VAE timed on (128², the models')."""
    cfg = candidate_config(key, **(vae_over or {}))
    settings = {"train": asdict(s), "vae": asdict(cfg), "train_images": int(len(images)),
                "eval_images": int(len(eval_images)), "unet_small": unet_small, "frame": frame}
    if work is not None:
        jp = work / f"{key}.json"
        if jp.is_file():
            old = json.loads(jp.read_text())
            if old.get("settings") == json.loads(json.dumps(settings)):
                log(f"{key}: reusing {jp}")
                return old
    label, _, C = CANDIDATES[key]
    log(f"{key} ({label}): training {s.steps} steps, batch {s.batch}, crop {s.crop}")
    vae, info = train_vae_rgb(cfg, images, s, eval_images, log)
    vals = rgb_psnr(vae, eval_images)
    f = downsampling(cfg)
    h = frame // f
    r = {
        "key": key, "label": label, "settings": settings, "downsampling": f, "latent_channels": C,
        "latent_shape": [h, h, C], "vae_params": n_params(vae), "steps": s.steps,
        "psnr": float(np.mean(vals)), "psnr_per_frame": vals, **info, "loss_summary": curve_summary(info["loss_curve"]),
        "vae_time": time_vae(vae, frame),
    }
    log(f"{key}: held-out RGB PSNR {r['psnr']:.2f} dB; timing the UNet at {h}×{h}×{C}")
    r["unet"] = time_unet(C, h, h, small=unet_small, train_steps=unet_steps)
    if work is not None:
        work.mkdir(parents=True, exist_ok=True)
        torch.save({"config": asdict(cfg), "state_dict": vae.state_dict()}, work / f"{key}.pt")
        (work / f"{key}.json").write_text(json.dumps(r, indent=1))
    return r


def shipped_reference(ckpt_dir: str | Path, eval_images: np.ndarray) -> dict | None:
    from diffren.train.checkpoint import load_checkpoint

    if not (Path(ckpt_dir) / "vae.json").is_file():
        return None
    vae, _, extra = load_checkpoint(ckpt_dir, "vae")
    vals = rgb_psnr(vae, eval_images)
    return {"ckpt": str(Path(ckpt_dir).resolve()), "psnr": float(np.mean(vals)), "psnr_per_frame": vals,
            "vae_params": n_params(vae), "stored_eval_psnr_rgb": (extra.get("eval_psnr") or {}).get("rgb"),
            "training": "stage 1: 3000 steps encoder+decoder on all nine kinds; stage 2: +6000 decoder-only steps "
                        "(runtime/assets/bundle/TRAINING.md)", "vae_time": time_vae(vae)}


def interleaved_timings(results: list[dict], rounds: int = 3, unet_steps: int = 1, small: bool = False,
                        vae_over: dict | None = None, frame: int = FRAME, log=print) -> None:
    """Re-time every candidate in interleaved rounds (candidate A, B, C, A, B, C, …) and
    replace ``vae_time`` / ``unet`` by the per-quantity median over rounds: the first-pass
    timings ran minutes apart, under whatever else the machine was running then (kept as
    ``timing_first_pass``). The VAE timing does not depend on the weights (fresh init)."""
    from diffren.train.vae import VAE

    per = {r["key"]: [] for r in results}
    for i in range(rounds):
        for r in results:
            torch.manual_seed(0)
            vae = VAE(candidate_config(r["key"], **(vae_over or {})))
            h, w, C = r["latent_shape"]
            per[r["key"]].append((time_vae(vae, frame, repeats=3), time_unet(C, h, w, small=small, train_steps=unet_steps,
                                                                          infer_repeats=3)))
        log(f"timing round {i + 1}/{rounds} done")
    for r in results:
        runs = per[r["key"]]
        r.setdefault("timing_first_pass", {"vae_time": r["vae_time"], "unet": r["unet"]})
        r["vae_time"] = {k: float(np.median([v[k] for v, _ in runs])) for k in runs[0][0]}
        r["unet"] = {m: {k: (float(np.median([u[m][k] for _, u in runs])) if runs[0][1][m][k] is not None else None)
                         for k in runs[0][1][m]} for m in runs[0][1]}
        for m in r["unet"]:
            r["unet"][m]["params"] = int(r["unet"][m]["params"])
        r["timing_rounds"] = rounds


def recommend(results: list[dict], max_cost: float = 1.25) -> dict:
    """The rule: the candidate with the highest held-out PSNR among those whose forward-UNet
    inference step costs ≤ ``max_cost`` × the current latent space's (the first candidate);
    the costlier ones are reported with their gain and cost factor."""
    base = results[0]
    b_ms = base["unet"]["forward"]["infer_ms_per_step"]
    rows = []
    for r in results:
        cost = r["unet"]["forward"]["infer_ms_per_step"] / b_ms
        d = np.asarray(r["psnr_per_frame"]) - np.asarray(base["psnr_per_frame"])  # paired over the same frames
        gf = [x["unet"]["forward"]["infer_gflop"] for x in (r, base)]
        rows.append({"key": r["key"], "label": r["label"], "gain_db": r["psnr"] - base["psnr"],
                     "gain_se_db": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else None, "cost": cost,
                     "gflop_ratio": gf[0] / gf[1] if all(gf) else None,
                     "train_cost": r["unet"]["forward"]["train_s_per_step"] / base["unet"]["forward"]["train_s_per_step"],
                     "affordable": cost <= max_cost})
    pick = max((x for x in rows if x["affordable"]), key=lambda x: x["gain_db"])
    return {"rule_max_cost": max_cost, "rows": rows, "choice": pick["key"], "choice_label": pick["label"]}


def _gains_along(r: dict, base: dict) -> list[float]:
    """PSNR gain of ``r`` over ``base`` at every evaluated step both have."""
    b = dict((int(k), v) for k, v in base["psnr_curve"])
    return [v - b[int(k)] for k, v in r["psnr_curve"] if int(k) in b]


def _reading(results: list[dict], shipped: dict | None, rec: dict) -> list[str]:
    """The recommendation's reasons, each from the numbers."""
    base, out = results[0], []
    rows = {x["key"]: x for x in rec["rows"]}
    for r in results[1:]:
        g, x = _gains_along(r, base), rows[r["key"]]
        sign = "ahead at every evaluated step" if g and min(g) > 0 else (
            "behind at every evaluated step" if g and max(g) < 0 else "the sign changes along training (not resolved)")
        out.append(f"{r['label']}: {x['gain_db']:+.2f} dB at the end ({', '.join(f'{v:+.2f}' for v in g)} along "
                   f"training: {sign}) for {x['cost']:.2f}× the inference step.")
    best = max(results, key=lambda r: r["psnr"])
    if shipped and shipped["psnr"] > best["psnr"]:
        out.append(f"The shipped VAE — the current latent space, trained longer (3000 steps + 6000 decoder-only, "
                   f"on all nine kinds) — scores {shipped['psnr']:.2f} dB on the same frames, above every "
                   f"candidate at {base['steps']} steps (best {best['label']} {best['psnr']:.2f} dB): the current "
                   "latent space's capacity is far from used up at this training length, and longer training buys "
                   "headroom at no UNet cost; whether the 4× latent's gain at equal training persists at full training "
                   "is not measured here.")
    cap = f"{shipped['psnr']:.1f} dB" if shipped else "~25 dB"
    out.append(f"With the guided decoder already past the VAE's reconstruction on the forward path (28.55 dB forward, "
               f"surface pixels, vs the shipped VAE's {cap} whole-frame reconstruction), the VAE's headroom is not "
               "what limits the forward renderer, so a costlier latent space does not pay for itself there."
               if rec["choice"] == base["key"] else
               f"The choice changes the contract and needs every model retrained; the bench's per-step cost becomes "
               f"{rows[rec['choice']]['cost']:.2f}× the current one.")
    chosen = next(r for r in results if r["key"] == rec["choice"])
    u = chosen["unet"]["forward"]
    out.append(f"The bench's per-step cost and efficiency figure follow this choice: the forward-UNet step at "
               f"{chosen['latent_shape'][0]}×{chosen['latent_shape'][1]}×{chosen['latent_shape'][2]} latents, "
               f"{_f(u['infer_gflop'])} GFLOP (torch count), {_f(u['infer_ms_per_step'], 0)} ms torch eager, 1 thread "
               f"({'unchanged: results/BENCH.md stands' if rec['choice'] == base['key'] else 'the bench must be rerun'}).")
    return out


def _f(v, nd=2):
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def write_report(results: list[dict], shipped: dict | None, meta: dict, md: Path, js: Path) -> dict:
    rec = recommend(results)
    doc = {"meta": meta, "candidates": results, "shipped": shipped, "recommendation": rec}
    js.parent.mkdir(parents=True, exist_ok=True)
    js.write_text(json.dumps(doc, indent=1))
    s = meta["train"]
    L = ["# The latent space, measured (issue 11 part 4)", ""]
    L.append(f"Produced by `experiments/latent_space_study.py`. Each candidate VAE (train/vae.py architecture family, "
             f"base width {results[0]['settings']['vae']['base_channels']}, one ResBlock per level, mid attention) was "
             f"trained from scratch on the RGB frames of {meta['train_clips']} clips of `{meta['data']}` "
             f"({meta['train_images']} frames), {s['steps']} steps, batch {s['batch']}, crop {s['crop']}, lr {s['lr']}, "
             f"seed {s['seed']}, the trainer's objective (summed L1 + {s['kl_weight']:g} KL) and the *same* batches. "
             f"Held-out: {meta['eval_clips']} clips of `{meta['eval_data']}`, {meta['eval_frames']} frames each "
             f"({meta['eval_images']} full {FRAME}² frames), PSNR in the tone-mapped sRGB display space "
             "(runtime/encodings.py `tonemap`, runtime/metrics.py `psnr`), mean over frames. Timings: torch "
             f"{meta['torch']} eager fp32, {meta['threads']} thread(s), on a 2-core machine whose other core runs a "
             "training job; VAE = one call on 8 frames of 128² (encoder + decoder, per frame); UNet train step = "
             "EDM loss, forward + backward + Adam at batch 4 clips × 8 frames (forward model incl. its env encoder); "
             "UNet inference step = the raw network on 1 clip × 8 frames (as the bench's \"one denoiser step\"); "
             + (f"all candidates re-timed in {results[0]['timing_rounds']} interleaved rounds after training, median "
                "(first-pass timings, minutes apart, in the JSON as timing_first_pass)"
                if results[0].get("timing_rounds") else "single pass")
             + ". GFLOP: torch's FLOP counter (conv, matmul, attention) on the inference step; the bench counts the "
             "exported ONNX graph, so its absolute figure differs slightly, the ratios are what matter here.")
    L += ["", f"CPU flags: `{meta['cpu_flags']}`", "", f"Command: `{meta['command']}`", ""]
    L.append("| candidate | latent shape (h×w×C per 128² frame) | VAE params | steps | held-out RGB PSNR dB | "
             "VAE ms/frame (enc + dec) | UNet train s/step fwd / inv | UNet inference ms/step fwd / inv | "
             "UNet inference GFLOP fwd / inv |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        u, t = r["unet"], r["vae_time"]
        h, w, C = r["latent_shape"]
        L.append(f"| {r['label']} | {h}×{w}×{C} | {r['vae_params'] / 1e6:.2f} M | {r['steps']} | {_f(r['psnr'])} | "
                 f"{_f(t['ms_per_frame'], 1)} ({_f(t['encode_ms_per_frame'], 1)} + {_f(t['decode_ms_per_frame'], 1)}) | "
                 f"{_f(u['forward']['train_s_per_step'])} / {_f(u['inverse']['train_s_per_step'])} | "
                 f"{_f(u['forward']['infer_ms_per_step'], 0)} / {_f(u['inverse']['infer_ms_per_step'], 0)} | "
                 f"{_f(u['forward']['infer_gflop'])} / {_f(u['inverse']['infer_gflop'])} |")
    if shipped:
        t = shipped["vae_time"]
        L.append(f"| shipped VAE (reference; 3000 + 6000 decoder-only steps, all nine kinds) | 16×16×4 | "
                 f"{shipped['vae_params'] / 1e6:.2f} M | 9000 | {_f(shipped['psnr'])} | (the current network) | "
                 "(as current) | (as current) | (as current) |")
    if shipped:
        st = shipped.get("stored_eval_psnr_rgb")
        L += ["", f"Shipped VAE: {_f(shipped['psnr'])} dB on these frames"
              + (f" (its checkpoint records {_f(st)} dB, measured by the trainer on the held-out cache of that time, one "
                 "frame per clip; /work/data/eval has been regenerated since, so that figure is not on these frames)"
                 if st is not None else "") + "."]
    L += ["", "UNet params (forward incl. env encoder / inverse): " + "; ".join(
        f"{r['label']} {r['unet']['forward']['params'] / 1e6:.2f} M / {r['unet']['inverse']['params'] / 1e6:.2f} M"
        for r in results) + "."]
    # ranking stability and loss curves
    steps = [p[0] for p in results[0]["psnr_curve"]]
    if steps:
        L += ["", "**Held-out RGB PSNR (dB) along training** (the ranking's stability):", "",
              "| candidate | " + " | ".join(f"step {k}" for k in steps) + " |", "|---|" + "---|" * len(steps)]
        for r in results:
            d = dict((int(a), b) for a, b in r["psnr_curve"])
            L.append(f"| {r['label']} | " + " | ".join(_f(d.get(k)) for k in steps) + " |")
    L += ["", "**Loss curves** (mean L1 per pixel in [−1, 1] units, logged every "
          f"{s['log_every']} steps; first / last 10 % of rows; change of the last 10 % against the 10 % before):", "",
          "| candidate | first 10 % | last 10 % | last-decile change | VAE train s/step (median; during training, under the "
          "machine's varying load) |", "|---|---|---|---|---|"]
    for r in results:
        c = r["loss_summary"]
        L.append(f"| {r['label']} | {c['first10']:.4f} | {c['last10']:.4f} | {100 * c['last_decile_change']:+.1f} % | "
                 f"{r['sec_per_step']:.3f} |")
    # reading
    L += ["", "## Context", "",
          "* The forward renderer's guided decoder (runtime/guided.py, train/guided_decoder.py) already bypasses the VAE "
          "decoder for detail: it decodes the denoised latent at full resolution guided by radiance hints and G-buffers, "
          "and reaches 28.55 dB forward PSNR on held-out clips (results/stage4/eval_guided/eval.md: 8 clips of /work/data/eval, "
          "surface pixels), above the VAE's own RGB reconstruction (~25 dB in the shipped checkpoint's record; the "
          "shipped VAE's whole-frame figure on the frames here is in the table). So the "
          "VAE's headroom bounds the forward path only through what the latent carries for the guided decoder; it bounds "
          "the inverse path's input encoding (the RGB latent is the inverse UNet's condition) and every path that still "
          "decodes with vae_decoder.",
          "* A 4× latent has 4× the positions: the UNet's per-step cost (training and each of the 15–20 sampler steps) "
          "grows by the factor in the table, and so do the latent caches; the bench's per-step cost and its efficiency "
          "figure (GFLOP/s, % of GEMM peak) follow whichever latent space ships.",
          "* 8 channels leave the UNet cost almost unchanged (only its first and last convs and the env encoder's input "
          "widen), but change the contract (LATENT_CHANNELS, FORWARD_COND_CHANNELS = 5·(C+1), ENV_CHANNELS = 3·C); "
          "either alternative means retraining every model of the bundle (VAE, both denoisers, env encoder, "
          "tiny/G-buffer/guided decoders) and a new bundle format.",
          "* The shipped VAE trained on all nine image kinds (one VAE for RGB, G-buffers and env encodings); the "
          "candidates here trained on RGB only, so their RGB numbers are not a like-for-like prediction of a retrained "
          "shipped VAE — the comparison *between* candidates (same data, steps, seed, batches) is the measurement."]
    L += ["", "## Recommendation", ""]
    base = results[0]
    L.append(f"Rule (fixed before reading the numbers): the highest held-out PSNR among candidates whose forward-UNet "
             f"inference step costs ≤ {rec['rule_max_cost']}× the current one's; costlier candidates are reported "
             "with their gain per cost.")
    L.append("")
    for x in rec["rows"][1:]:
        L.append(f"* {x['label']}: {x['gain_db']:+.2f} dB (± {_f(x['gain_se_db'])} s.e. over frames, paired) vs "
                 f"{base['label']} at {x['cost']:.2f}× the inference step ({_f(x['gflop_ratio'])}× its GFLOP; "
                 f"{x['train_cost']:.2f}× the training step){'' if x['affordable'] else ' — over the cost limit'}.")
    L += ["", f"**Choice: {rec['choice_label']}.** " + " ".join(_reading(results, shipped, rec))
          + (" " + meta["note"] if meta.get("note") else "")]
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(L) + "\n")
    return doc


# --------------------------------------------------------------------------- main


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default="/work/data/train2")
    p.add_argument("--eval-data", default="/work/data/eval")
    p.add_argument("--train-clips", type=int, default=300)
    p.add_argument("--eval-clips", type=int, default=None, help="default: all clips of --eval-data")
    p.add_argument("--eval-frames", type=int, default=2, help="evenly spaced frames per held-out clip")
    p.add_argument("--candidates", default=",".join(CANDIDATES))
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--crop", type=int, default=64)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--unet-steps", type=int, default=3, help="timed UNet training steps (after one warm-up)")
    p.add_argument("--timing-rounds", type=int, default=3, help="interleaved re-timing rounds of all candidates (0 = keep "
                   "the first-pass timings)")
    p.add_argument("--shipped", default="/work/ckpt_final4", help="checkpoint dir of the shipped VAE ('' = skip)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--work", default="/work/study", help="trained study VAEs and per-candidate results ('' = none)")
    p.add_argument("--md", default=str(ROOT / "results" / "latent_space.md"))
    p.add_argument("--json", default=str(ROOT / "results" / "latent_space.json"))
    p.add_argument("--note", default="", help="text appended to the recommendation")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    keys = [k for k in a.candidates.split(",") if k]
    if not keys or keys[0] != "8x4" or any(k not in CANDIDATES for k in keys):
        p.error(f"--candidates: keys of {list(CANDIDATES)}, the current latent space (8x4) first")
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    images, names = load_rgb(a.data, a.train_clips)
    eval_images, eval_names = load_rgb(a.eval_data, a.eval_clips, a.eval_frames)
    log(f"{len(images)} training frames ({len(names)} clips), {len(eval_images)} held-out frames "
        f"({len(eval_names)} clips) in {time.perf_counter() - t0:.1f} s")
    s = TrainSettings(steps=a.steps, batch=a.batch, crop=a.crop or None, lr=a.lr, seed=a.seed, eval_every=a.eval_every)
    work = Path(a.work) if a.work else None
    results = [run_candidate(k, images, eval_images, s, work, unet_steps=a.unet_steps, log=log) for k in keys]
    if a.timing_rounds:
        interleaved_timings(results, a.timing_rounds, log=log)
    shipped = shipped_reference(a.shipped, eval_images) if a.shipped else None
    meta = {"command": " ".join(["python", "experiments/latent_space_study.py", *(argv if argv is not None else sys.argv[1:])]),
            "data": a.data, "eval_data": a.eval_data, "train_clips": len(names), "train_images": int(len(images)),
            "eval_clips": len(eval_names), "eval_frames": a.eval_frames, "eval_images": int(len(eval_images)),
            "train": asdict(s), "threads": a.threads, "torch": torch.__version__, "cpu_flags": cpu_flags(),
            "seconds": time.perf_counter() - t0, "note": a.note}
    doc = write_report(results, shipped, meta, Path(a.md), Path(a.json))
    log(f"wrote {a.md}, {a.json}: choice {doc['recommendation']['choice']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
