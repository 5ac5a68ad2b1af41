"""What the level floor's plane-depth step (runtime/ground.py FloorPlaneDepth) does to the default
decomposition's depth.

For every clip of a split: the det. decomposition (normals and depth, the static-scene stage off)
with the level floor's plane step off and at each ``--min-corr``; depth scored as Table 3 does
(runtime/evaluate.py gbuffer_scores: scale/shift-invariant RMSE over covered pixels, divided by the
true depth range).

    python experiments/floor_plane_check.py SPLIT [SPLIT …] [--bundle DIR] [--min-corr 0.5,0.7,0.85]
        [--out results/stage8/floor_plane.md]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import gbuffer_scores, list_clips
from diffren.runtime.io.formats import read_clip
from diffren.runtime.stages.ground import FloorPlaneDepth
from diffren.runtime.pipelines.renderer import Renderer


def check(r: Renderer, split, min_corrs: list[float]) -> dict[str, list[float]]:
    """Per clip depth si-RMSE: "off" (the level floor without its plane step: a threshold no
    correlation reaches) and one entry per ``min_corr``, each the decomposition as `diffren
    decompose` runs it with that FloorPlaneDepth in the stage."""
    variants = {"off": np.inf, **{f"min_corr {c:g}": c for c in min_corrs}}
    res: dict[str, list[float]] = {k: [] for k in variants}
    for d in list_clips(split):
        c = read_clip(d, load_env=False)
        a = c.buffers["alpha"]
        for name, mc in variants.items():
            r.decomposer.plane = FloorPlaneDepth(min_corr=mc)
            est = r.decompose(c.buffers["rgb"], ("normal", "depth"), det=True, alpha=a, cameras=c.cameras,
                              level_floor="auto", static_scene="off")
            res[name].append(gbuffer_scores({"depth": est["depth"]}, {"depth": c.buffers["depth"]}, a)["depth_si_rmse"])
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("splits", nargs="+")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--min-corr", default="0.5,0.7,0.85")
    ap.add_argument("--out", default="results/stage8/floor_plane.md")
    a = ap.parse_args()
    r = Renderer(load_bundle(a.bundle))
    corrs = [float(x) for x in a.min_corr.split(",")]
    lines = ["# Level floor, plane depth (experiments/floor_plane_check.py)", "",
             f"CPU: {isa_summary()}. Det. decomposition, static-scene stage off; depth si-RMSE (Table 3's metric).", "",
             "| split | clips | variant | depth si-RMSE ↓ | clips worse | largest loss |", "|---|---|---|---|---|---|"]
    for split in a.splits:
        res = check(r, split, corrs)
        off = np.asarray(res["off"])
        for k, v in res.items():
            v = np.asarray(v)
            lines.append(f"| {split} | {len(v)} | {k} | {v.mean():.4f} | {int((v > off + 1e-4).sum())} | "
                         f"{float((v - off).max()):+.4f} |")
    text = "\n".join(lines) + "\n"
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
