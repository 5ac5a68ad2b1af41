"""Wall time of the forward quality tiers against `--quality preview`, interleaved (issue 11: `fast`
within 2× the preview's time, hints included).

For every clip of a split and every round, renders it from its ground-truth G-buffers with the
classic preview and with each tier, one right after the other, so that load on the machine hits
both alike; reports per tier the median seconds per clip and the median of the per-(clip, round)
ratios tier / preview, with the stage times of the tiers (the hints run on a worker thread beside
the encoders and the denoiser, so stage times overlap and need not add up to the wall time).

    python experiments/tier_timing.py /work/data/eval [--bundle DIR] [--threads 2] [--rounds 3] [--max-clips N]
        [--tiers fast,balanced] [--out results/stage7/tier_timing.md]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.shading.hints import preview_render
from diffren.runtime.pipelines.renderer import Renderer, quality_preset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("split")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime and shadow-march threads (default: all cores)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--tiers", default="fast,balanced")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle, threads=a.threads)
    r = Renderer(bundle)
    tiers = [t for t in a.tiers.split(",") if t]
    clips = [read_clip(p) for p in list_clips(a.split)[: a.max_clips or None]]
    secs: dict[str, list] = {"preview": [], **{t: [] for t in tiers}}
    ratios: dict[str, list] = {t: [] for t in tiers}
    stages: dict[str, dict] = {t: {} for t in tiers}
    for rnd in range(a.rounds + 1):  # round 0 warms the sessions and the env-map caches, not counted
        for c in clips:
            gb = {b: c.buffers[b] for b in (*GBUFFERS, "alpha")}
            t0 = time.perf_counter()
            preview_render(gb, c.env, c.cameras, c.env_to_world, threads=bundle.threads)
            tp = time.perf_counter() - t0
            if rnd:
                secs["preview"].append(tp)
            for name in tiers:
                tier = quality_preset(name)
                r.reset_timings()
                t0 = time.perf_counter()
                r.render(gb, c.env, c.cameras, c.env_to_world, tier.steps, tier.sampler, 0, hint_quality=tier.hints)
                tt = time.perf_counter() - t0
                if rnd:
                    secs[name].append(tt)
                    ratios[name].append(tt / tp)
                    for s, v in r.timings:
                        stages[name].setdefault(s, []).append(v)
    lines = [f"Split `{a.split}`, {len(clips)} clips × {a.rounds} rounds (after one warm-up round), interleaved per clip; "
             f"CPU {isa_summary()}, {bundle.threads} thread(s).", "",
             "| tier | s / clip (median) | × preview (median of per-clip ratios) |", "|---|---|---|",
             f"| preview | {np.median(secs['preview']):.3f} | 1 |"]
    for t in tiers:
        lines.append(f"| {t} | {np.median(secs[t]):.3f} | {np.median(ratios[t]):.2f} |")
    for t in tiers:
        lines += ["", f"Stages of `{t}` (median s per clip; the radiance hints overlap the encoders and sampling):", "",
                  "| stage | s |", "|---|---|"]
        lines += [f"| {s} | {np.median(v) * len(v) / len(secs[t]):.3f} |" for s, v in stages[t].items()]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
