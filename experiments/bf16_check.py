"""bf16 autocast vs fp32 for the denoiser training step, on this CPU (issue 11 part 5).

The real (not ``--small``) forward (+ env encoder) and inverse UNet configs, batch 4 clips ×
8 frames of 16×16 latents (128-px frames), random data. Three runs: fp32, bf16 autocast, and
bf16 autocast with scaled_dot_product_attention on its math backend (what the trainer's
``--precision bf16`` uses on the CPU: the flash kernel's bf16 backward is slow there). All
start from the same weights and see the same batches, σ and noise every step; their steps
are interleaved so that all see the same load from the rest of the machine. Reported:

* s/step (median over the timed steps, after one warm-up step each);
* after the steps, on the same weights (the fp32 run's), batch, σ and noise: the loss's
  relative difference and the gradient's relative difference ‖g_bf16 − g_fp32‖/‖g_fp32‖,
  next to the fp32 gradient's own change for another σ/noise draw (the stochastic-gradient
  noise every step has anyway). Not at step 0: the UNet's output conv starts at zero, so the
  first loss is exact in both precisions and only that conv has a gradient;
* the two runs' losses over the steps (mean relative difference, and the last one each).

Threads: 2 when the other core is idle, else 1 (printed). Writes ``results/bf16.md``.

    python experiments/bf16_check.py [--steps 4] [--out results/bf16.md]
"""
from __future__ import annotations

import argparse
import copy
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from diffren.train.edm import EDMDenoiser, edm_loss  # noqa: E402
from diffren.train.env_encoder import EnvEncoder, EnvEncoderConfig  # noqa: E402
from diffren.train.unet import SpatioTemporalUNet, UNetConfig  # noqa: E402


def other_load(seconds: float = 1.0) -> float:
    """CPU cores kept busy by other processes, sampled from /proc/stat over ``seconds``."""
    def read():
        f = [int(x) for x in open("/proc/stat").readline().split()[1:]]
        idle = f[3] + f[4]
        return sum(f[:8]) - idle, sum(f[:8])
    b0, t0 = read()
    time.sleep(seconds)
    b1, t1 = read()
    return (b1 - b0) / max(t1 - t0, 1) * _ncpu()


def _ncpu() -> int:
    import os

    return len(os.sched_getaffinity(0))


def cpu_flags() -> str:
    try:
        out = subprocess.run(["grep", "-o", r"avx512[a-z0-9_]*\|amx[a-z0-9_]*", "/proc/cpuinfo"],
                             capture_output=True, text=True).stdout
        return " ".join(sorted(set(out.split())))
    except OSError:
        return "?"


def cpu_model() -> str:
    for line in open("/proc/cpuinfo"):
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def make(mode: str, ckpt: Path | None):
    """The real config's UNet (+ env encoder): trained weights from ``ckpt`` when it has them,
    else a fresh init with a random output conv (a zero one would make F_x = 0, the loss exact)."""
    if ckpt is not None and (ckpt / f"{mode}.json").is_file():
        from diffren.train.checkpoint import load_checkpoint

        unet, cfg, _ = load_checkpoint(ckpt, mode)
        env = load_checkpoint(ckpt, "env_encoder")[0] if mode == "forward" else None
        want = UNetConfig.forward(env_channels=tuple(EnvEncoderConfig().channels)) if mode == "forward" \
            else UNetConfig.inverse()
        if cfg == want:
            return unet.train(), (env.train() if env is not None else None), f"{ckpt / mode} (trained weights)"
    torch.manual_seed(0)
    if mode == "forward":
        ecfg = EnvEncoderConfig()
        unet, env = SpatioTemporalUNet(UNetConfig.forward(env_channels=tuple(ecfg.channels))), EnvEncoder(ecfg)
    else:
        unet, env = SpatioTemporalUNet(UNetConfig.inverse()), None
    unet.conv_out.reset_parameters()
    return unet, env, "fresh init, random output conv"


def batch_of(mode: str, B: int, F: int, s: int, step: int) -> dict:
    g = torch.Generator().manual_seed(1000 + step)
    b = {"x0": 0.5 * torch.randn(B, F, 4, s, s, generator=g)}
    if mode == "forward":
        b["cond"] = torch.randn(B, F, 25, s, s, generator=g)
        b["env"] = torch.randn(B, F, 12, s, s, generator=g)
    else:
        b["cond"] = torch.randn(B, F, 4, s, s, generator=g)
        b["domain"] = torch.randint(0, 5, (B,), generator=g)
    return b


VARIANTS = {  # name → (bf16 autocast, attention on the math SDPA backend)
    "fp32": (False, False),
    "bf16": (True, False),
    "bf16 + math attention": (True, True),
}


def precision_context(bf16: bool, math_attention: bool):
    """autocast(bf16) on the CPU, optionally with scaled_dot_product_attention on its math backend."""
    import contextlib

    from torch.nn.attention import SDPBackend, sdpa_kernel

    stack = contextlib.ExitStack()
    if bf16:
        stack.enter_context(torch.autocast("cpu", dtype=torch.bfloat16))
    if math_attention:
        stack.enter_context(sdpa_kernel(SDPBackend.MATH))
    return stack


class Run:
    def __init__(self, mode: str, variant: str, unet, env):
        self.mode, self.variant = mode, variant
        self.unet, self.env = copy.deepcopy(unet), copy.deepcopy(env) if env is not None else None
        self.params = list(self.unet.parameters()) + (list(self.env.parameters()) if self.env is not None else [])
        self.opt = torch.optim.Adam(self.params, lr=1e-4)
        self.den = EDMDenoiser(self.unet)
        self.times, self.losses = [], []

    def loss(self, b: dict, noise_seed: int, variant: str | None = None) -> torch.Tensor:
        gen = torch.Generator().manual_seed(noise_seed)
        with precision_context(*VARIANTS[variant or self.variant]):
            if self.mode == "forward":
                return edm_loss(self.den, b["x0"], b["cond"], env_feats=self.env(b["env"]), generator=gen)
            return edm_loss(self.den, b["x0"], b["cond"], domain=b["domain"], generator=gen)

    def grads(self, b: dict, noise_seed: int, variant: str) -> tuple[float, torch.Tensor]:
        self.opt.zero_grad(set_to_none=True)
        loss = self.loss(b, noise_seed, variant)
        loss.backward()
        return loss.item(), torch.cat([p.grad.flatten() for p in self.params])

    def step(self, b: dict, noise_seed: int) -> float:
        t0 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        loss = self.loss(b, noise_seed)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, 1.0)
        self.opt.step()
        self.times.append(time.perf_counter() - t0)
        self.losses.append(loss.item())
        return loss.item()


def check(mode: str, steps: int, B: int, F: int, s: int, ckpt: Path | None) -> dict:
    unet, env, weights = make(mode, ckpt)
    print(f"{mode}: {weights}", flush=True)
    runs = {v: Run(mode, v, unet, env) for v in VARIANTS}
    r32 = runs["fp32"]
    out = {"mode": mode, "params_m": sum(p.numel() for p in r32.params) / 1e6, "weights": weights, "variants": {}}
    for k in range(steps + 1):  # step 0 is the warm-up (not timed)
        b = batch_of(mode, B, F, s, k)
        for r in runs.values():
            r.step(b, 100 + k)
        print(f"  {mode} step {k}: " + " | ".join(f"{v} {r.times[-1]:.2f} s loss {r.losses[-1]:.4f}"
                                                  for v, r in runs.items()), flush=True)
    b = batch_of(mode, B, F, s, steps + 1)  # on the fp32 run's weights: every variant, the same draw
    l32, g32 = r32.grads(b, 7, "fp32")
    _, g32b = r32.grads(b, 8, "fp32")  # the same batch, another σ/noise draw
    out["grad_rel_noise"] = float((g32b - g32).norm() / g32.norm())
    for v, r in runs.items():
        lv, gv = r32.grads(b, 7, v)
        out["variants"][v] = {
            "s": float(np.median(r.times[1:])), "loss_rel": abs(lv - l32) / abs(l32),
            "grad_rel": float((gv - g32).norm() / g32.norm()), "last_loss": r.losses[-1],
            "loss_rel_mean": float(np.mean(np.abs(np.subtract(r.losses, r32.losses)) / np.abs(r32.losses)))}
    return out


PROFILE_OPS = {  # profiler op names → row label
    "attention backward (flash SDPA kernel)": ("aten::_scaled_dot_product_flash_attention_for_cpu_backward",),
    "attention forward (flash SDPA kernel)": ("aten::_scaled_dot_product_flash_attention_for_cpu",),
    "math attention: bmm + softmax (fwd + bwd)": ("aten::bmm", "aten::_softmax", "aten::_softmax_backward_data"),
    "convolution backward": ("aten::convolution_backward",),
    "convolution forward (oneDNN)": ("aten::mkldnn_convolution",),
    "copies (incl. autocast casts)": ("aten::copy_",),
}


def profile_step(mode: str, B: int, F: int, s: int, ckpt: Path | None) -> dict[str, dict[str, float]]:
    """Self CPU ms of the main ops in one training step, per precision (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile

    unet, env, _ = make(mode, ckpt)
    out = {}
    for name in VARIANTS:
        r = Run(mode, name, unet, env)
        b = batch_of(mode, B, F, s, 0)
        r.step(b, 1)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            r.step(b, 2)
        ev = {e.key: e.self_cpu_time_total / 1e3 for e in prof.key_averages()}
        row = {label: sum(ev.get(k, 0.0) for k in keys) for label, keys in PROFILE_OPS.items()}
        row["total"] = sum(ev.values())
        out[name] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=12, help="timed steps per precision (after one warm-up step)")
    ap.add_argument("--ckpt", default="/work/ckpt", help="start from the trained forward/inverse/env_encoder "
                    "checkpoints here when present (e.g. `diffren train recover --out DIR`); else a fresh init")
    ap.add_argument("--modes", default="forward,inverse")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", type=int, default=16, help="latent height = width")
    ap.add_argument("--threads", type=int, default=0, help="0: 2 if the other core is idle, else 1")
    ap.add_argument("--no-profile", action="store_true", help="skip the per-op profile of one forward step")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "bf16.md"))
    a = ap.parse_args(argv)
    load = other_load()
    if a.threads:
        threads, why = a.threads, "--threads"
    else:
        threads = 2 if _ncpu() >= 2 and load < 0.5 else 1
        why = f"other processes kept {load:.1f} of {_ncpu()} cores busy"
    torch.set_num_threads(threads)
    print(f"threads: {threads} ({why})", flush=True)
    flags = cpu_flags()
    print(f"CPU: {cpu_model()}; flags: {flags}; torch {torch.__version__}, "
          f"mkldnn bf16 {torch.ops.mkldnn._is_mkldnn_bf16_supported()}", flush=True)
    t0 = time.perf_counter()
    ckpt = Path(a.ckpt) if a.ckpt else None
    res = [check(m, a.steps, a.batch, a.frames, a.size, ckpt) for m in a.modes.split(",")]
    prof = None if a.no_profile else profile_step("forward", a.batch, a.frames, a.size, ckpt)
    wall = time.perf_counter() - t0
    lines = [
        "# bf16 autocast vs fp32: one denoiser training step on this CPU",
        "",
        f"`python experiments/bf16_check.py` ({wall:.0f} s): the real forward (+ env encoder) and inverse UNet configs, "
        f"batch {a.batch} clips × {a.frames} frames of {a.size}×{a.size} latents, random data, Adam; fp32, "
        f"`torch.autocast(\"cpu\", bfloat16)`, and the latter with attention on the math SDPA backend "
        f"(`sdpa_kernel(SDPBackend.MATH)`), from the same weights with the same batches, σ and noise, steps "
        f"interleaved; s/step = median of {a.steps} timed steps after a warm-up step. **{threads} thread(s)** "
        f"({why}; the machine is shared, so timings carry that load's noise).",
        "",
        f"CPU: {cpu_model()}; `grep -o 'avx512[a-z0-9_]*\\|amx[a-z0-9_]*' /proc/cpuinfo | sort -u`: {flags}; "
        f"torch {torch.__version__} (oneDNN bf16: {torch.ops.mkldnn._is_mkldnn_bf16_supported()}).",
        "",
        "| model | precision | s/step | speed-up vs fp32 | loss rel. diff, same weights | grad rel. diff vs fp32 | "
        f"runs' loss rel. diff vs fp32, mean of {a.steps + 1} steps | last loss of the run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in res:
        t32 = r["variants"]["fp32"]["s"]
        for v, x in r["variants"].items():
            lines.append(f"| {r['mode']} | {v} | {x['s']:.2f} | {t32 / x['s']:.2f}× | {x['loss_rel']:.1e} | "
                         f"{x['grad_rel']:.1e} | {x['loss_rel_mean']:.1e} | {x['last_loss']:.4f} |")
    lines += ["", "Models and the gradient-noise reference (‖g_fp32(other σ/noise draw) − g_fp32‖/‖g_fp32‖, "
              "on the same weights and batch: the noise every stochastic gradient has):", "",
              "| model | weights | params | fp32 gradient change, other σ/noise draw |", "|---|---|---|---|"]
    for r in res:
        lines.append(f"| {r['mode']} | {r['weights']} | {r['params_m']:.2f} M | {r['grad_rel_noise']:.2f} |")
    if prof is not None:
        lines += ["", "Where one forward-model step spends its time (torch.profiler, self CPU ms, one step each):", "",
                  "| op | " + " | ".join(f"{v} ms" for v in VARIANTS) + " |", "|---|" + "---|" * len(VARIANTS)]
        for label in list(PROFILE_OPS) + ["total"]:
            lines.append(f"| {label} | " + " | ".join(f"{prof[v][label]:.0f}" for v in VARIANTS) + " |")
    best = {v: min(r["variants"]["fp32"]["s"] / r["variants"][v]["s"] for r in res) for v in VARIANTS if v != "fp32"}
    close = {v: all(r["variants"][v]["grad_rel"] < 0.1 * r["grad_rel_noise"] for r in res) for v in best}
    verdict = "; ".join(f"{v}: {best[v]:.2f}× (the slower of the two models), gradient error "
                        f"{'well below' if close[v] else 'not small next to'} the stochastic-gradient noise"
                        for v in best)
    good = [v for v in best if best[v] >= 1.1 and close[v]]
    lines += ["", f"Measured speed-up vs fp32: {verdict}.", "", "Default: " + (
        f"{good[0]} is ≥ 1.1× faster on both models at a gradient error well below the gradient noise; "
        "a candidate for the CPU default (the trainers still default to `--precision fp32`)." if good else
        "`--precision fp32` stays the default: no bf16 variant is ≥ 1.1× faster on both models here. "
        "`--precision bf16` (on the CPU with math attention) stays an option, meant for CUDA "
        "(scripts/train_cuda.sh).")]
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
