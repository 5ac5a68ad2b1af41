"""Where the default (det.) decomposition's normal error lies (issue 12: normals ≤ 8°).

Splits the covered pixels of every clip into three regions from the *ground-truth* normals:

* ``edge``     — within 2 px of a normal discontinuity (> 20° between neighbours): outlines;
* ``floor``    — the frame's dominant orientation (the most common ground-truth normal, within
  2°; in the synth scenes, the ground plane), edges excluded;
* ``interior`` — the rest (object surfaces).

and reports each region's mean angular error and its share of the total error. For the floor it
also splits the error into a **bias** (the angle between the mean estimated normal and the true
one: a wrong plane orientation, i.e. camera pitch) and a **spread** (the mean angle of the
estimates to their own mean: noise and shading leaking into the normals).

    python experiments/normal_error_regions.py /work/data/eval [--bundle DIR] [--clips 8] [--refine edges|none] \
        [--out results/normal_errors.md]

``--refine``: decompose's edge refinement (runtime/refine.py; the default ``edges``), to see which
region it changes. The clip's cameras are not given (as for footage: no level-floor stage).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import list_clips
from diffren.runtime.io.formats import read_clip
from diffren.runtime.pipelines.renderer import Renderer
from diffren.runtime.stages.refine import REFINES

EDGE_DEG, EDGE_PX, FLOOR_DEG = 20.0, 2, 2.0


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-8)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def regions(gt: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(edge, floor, floor normal per frame) of unit ground-truth normals ``[F, H, W, 3]``."""
    F = gt.shape[0]
    jump = np.zeros(cov.shape, bool)
    dx, dy = _angle(gt[:, :, 1:], gt[:, :, :-1]) > EDGE_DEG, _angle(gt[:, 1:], gt[:, :-1]) > EDGE_DEG
    jump[:, :, 1:] |= dx
    jump[:, :, :-1] |= dx
    jump[:, 1:] |= dy
    jump[:, :-1] |= dy
    k = np.ones((2 * EDGE_PX + 1,) * 2, np.uint8)
    edge = np.stack([cv2.dilate(j.astype(np.uint8), k) > 0 for j in jump]) & cov
    floor = np.zeros_like(cov)
    normals = np.zeros((F, 3))
    for f in range(F):
        q = np.round(gt[f][cov[f]] * 20) / 20
        if not len(q):
            continue
        vals, cnt = np.unique(q, axis=0, return_counts=True)
        normals[f] = _unit(vals[cnt.argmax()])
        floor[f] = cov[f] & ~edge[f] & (_angle(gt[f], normals[f]) < FLOOR_DEG)
    return edge, floor, normals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("split")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--refine", choices=REFINES, default="edges")
    ap.add_argument("--out", default="results/normal_errors.md")
    a = ap.parse_args()
    r = Renderer(load_bundle(a.bundle, threads=2))
    acc = {k: [0.0, 0] for k in ("edge", "interior", "floor", "all")}
    bias, spread, rows = [], [], []
    for p in list_clips(a.split)[:a.clips]:
        c = read_clip(p, load_env=False)
        est = _unit(np.asarray(r.decompose(c.buffers["rgb"], ("normal",), det=True, refine=a.refine)["normal"], np.float64))
        gt = _unit(np.asarray(c.buffers["normal"], np.float64))
        cov = c.buffers["alpha"][..., 0] > 0.5
        ang = _angle(est, gt)
        edge, floor, fn = regions(gt, cov)
        masks = {"edge": edge, "floor": floor, "interior": cov & ~edge & ~floor, "all": cov}
        for k, m in masks.items():
            acc[k][0] += float(ang[m].sum())
            acc[k][1] += int(m.sum())
        b, s = [], []
        for f in range(len(gt)):
            if floor[f].sum() < 50:
                continue
            mean = _unit(est[f][floor[f]].mean(0))
            b.append(float(_angle(mean, fn[f])))
            s.append(float(_angle(est[f][floor[f]], mean).mean()))
        bias += b
        spread += s
        row = {"clip": p.name, **{k: round(float(ang[m].mean()), 1) if m.any() else None for k, m in masks.items()},
               "floor_bias": round(float(np.mean(b)), 1) if b else None,
               "floor_true_pitch_z": round(float(fn[:, 2].mean()), 2)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    total = acc["all"][0]
    lines = [
        "# Where the normal error lies",
        "",
        f"`python experiments/normal_error_regions.py {a.split} --clips {a.clips}` (bundle: "
        f"{a.bundle or 'shipped'}; the det. decomposition, refine {a.refine}). CPU: {isa_summary()}.",
        f"Regions from the ground-truth normals: edge = within {EDGE_PX} px of a > {EDGE_DEG:.0f}° discontinuity; "
        f"floor = the frame's dominant orientation (within {FLOOR_DEG:.0f}°); interior = the rest.",
        "",
        "| region | share of covered pixels | mean angular error | share of the total error |",
        "|---|---|---|---|",
    ]
    for k in ("edge", "interior", "floor", "all"):
        s, n = acc[k]
        lines.append(f"| {k} | {n / max(1, acc['all'][1]):.2f} | {s / max(1, n):.2f}° | {s / max(total, 1e-9):.2f} |")
    lines += ["", f"Floor: orientation bias (mean estimate vs truth) {np.mean(bias):.1f}°, spread around the "
              f"estimate's own mean {np.mean(spread):.1f}° ({len(bias)} frames).", "",
              "Per clip (`floor_true_pitch_z`: the true floor normal's z in camera space, i.e. sin of the camera's "
              "pitch; an estimate that ignores it has a bias that grows with its distance from the training mean):",
              "", "```"] + [json.dumps(x) for x in rows] + ["```", ""]
    Path(a.out).write_text("\n".join(lines))
    print("\n".join(lines[6:12]))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
