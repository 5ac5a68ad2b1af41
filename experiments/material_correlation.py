"""Do the det. estimate's roughness and metallic carry information? Per split, from a material cache
(``diffren train material-cache``: the shipped networks' estimate and the truth of every clip), over
covered pixels: the estimate's and the truth's means, their per-pixel correlation, the slope of the
least-squares fit truth ≈ a + b·estimate, and the mean over clips of the RMSE (Table 3's aggregation)
of the estimate, of the split's own mean as a constant and of 0.

    python experiments/material_correlation.py held-out=/work/mcache_eval tuning=/work/mcache_tune \
        [--out results/stage13/material_correlation.md]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def load(d: str) -> list[dict]:
    clips = []
    for f in sorted(Path(d).glob("clip_*.npz")):
        z = np.load(f)
        m = np.asarray(z["alpha"][..., 0], np.float32) > 0.5
        clips.append({b: (np.asarray(z[f"est_{b}"][..., 0], np.float32)[m], np.asarray(z[f"gt_{b}"][..., 0], np.float32)[m])
                      for b in ("roughness", "metallic")})
    return clips


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("caches", nargs="+", help="SPLIT=DIR")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    lines = ["| split (clips) | buffer | truth mean | estimate mean | correlation | slope b | RMSE: estimate | "
             "the split's mean | 0 |", "|---|---|---|---|---|---|---|---|---|"]
    for spec in a.caches:
        split, d = spec.split("=", 1)
        clips = load(d)
        for b in ("roughness", "metallic"):
            e = np.concatenate([c[b][0] for c in clips])
            t = np.concatenate([c[b][1] for c in clips])
            cov = np.cov(e, t)
            mu = float(t.mean())

            def clip_rmse(fn) -> float:
                return float(np.mean([np.sqrt(np.mean((fn(c[b][0]) - c[b][1]) ** 2)) for c in clips]))

            lines.append(f"| {split} ({len(clips)}) | {b} | {mu:.3f} | {e.mean():.3f} | {np.corrcoef(e, t)[0, 1]:+.3f} | "
                         f"{cov[0, 1] / cov[0, 0]:+.3f} | {clip_rmse(lambda x: x):.4f} | {clip_rmse(lambda x: 0 * x + mu):.4f} | "
                         f"{clip_rmse(lambda x: 0 * x):.4f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
