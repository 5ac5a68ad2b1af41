"""Cameras for the clip's own geometry where none are known (footage): the poses estimated from the frames.

Footage comes with the identity camera for every frame (runtime/io/footage.py), so the multi-view stages
(the pixel network's geometry hint, ``--multiview-depth on``) would see a camera that does not move. With
``poses`` "estimate" (the CLI's ``--poses auto`` for footage), a clip whose cameras do not move gets relative
poses estimated from its frames (runtime/stages/poses.py: tracks, the essential matrix of a reference pair, PnP, bundle adjustment),
at the clip's field of view (footage: the assumed 40°). They serve the multi-view stages only — depth up
to one scale for the clip, which the network's hint normalises away — and every other stage keeps the
clip's cameras: the env map stays in the first frame's axes, the level floor and the static-scene stage
still see footage as footage. A tripod shot, a pure rotation or too little motion gets no poses, and the
record says why.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: ``--poses`` choices.
POSES_MODES = ("off", "estimate")


@dataclass
class PosesRecord:
    estimated: bool
    why: str = ""
    fov_y_deg: float = 0.0
    details: dict = field(default_factory=dict)
    key = "poses"

    def to_json(self) -> dict:
        out = {"cameras": "estimated from the frames for the multi-view stages (runtime/stages/poses.py)"
               if self.estimated else "none estimated", "how": "runtime/stages/footage_poses.py"}
        if self.estimated:
            d = self.details
            ba = d.get("bundle_adjustment", {})
            out.update(fov_y_deg=round(self.fov_y_deg, 3), reference_frame=d.get("reference_frame"),
                       points=d.get("points"), reprojection_rmse_px=round(float(d.get("reprojection_rmse_px", 0)), 4),
                       bundle_adjustment_inliers=round(float(ba.get("inlier_fraction", 0)), 4),
                       scale=d.get("scale"))
        else:
            out["why"] = self.why
        return out


class FootagePoses:
    """``(rgb, cameras) -> (cameras for the multi-view stages, PosesRecord)``, for a clip whose cameras have no
    baseline (runtime/geometry.py cameras_have_baseline; the caller checks): the estimated ones where the
    frames allow, else the clip's, and the record says why."""

    def __call__(self, rgb: np.ndarray, cameras):
        from diffren.runtime.io.footage import IDENTITY_FOV_DEG
        from diffren.runtime.stages.poses import estimate_poses

        fov = float(cameras[0].fov_y_deg) if cameras is not None and len(cameras) else float(IDENTITY_FOV_DEG)
        if len(rgb) < 2:
            return cameras, PosesRecord(False, "a single frame", fov)
        est, rec = estimate_poses(rgb, fov)
        if est is None:
            return cameras, PosesRecord(False, rec.get("why", "no poses fit"), fov, rec)
        return est, PosesRecord(True, "", fov, rec)


__all__ = ("POSES_MODES", "FootagePoses", "PosesRecord")
