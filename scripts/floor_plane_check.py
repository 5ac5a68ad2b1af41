"""What the level floor's plane-depth step (runtime/ground.py FloorPlaneDepth) does to the default
decomposition's depth.

For every clip of a split: the det. decomposition (normals and depth, the level floor and the
static-scene stage off), the floor levelled (LevelFloor.level), then its depth fitted to the plane
by FloorPlaneDepth at each ``--min-corr``; depth scored as Table 3 does (runtime/evaluate.py
gbuffer_scores: scale/shift-invariant RMSE over covered pixels, divided by the true depth range).

    python scripts/floor_plane_check.py SPLIT [SPLIT …] [--bundle DIR] [--min-corr 0.5,0.7,0.85]
        [--out results/stage8/floor_plane.md]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from runtime.bundle import load_bundle
from runtime.cpu import isa_summary
from runtime.evaluate import gbuffer_scores, list_clips
from runtime.formats import read_clip
from runtime.ground import FloorPlaneDepth, LevelFloor, camera_rotations
from runtime.guided import camera_fovs
from runtime.pipeline import Renderer


def check(r: Renderer, split, min_corrs: list[float]) -> dict[str, list[float]]:
    """Per clip depth si-RMSE: "off" (no plane step) and one entry per ``min_corr``."""
    level = LevelFloor()
    res: dict[str, list[float]] = {"off": [], **{f"min_corr {c:g}": [] for c in min_corrs}}
    for d in list_clips(split):
        c = read_clip(d, load_env=False)
        a = c.buffers["alpha"]
        F = a.shape[0]
        est = r.decompose(c.buffers["rgb"], ("normal", "depth"), det=True, alpha=a, cameras=c.cameras,
                          level_floor="off", static_scene="off")
        n = est["normal"] / np.maximum(np.linalg.norm(est["normal"], axis=-1, keepdims=True), 1e-8)
        R = camera_rotations(c.cameras, F)
        _, _, floor = level.level(n, a[..., 0] > 0.5, R)
        z = np.where(a > 0, est["depth"] / np.maximum(a, 1e-6), 0.0)  # unpremultiplied
        gt = {"depth": c.buffers["depth"]}
        res["off"].append(gbuffer_scores({"depth": z * a}, gt, a)["depth_si_rmse"])
        for mc in min_corrs:
            z2, _ = FloorPlaneDepth(min_corr=mc)(z, floor, R, camera_fovs(c.cameras, F))
            res[f"min_corr {mc:g}"].append(gbuffer_scores({"depth": z2 * a}, gt, a)["depth_si_rmse"])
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
    lines = ["# Level floor, plane depth (scripts/floor_plane_check.py)", "",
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
