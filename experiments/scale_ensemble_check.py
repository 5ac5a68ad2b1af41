"""A scale test-time ensemble for the det. decomposition, measured 2026-12-20 (not built into the runtime).

The clip's frames (and coverage) are upsampled by SCALE (bilinear), decomposed with the default det. path
(the clip's cameras given, no edge refinement), and the buffers brought back to the clip's size (area
averaging; normals renormalised); scored alone and averaged with the 1× estimate, against the truth:

    python experiments/scale_ensemble_check.py /work/data/tune --scale 2 --max-clips 12 --out results/stage12/scale_ensemble_tune.md
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.eval.evaluate import gbuffer_scores, list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.pipelines.renderer import Renderer

METRICS = ("normal_angular_deg", "albedo_psnr", "albedo_si_psnr", "roughness_rmse", "metallic_rmse", "depth_si_rmse")


def resize(x: np.ndarray, s: float) -> np.ndarray:
    F, H, W, C = x.shape
    size = (int(round(W * s)), int(round(H * s)))
    how = cv2.INTER_LINEAR if s > 1 else cv2.INTER_AREA
    return np.stack([cv2.resize(f, size, interpolation=how).reshape(size[1], size[0], C) for f in x]).astype(np.float32)


def unit(n: np.ndarray, a: np.ndarray) -> np.ndarray:
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6) * a


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("split")
    ap.add_argument("--scale", type=float, default=2.0)
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    r = Renderer(load_bundle(a.bundle, threads=a.threads))
    rows: dict[str, list] = {"1×": [], f"{a.scale:g}×": [], "mean of both": []}
    clips = list_clips(a.split)[:a.max_clips]
    for d in clips:
        c = read_clip(d)
        rgb, alpha = c.buffers["rgb"], c.buffers["alpha"]
        gt = {b: c.buffers[b] for b in GBUFFERS}
        e1 = r.decompose(rgb, det=True, alpha=alpha, cameras=c.cameras, refine="none")
        e2 = r.decompose(resize(rgb, a.scale), det=True, alpha=resize(alpha, a.scale), cameras=c.cameras,
                         refine="none")
        e2 = {b: resize(e2[b], 1 / a.scale) for b in GBUFFERS}
        e2["normal"] = unit(e2["normal"], alpha)
        both = {b: (e1[b] + e2[b]) / 2 for b in GBUFFERS}
        both["normal"] = unit(both["normal"], alpha)
        for name, est in zip(rows, (e1, e2, both)):
            rows[name].append(gbuffer_scores(est, gt, alpha))
    lines = [f"Scale ensemble on `{a.split}`, {len(clips)} clips, det. decomposition without refinement "
             f"(`experiments/scale_ensemble_check.py --scale {a.scale:g}`); means over clips.", "",
             "| estimate | normals ° | albedo PSNR | albedo si-PSNR | roughness RMSE | metallic RMSE | depth si-RMSE |",
             "|---|---|---|---|---|---|---|"]
    for name, v in rows.items():
        m = [float(np.nanmean([x[k] for x in v])) for k in METRICS]
        lines.append(f"| {name} | {m[0]:.2f} | {m[1]:.2f} | {m[2]:.2f} | {m[3]:.4f} | {m[4]:.4f} | {m[5]:.4f} |")
    text = "\n".join(lines) + "\n"
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
