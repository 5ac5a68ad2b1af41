"""Temporal flicker of the default (det.) decomposition on the static-camera clips of a split
(synth kind "objects": fixed camera, rotating env map), against the truth's (issue 12's target:
the estimate's ≤ 1.5× the truth's). Flicker = mean |frame-to-frame change| of the sRGB albedo over
pixels covered in both frames (runtime/evaluate.py gbuffer_scores).

    python experiments/static_flicker.py /work/data/eval
"""
from __future__ import annotations

import sys

import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.eval.evaluate import gbuffer_scores, list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.pipelines.renderer import Renderer


def main(split: str) -> None:
    r = Renderer(load_bundle(threads=2))
    rows = []
    for p in list_clips(split):
        c = read_clip(p)
        if (c.meta.get("synth") or {}).get("kind") != "objects":
            continue
        cams = np.stack([cam.cam_to_world for cam in c.cameras])
        if not np.allclose(cams, cams[0]):
            continue
        est = r.decompose(c.buffers["rgb"], GBUFFERS, det=True, alpha=c.buffers["alpha"], cameras=c.cameras)
        sc = gbuffer_scores(est, {b: c.buffers[b] for b in GBUFFERS}, c.buffers["alpha"])
        rows.append((p.name, sc["albedo_flicker"], sc["albedo_flicker_gt"]))
        print(f"{p.name}: estimate {rows[-1][1]:.4f}, truth {rows[-1][2]:.4f}", flush=True)
    if not rows:
        raise SystemExit(f"{split}: no static-camera (objects) clips")
    e, t = float(np.mean([x[1] for x in rows])), float(np.mean([x[2] for x in rows]))
    print(f"{len(rows)} static-camera clips: estimate {e:.4f}, truth {t:.4f}, ratio {e / t:.2f}")


if __name__ == "__main__":
    main(sys.argv[1])
