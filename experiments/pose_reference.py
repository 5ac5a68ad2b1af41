"""Which reference frame the footage poses start from (runtime/stages/poses.py, step 2): the default (the first
frame whose tracks moved ``min_flow_px``) against two choices made from the frames alone, over every frame
whose tracks moved that far: the one whose refined poses reproject best (``best_rmse``) and the one farthest
from frame 0 (``farthest``). Poses from the 8-bit video of each moving-camera clip with the clip's own fov,
scored against its cameras (the worst frame's rotation and translation-direction error, as
runtime/eval/multiview_eval.py scores them).

    python experiments/pose_reference.py /work/data/v3_tune

Measured 2026-12-25 on the v3 tuning split (23 moving-camera clips; AMD EPYC, AVX-512 + VNNI, one thread):
default median rotation 4.45°, direction 6.17° (19 clips get poses, 0 within 1° / 3°); best_rmse 3.38° / 6.98°
(mean rotation 8.94° → 15.81°: a few clips flip); farthest 4.78° / 11.63°. Neither is a consistent gain, so the
default stays; what limits the poses is the tracks' drift and single-pair initialisation, not which pair.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from diffren.runtime.eval.evaluate import list_clips
from diffren.runtime.eval.multiview_eval import _as_video, moving_camera
from diffren.runtime.io.formats import read_clip
from diffren.runtime.stages.poses import PoseConfig, estimate_poses, pose_errors


def main(split: str) -> None:
    cfg = PoseConfig()
    rows: dict[str, list] = {"default": [], "best_rmse": [], "farthest": []}
    for p in list_clips(Path(split)):
        c = read_clip(p)
        if not moving_camera(c):
            continue
        video, fov = _as_video(c.buffers["rgb"]), float(c.cameras[0].fov_y_deg)

        def err(cams):
            return None if cams is None else tuple(float(x) for x in np.max(pose_errors(c.cameras, cams), 0)[[0, 2]])

        base, _ = estimate_poses(video, fov)
        cands = []
        for j in range(1, len(video)):
            cams, r = estimate_poses(video, fov, reference=j)
            if cams is not None and r["reference_flow_px"] >= cfg.min_flow_px:
                cands.append((r["reprojection_rmse_px"], r["reference_flow_px"], cams))
        rows["default"].append(err(base))
        rows["best_rmse"].append(err(min(cands, key=lambda t: t[0])[2]) if cands else err(base))
        rows["farthest"].append(err(max(cands, key=lambda t: t[1])[2]) if cands else err(base))
        print(p.name, {k: v[-1] and tuple(round(x, 2) for x in v[-1]) for k, v in rows.items()}, flush=True)
    print("| choice | clips with poses | median rotation ° | median direction ° | mean rotation ° | within 1° / 3° |")
    print("|---|---|---|---|---|---|")
    for k, v in rows.items():
        a = np.array([r for r in v if r is not None]).reshape(-1, 2)
        print(f"| {k} | {len(a)}/{len(v)} | {np.median(a[:, 0]):.2f} | {np.median(a[:, 1]):.2f} | {a[:, 0].mean():.2f} | "
              f"{int(((a[:, 0] <= 1) & (a[:, 1] <= 3)).sum())} |")


if __name__ == "__main__":
    main(sys.argv[1])
