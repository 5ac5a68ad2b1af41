"""How well the det. inverse chain fits the clips it was trained on, against clips it never saw.

The chain (train/e2e_inverse.py E2EChain: RGB condition → det. UNet → joint decoder → guided
G-buffer decoder, the torch modules of a checkpoint directory) is scored with the E2E trainer's
held-out report (whole clips, the cached normalised frames and true codes) on guided-gbuffer caches:
a sample of the training cache and each further cache given (the held-out split, the tuning split).
A chain that is poor on its own training clips underfits (capacity, inputs); one that is good there
and poor elsewhere memorises.

    python experiments/fit_gap.py --ckpt DIR [--ckpt DIR …] --train-cache /work/ggcache --train-clips 0:400:25 \
        --cache "clips 600+=/work/ggcache@600::24" --cache held-out=/work/ggcache_eval \
        --cache tuning=/work/ggcache_tune --bundle /work/bundle_cache \
        [--out results/stage8/fit_gap.md]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.train.checkpoint import load_checkpoint
from diffren.train.e2e_inverse import E2EChain, E2EClips, evaluate

METRICS = (("albedo_psnr", "albedo PSNR", "{:.2f} dB"), ("albedo_si_psnr", "si-PSNR", "{:.2f} dB"),
           ("normal_angular_deg", "normals", "{:.2f}°"), ("roughness_rmse", "roughness", "{:.3f}"),
           ("metallic_rmse", "metallic", "{:.3f}"))


def chain_of(ckpt: Path, joint_ckpt: Path | None, sigma_det: float) -> E2EChain:
    """The chain of ``ckpt``; its joint decoder from ``joint_ckpt`` where given (E2E leaves it frozen)."""
    unet = load_checkpoint(ckpt, "inverse_det")[0]
    guided = load_checkpoint(ckpt, "guided_gbuffer_decoder")[0]
    joint = load_checkpoint(joint_ckpt or ckpt, "gbuffer_decoder")[0]
    return E2EChain(unet, joint, guided, sigma_det).eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", action="append", required=True, help="checkpoint dir (inverse_det, guided_gbuffer_decoder)")
    ap.add_argument("--joint-ckpt", default=None, help="where gbuffer_decoder is (default: each --ckpt)")
    ap.add_argument("--train-cache", required=True)
    ap.add_argument("--train-clips", default="0:400:25", help="START:STOP:STEP of the training cache's clip files")
    ap.add_argument("--cache", action="append", default=[],
                    help="NAME=DIR[@START:STOP:STEP] of a cache (or a slice of its clip files) to score")
    ap.add_argument("--bundle", required=True, help="the bundle whose RGB encoder makes the condition")
    ap.add_argument("--out", default="results/stage8/fit_gap.md")
    a = ap.parse_args()
    torch.set_num_threads(1)
    sigma_det = load_bundle(a.bundle).sigma_det
    start, stop, step = (int(x) for x in a.train_clips.split(":"))
    sets = {f"training clips {start}–{stop - 1}, every {step}th": sorted(Path(a.train_cache).glob("clip_*.npz"))[start:stop:step]}
    for spec in a.cache:  # NAME=DIR or NAME=DIR@START:STOP:STEP
        name, d = spec.split("=", 1)
        d, _, sl = d.partition("@")
        files = sorted(Path(d).glob("clip_*.npz"))
        sets[name] = files[slice(*(int(x) if x else None for x in sl.split(":")))] if sl else files
    clips = {k: E2EClips(v, a.bundle, 1, False) for k, v in sets.items()}
    lines = ["# Fit on training clips against unseen clips (experiments/fit_gap.py)", "",
             f"CPU: {isa_summary()}. Torch chain of each checkpoint, whole clips, the E2E trainer's report.", "",
             "| checkpoint | clips | n | " + " | ".join(m[1] for m in METRICS) + " |",
             "|---|---|---|" + "---|" * len(METRICS)]
    raw = {}
    for ck in a.ckpt:
        chain = chain_of(Path(ck), Path(a.joint_ckpt) if a.joint_ckpt else None, sigma_det)
        for name, c in clips.items():
            c.pixel = bool(chain.denoiser.net.config.pixel_channels)  # a det. UNet with a patch stem reads the frames
            r = evaluate(chain, c)["guided"]
            raw[f"{ck} | {name}"] = r
            lines.append(f"| {ck} | {name} | {len(sets[name])} | " + " | ".join(f.format(r[k]) for k, _, f in METRICS) + " |")
    text = "\n".join(lines) + "\n"
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    Path(a.out).with_suffix(".json").write_text(json.dumps(raw, indent=1))
    print(text)


if __name__ == "__main__":
    main()
