"""The det. decomposition's test-time options, measured: the mirror ensemble (runtime/ensemble.py)
and the edge refinement (runtime/refine.py), quality per buffer and wall time per clip, on a split.

    python experiments/ensemble_check.py /work/data/eval [--bundle DIR] [--max-clips 8] [--threads 2] \
        [--variants none/none,none/edges,mirror/edges] [--out results/stage10/ensemble.md]

A variant is ENSEMBLE/REFINE (decompose's ``ensemble`` and ``refine``). Quality: `diffren eval`'s
Table 3 protocol (runtime/evaluate.py gbuffer_scores, surface pixels, the true coverage given, cameras
known). Time: median over clips of each decomposition's wall time, the variants run one after the
other on the same clip, after one warm-up clip; the CPU is named in the table.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import gbuffer_scores, list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.pipelines.renderer import Renderer

COLS = (("albedo_psnr", "albedo PSNR", "{:.2f} dB"), ("albedo_si_psnr", "si-PSNR", "{:.2f} dB"),
        ("normal_angular_deg", "normals", "{:.2f}°"), ("roughness_rmse", "roughness", "{:.3f}"),
        ("metallic_rmse", "metallic", "{:.3f}"), ("depth_si_rmse", "depth si-RMSE", "{:.3f}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("split")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--max-clips", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default="none/none,none/edges,mirror/edges",
                    help="ENSEMBLE/REFINE pairs, comma-separated")
    ap.add_argument("--out", default="results/stage10/ensemble.md")
    a = ap.parse_args()
    variants = {}
    for v in a.variants.split(","):
        ens, _, ref = v.strip().partition("/")
        variants[v.strip()] = {"ensemble": ens, "refine": ref or "edges"}
    bundle = load_bundle(a.bundle, threads=a.threads) if a.bundle else load_bundle(threads=a.threads)
    r = Renderer(bundle)
    clips = list_clips(a.split)[:a.max_clips]
    scores = {m: [] for m in variants}
    times = {m: [] for m in scores}
    for i, path in enumerate(clips):
        c = read_clip(path)
        gt = {b: c.buffers[b] for b in GBUFFERS}
        if i == 0:  # warm-up: sessions, arenas
            r.decompose(c.buffers["rgb"], GBUFFERS, det=True, alpha=c.buffers["alpha"], cameras=c.cameras)
        for m in scores:
            t = time.perf_counter()
            est = r.decompose(c.buffers["rgb"], GBUFFERS, det=True, alpha=c.buffers["alpha"], cameras=c.cameras,
                              **variants[m])
            times[m].append(time.perf_counter() - t)
            scores[m].append(gbuffer_scores(est, gt, c.buffers["alpha"]))
    mean = {m: {k: float(np.nanmean([s[k] for s in v])) for k in v[0]} for m, v in scores.items()}
    lines = ["# Det. decomposition: test-time ensemble / edge refinement (experiments/ensemble_check.py)", "",
             f"Split `{a.split}`, {len(clips)} clips, bundle `{bundle.path}`; CPU {isa_summary()}, "
             f"{a.threads} threads. Table 3 protocol; s / clip = median wall time.", "",
             "| ensemble / refine | " + " | ".join(c[1] for c in COLS) + " | s / clip |",
             "|---|" + "---|" * (len(COLS) + 1)]
    for m in scores:
        lines.append(f"| {m} | " + " | ".join(f.format(mean[m][k]) for k, _, f in COLS)
                     + f" | {np.median(times[m]):.3f} |")
    text = "\n".join(lines) + "\n"
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    Path(a.out).with_suffix(".json").write_text(json.dumps({"mean": mean, "seconds": times, "clips": len(clips),
                                                             "cpu": isa_summary(), "threads": a.threads}, indent=1))
    print(text)


if __name__ == "__main__":
    main()
