"""Forward PSNR against the visibility hint's sampling (runtime/hints.py HintQuality): renders
every clip of a split from its ground-truth G-buffers with the shipped bundle's guided decoder at
Euler × steps, once per configuration — (lights, march steps), optionally prefixed by its own
Euler step count as ``S@LxM`` — and prints per-clip and mean tone-mapped PSNR with the median time
per clip. The quality tiers of runtime/pipelines/renderer.py QUALITY_PRESETS were chosen from its
output (results/hint_quality.md).

    python experiments/hint_quality_grid.py /work/data/eval [--bundle DIR] [--steps 2] [--max-clips N] [--configs 12x12,4@16x24,...]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import image_scores, list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.shading.hints import parse_hint_quality
from diffren.runtime.pipelines.renderer import Renderer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("split")
    ap.add_argument("--bundle", default=None, help="bundle directory (default: the shipped one)")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--configs", default="12x12,12x24,24x24,24x48,48x48,96x48")
    a = ap.parse_args()
    cfgs = []
    for c in a.configs.split(","):
        steps, _, q = c.rpartition("@")
        cfgs.append((int(steps) if steps else a.steps, parse_hint_quality(q)))
    r = Renderer(load_bundle(a.bundle, threads=a.threads), frame_decoder="guided")
    res: dict = {c: [] for c in cfgs}
    secs: dict = {c: [] for c in cfgs}
    for p in list_clips(a.split)[: a.max_clips or None]:
        c = read_clip(p)
        gba = dict({b: c.buffers[b] for b in GBUFFERS}, alpha=c.buffers["alpha"])
        for cfg in cfgs:
            t0 = time.perf_counter()
            out = r.render(gba, c.env, c.cameras, c.env_to_world, cfg[0], "euler", 0,
                           hint_quality=cfg[1])
            secs[cfg].append(time.perf_counter() - t0)
            res[cfg].append(image_scores(out, c.buffers["rgb"], c.buffers["alpha"])["psnr"])
        print(p.name, {f"{n}@{q.lights}x{q.steps}": round(v[-1], 2) for (n, q), v in res.items()}, flush=True)
    print(f"CPU {isa_summary()}; {a.threads} thread(s); {len(next(iter(res.values())))} clips")
    print("| Euler steps | lights x march steps | PSNR dB | s / clip (median) |\n|---|---|---|---|")
    for (n, q), v in res.items():
        print(f"| {n} | {q.lights} x {q.steps} | {np.mean(v):.3f} | {np.median(secs[(n, q)]):.2f} |")


if __name__ == "__main__":
    main()
