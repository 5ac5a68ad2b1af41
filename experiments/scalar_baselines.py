"""Roughness and metallic RMSE of the default (det.) decomposition against the baselines that know
nothing about the image: the constant 0 and the best constant (the split's mean of the truth, an
oracle). An RMSE is only a result where it beats them (issue 12: roughness ≤ 0.10, metallic ≤ 0.08).

Per clip: the fraction of covered pixels that are metal (truth > 0.5), and each estimate's RMSE and
mean; then the means over clips (as `diffren eval` averages them).

    python experiments/scalar_baselines.py /work/data/eval [--bundle DIR] [--clips 8] [--out results/scalar_baselines.md]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import list_clips
from diffren.runtime.io.formats import read_clip
from diffren.runtime.pipelines.renderer import Renderer

BUFFERS = ("roughness", "metallic")


def _rmse(a: np.ndarray, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("split")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--out", default="results/scalar_baselines.md")
    a = ap.parse_args()
    r = Renderer(load_bundle(a.bundle, threads=2))
    clips = []
    for p in list_clips(a.split)[:a.clips]:
        c = read_clip(p, load_env=False)
        cov = c.buffers["alpha"][..., 0] > 0.5
        est = r.decompose(c.buffers["rgb"], BUFFERS, det=True)
        clips.append({"clip": p.name, "metal_fraction": float(np.mean(c.buffers["metallic"][..., 0][cov] > 0.5)),
                      **{b: (c.buffers[b][..., 0][cov], np.asarray(est[b])[..., 0][cov]) for b in BUFFERS}})
    rows, table = [], []
    for b in BUFFERS:
        split_mean = float(np.mean(np.concatenate([x[b][0] for x in clips])))
        scores = {"estimate": [_rmse(x[b][1], x[b][0]) for x in clips],
                  "constant 0": [_rmse(0.0, x[b][0]) for x in clips],
                  f"constant {split_mean:.3f} (the split's mean of the truth)": [_rmse(split_mean, x[b][0]) for x in clips]}
        for name, v in scores.items():
            table.append(f"| {b} | {name} | {np.mean(v):.3f} |")
    for x in clips:
        rows.append({"clip": x["clip"], "metal_fraction": round(x["metal_fraction"], 3),
                     **{f"{b}_{k}": round(float(np.mean(x[b][i])), 3) for b in BUFFERS for i, k in ((0, "truth_mean"),
                                                                                                    (1, "est_mean"))},
                     **{f"{b}_rmse": round(_rmse(x[b][1], x[b][0]), 3) for b in BUFFERS}})
    lines = ["# Roughness and metallic against constant baselines", "",
             f"`python experiments/scalar_baselines.py {a.split} --clips {a.clips}` (bundle: {a.bundle or 'shipped'}; the "
             f"default det. decomposition; RMSE over covered pixels, mean over clips). CPU: {isa_summary()}.", "",
             "| buffer | predictor | RMSE ↓ |", "|---|---|---|", *table, "", "Per clip:", "", "```",
             *[json.dumps(x) for x in rows], "```", ""]
    Path(a.out).write_text("\n".join(lines))
    print("\n".join(lines[4:6 + len(table)]))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
