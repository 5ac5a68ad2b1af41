"""Summarise the training runs behind a bundle: loss start → end per model, steps, s/step,
seed and command, from CKPT/NAME.log.csv and CKPT/NAME.json. Prints Markdown.

    python scripts/training_summary.py /work/ckpt > runtime/assets/bundle/TRAINING.md
"""
import csv
import json
import sys
from pathlib import Path


def summary(ckpt: Path, name: str) -> str | None:
    log, meta = ckpt / f"{name}.log.csv", ckpt / f"{name}.json"
    if not (log.is_file() and meta.is_file()):
        return None
    rows = list(csv.DictReader(log.open()))
    m = json.loads(meta.read_text())
    extra = m.get("extra", m)
    k = max(1, min(20, len(rows) // 10))
    start = sum(float(r["loss"]) for r in rows[:k]) / k
    end = sum(float(r["loss"]) for r in rows[-k:]) / k
    sps = sorted(float(r["sec_per_step"]) for r in rows)[len(rows) // 2]
    cmd = extra.get("command", "")
    if isinstance(cmd, list):
        cmd = " ".join(cmd)
    return (f"| {name} | {extra.get('step', rows[-1]['step'])} | {start:.4g} → {end:.4g} | {sps:.2f} | "
            f"{extra.get('seed', '')} | `{cmd}` |")


def main(argv):
    ckpt = Path(argv[1])
    print("| checkpoint | steps | loss (mean of first → last 10 % of logged steps) | s/step (median) | seed | command |")
    print("|---|---|---|---|---|---|")
    for name in ("vae", "vae_tiny", "gbuffer_decoder", "inverse", "forward", "inverse_det"):
        line = summary(ckpt, name)
        if line:
            print(line)
    gb = ckpt / "gbuffer_decoder.eval.json"
    if gb.is_file():
        e = json.loads(gb.read_text())
        print()
        print(f"G-buffer decoder ({gb.name}: {e.get('eval_data')}, {len(e.get('clips', []))} clips), PSNR dB per "
              "buffer on the full VAE's latents of the true buffers — joint decoder with all five / with the buffer "
              "alone / the tiny VAE's decoder per buffer:")
        print()
        print("| buffer | joint | alone | tiny VAE | frames |")
        print("|---|---|---|---|---|")
        for k, v in e.get("psnr", {}).items():
            print(f"| {k} | {v['joint']:.2f} | {v['alone']:.2f} | {v.get('tiny', float('nan')):.2f} | {v['frames']} |")
    for ev in sorted(ckpt.glob("vae*.eval.json")):
        e = json.loads(ev.read_text())
        rows = e.get("psnr", {})
        if any(isinstance(v, dict) and "tiny" in v for v in rows.values()):  # vae_tiny.eval.json
            print()
            print(f"Tiny VAE ({ev.name}: {e.get('eval_data')}, {len(e.get('clips', []))} clips), PSNR dB per kind — "
                  "full VAE / tiny decoder on full latents / tiny round trip:")
            print()
            print("| kind | full | tiny decoder | tiny | latent RMSE (scaled) |")
            print("|---|---|---|---|---|")
            for k, v in rows.items():
                print(f"| {k} | {v['full']:.2f} | {v['tiny_decoder']:.2f} | {v['tiny']:.2f} | {v['latent_rmse']:.3f} |")
            continue
        psnr = {k: (v["psnr"] if isinstance(v, dict) else v) for k, v in rows.items()}
        n = {v.get("images") for v in e.get("psnr", {}).values() if isinstance(v, dict)}
        print()
        print(f"VAE reconstruction PSNR ({ev.name}: {e.get('eval_data')}, {len(e.get('clips', []))} clips, "
              f"{'/'.join(str(x) for x in sorted(n))} images per kind), dB: " +
              ", ".join(f"{k} {v:.1f}" for k, v in psnr.items()))


if __name__ == "__main__":
    main(sys.argv)
