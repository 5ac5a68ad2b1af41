"""What limits `relight`: the default decomposition with one buffer (or several) swapped for the truth.

    python experiments/relight_oracle.py /work/data/v3_tune --out results/relight_oracle.md

Each clip of SPLIT (with its path-traced relit twin, ``diffren synth … --relit``) is decomposed once as `relight`
runs it (det., the default estimator and post-stages, the clip's cameras); then the relighting of
train/inverse_campaign.py ``RelightScorer`` (the albedo gain from the clip's own light, the `fast` tier) is
scored with the estimate as it is and with each variant. The gain of a variant is its PSNR minus the
estimate's, clip by clip, reported with the standard error of that mean. The truth enters where the
estimated coverage is, as the estimate does, except in the variants that take the true coverage (``alpha``:
the surface pixels of the clip, where the truth's other buffers are defined; the estimate's buffers fill the
pixels it newly covers); the true depth is rescaled to the estimate's per-frame median (the estimate's depth is
relative).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: variant → the buffers it takes from the truth, or how it changes the estimate.
VARIANTS = {
    "albedo": ("truth", ("albedo",)),
    "normal": ("truth", ("normal",)),
    "depth": ("truth", ("depth",)),
    "roughness": ("truth", ("roughness",)),
    "metallic": ("truth", ("metallic",)),
    "albedo + normal": ("truth", ("albedo", "normal")),
    "all five": ("truth", ("albedo", "normal", "depth", "roughness", "metallic")),
    "coverage": ("truth", ("alpha",)),
    "normal + coverage": ("truth", ("normal", "alpha")),
    "all five + coverage": ("truth", ("albedo", "normal", "depth", "roughness", "metallic", "alpha")),
    "metallic 0": ("zero", ("metallic",)),
    "roughness: its clip mean": ("mean", ("roughness",)),
}


def variant(pred: dict, truth: dict, how: str, names: tuple) -> dict:
    p = dict(pred)
    cov = pred["alpha"][..., 0] > 0.5
    for b in names:
        if how == "zero":
            p[b] = np.zeros_like(pred[b])
        elif how == "mean":
            p[b] = np.full_like(pred[b], float(pred[b][cov].mean()) if cov.any() else 0.5)
        elif b == "alpha":
            p[b] = truth["cov"][..., None].astype(np.float32)
        elif b == "depth":
            t, e = truth["depth"], pred["depth"]
            s = np.array([np.median(e[f][cov[f]]) / max(np.median(t[f][cov[f]]), 1e-6) if cov[f].any() else 1.0
                          for f in range(len(t))], np.float32)
            p[b] = t * s[:, None, None, None]
        else:
            p[b] = truth[b]
    return p


def main(argv=None) -> int:
    from diffren.runtime.cpu import isa_summary
    from diffren.runtime.io.formats import read_clip
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.train.inverse_campaign import ClipPool, RelightScorer, _now, targets, unpremultiplied

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("split", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--max-clips", type=int, default=10 ** 6)
    ap.add_argument("--variants", default=None, help="comma-separated names of VARIANTS to score (default: all)")
    a = ap.parse_args(argv)
    variants = {k: VARIANTS[k] for k in (a.variants.split(",") if a.variants else VARIANTS)}
    pool = ClipPool(Path("/tmp/diffren_estimator_compare") / f"cache_{a.split.name}")
    pool.refresh(a.split, a.max_clips)
    renderer = Renderer(load_bundle(a.bundle, threads=1))
    score = RelightScorer(a.split, a.bundle, 1)
    rows: dict[str, list[float]] = {"estimate": [], **{k: [] for k in variants}}
    names = []
    for c in pool.clips:
        if not (a.split / f"{c['name']}.relit").is_dir():
            continue
        clip = read_clip(a.split / str(c["name"]))
        pred = unpremultiplied(renderer.decompose(clip.buffers["rgb"], det=True, cameras=clip.cameras))
        truth = targets(c)
        rows["estimate"].append(score(str(c["name"]), pred))
        for k, (how, bufs) in variants.items():
            rows[k].append(score(str(c["name"]), variant(pred, truth, how, bufs)))
        names.append(str(c["name"]))
        print(c["name"], {k: round(v[-1], 2) for k, v in rows.items()}, flush=True)
    base = np.array(rows["estimate"])
    lines = [f"# What limits `relight`: one buffer swapped for the truth ({_now()[:10]})", "",
             f"`python experiments/relight_oracle.py {a.split}" + (f" --variants '{a.variants}'" if a.variants else "")
             + f" --out {a.out}` — {len(base)} clips, the shipped bundle's "
             f"default decomposition (det., the clip's cameras), relit as `relight` runs (albedo gain from the "
             f"clip's light, `fast` tier) against the path-traced twins; CPU {isa_summary()}, one thread.", "",
             "| buffers | relight PSNR dB | gain over the estimate dB (± s.e.) |", "|---|---|---|",
             f"| the estimate | {base.mean():.2f} | – |"]
    for k in variants:
        v = np.array(rows[k])
        d = v - base
        named = " + ".join(b if b != "alpha" else "coverage" for b in VARIANTS[k][1])
        what = {"truth": "true " + named}.get(VARIANTS[k][0], k)
        lines.append(f"| {what} | {v.mean():.2f} | {d.mean():+.2f} ± {d.std(ddof=1) / np.sqrt(len(d)):.2f} |")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text("\n".join(lines) + "\n")
    a.out.with_suffix(".json").write_text(json.dumps({"clips": names, **rows}, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
