"""Cameras for footage: relative poses from the frames themselves, up to one scale for the clip.

Footage comes without cameras (every frame gets the identity camera, DESIGN §3.1). Where the camera
moves, its poses can be recovered from the frames:

1. **correspondence** — trackable grid points of the first frame followed frame to frame by DIS optical
   flow (runtime/stages/multiview.py; adjacent frames are where flow is accurate), forward–backward
   checked at every step;
2. **the reference pair** — the first frame whose tracked points moved ``min_flow_px`` (median) from
   frame 0, else the one that moved most, is paired with it:
   OpenCV's ``findEssentialMat`` (RANSAC) with the intrinsics of the assumed field of view, and
   ``recoverPose``; its baseline sets the clip's unit of length;
3. **the other frames** — the reference pair's inliers are triangulated, and every other frame's pose
   comes from ``solvePnPRansac`` on those points and their flow into it (so all frames share the scale);
4. **degenerate motion** — when a homography explains the correspondences as well as the essential
   matrix (a pure rotation, a tripod pan, a planar scene far away), or the flow is below
   ``min_flow_px``, there is no baseline to recover and the stage says so rather than guess.

The first frame's camera is the identity (the env map stays in its axes, as today); poses are OpenGL
cam_to_world matrices (runtime/formats.py Camera) in units of the reference baseline. The record holds
what was estimated and how well it fits (inlier fractions, reprojection RMSE in pixels).

5. **refinement** — every pose and the triangulated points are refined together by their reprojection
   error in every frame that still tracks them (bundle adjustment, runtime/stages/bundle_adjust.py, a
   Huber loss of 1 px), and the scale is set again from the reference pair.

Measured on a ray-cast orbit of 30° over 5 frames (tests/test_multiview.py): rotation errors of 0.31, 0.67,
0.97 and 1.52° at 7.5, 15, 22.5 and 30° (0.86 … 3.15° before the refinement). What is left is the tracks'
drift: adjacent flows' errors add up along each track, and the refinement fits the drifted tracks (0.25 px
RMSE); with exact correspondences it recovers the poses (tests/test_bundle_adjust.py).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from diffren.runtime.io.formats import Camera

_S = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes (x right, y down, z forward) ↔ OpenGL's


@dataclass(frozen=True)
class PoseConfig:
    grid: int = 2  # sample every grid-th pixel
    fb_tolerance: float = 0.7
    min_flow_px: float = 6.0  # the reference pair: the first frame whose points moved this far (median)
    ransac_px: float = 1.0
    homography_ratio: float = 0.95  # homography inliers ≥ this × essential inliers: rotation / planar
    min_points: int = 40
    min_pnp_points: int = 20
    refine: bool = True  # bundle adjustment of all poses and points (runtime/stages/bundle_adjust.py)
    max_refine_points: int = 1500  # points refined (evenly drawn from the triangulated ones)


def intrinsics(fov_y_deg: float, H: int, W: int) -> np.ndarray:
    f = 0.5 * H / np.tan(np.radians(fov_y_deg) / 2.0)
    return np.array([[f, 0.0, W / 2.0 - 0.5], [0.0, f, H / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def gl_camera(R_cv: np.ndarray, t_cv: np.ndarray, fov: float) -> Camera:
    """The OpenGL cam_to_world of a camera with OpenCV extrinsics x_cam = R·x_world + t, where the world is
    the first camera's (OpenGL) frame."""
    R = _S @ R_cv @ _S
    t = _S @ np.asarray(t_cv, float).reshape(3)
    m = np.eye(4)
    m[:3, :3] = R.T
    m[:3, 3] = -R.T @ t
    return Camera(float(fov), m)


def _tracks(gray, cfg: PoseConfig) -> tuple[np.ndarray, np.ndarray]:
    """Grid points of frame 0 followed frame to frame (adjacent flows are the accurate ones):
    positions ``[F, P, 2]`` and whether each is still tracked ``[F, P]``."""
    from diffren.runtime.stages.multiview import _sample, _texture, consistent_flow

    H, W = gray[0].shape
    yy, xx = np.mgrid[0:H:cfg.grid, 0:W:cfg.grid].astype(np.float32)
    start = _texture(gray[0], 4e-4)[::cfg.grid, ::cfg.grid] > 0.5
    pos = [np.stack([xx[start], yy[start]], -1)]
    alive = [np.ones(int(start.sum()), bool)]
    for j in range(1, len(gray)):
        fw, ok = consistent_flow(gray[j - 1], gray[j], 2, cfg.fb_tolerance)
        x, y = pos[-1][None, :, 0], pos[-1][None, :, 1]  # remap wants 2-D maps
        f = np.stack([_sample(fw[..., 0], x, y)[0], _sample(fw[..., 1], x, y)[0]], -1)
        good = alive[-1] & np.isfinite(f).all(-1) & (_sample(ok.astype(np.float32), x, y)[0] > 0.99)
        pos.append(np.where(good[:, None], pos[-1] + np.nan_to_num(f), pos[-1]))
        alive.append(good)
    return np.stack(pos).astype(np.float64), np.stack(alive)


def estimate_poses(rgb: np.ndarray, fov_y_deg: float = 40.0,
                   config: PoseConfig = PoseConfig(), reference: int | None = None) -> tuple[list[Camera] | None, dict]:
    """Cameras of the frames ``[F, H, W, 3]`` (module docstring), or None with the reason in the record.
    ``reference``: the reference pair's second frame (default: step 2 of the module docstring)."""
    from diffren.runtime.stages.multiview import _gray8

    cfg = config
    F, H, W = rgb.shape[:3]
    record: dict = {"config": asdict(cfg), "fov_y_deg": float(fov_y_deg), "estimated": False}
    if F < 2:
        return None, dict(record, why="a single frame")
    K = intrinsics(fov_y_deg, H, W)
    gray = [_gray8(f) for f in rgb]
    pos, alive = _tracks(gray, cfg)
    # the reference pair: frame 0 and the first frame whose tracked points moved enough
    flows = [float(np.median(np.linalg.norm(pos[j][alive[j]] - pos[0][alive[j]], axis=1))) if alive[j].any() else 0.0
             for j in range(F)]
    if reference is not None and not 1 <= int(reference) < F:
        raise ValueError(f"reference frame {reference}: expected 1 … {F - 1}")
    ref = int(reference) if reference is not None else next(
        (j for j in range(1, F) if flows[j] >= cfg.min_flow_px), int(np.argmax(flows)))
    return _from_reference(ref, pos, alive, flows, K, fov_y_deg, cfg, record)


def _from_reference(ref: int, pos, alive, flows, K, fov_y_deg: float, cfg: PoseConfig, record: dict):
    """Steps 2–5 of the module docstring with frame ``ref`` as the reference pair's second frame."""
    import cv2

    F = len(pos)
    record["reference_frame"], record["reference_flow_px"] = int(ref), flows[ref]
    p0, p1 = pos[0][alive[ref]], pos[ref][alive[ref]]
    ids = np.nonzero(alive[ref])[0]
    if len(p0) < cfg.min_points:
        return None, dict(record, why=f"too few trackable points ({len(p0)})")
    if flows[ref] < cfg.min_flow_px:
        return None, dict(record, why=f"no motion (median flow {flows[ref]:.2f} px < {cfg.min_flow_px} px)")
    E, inl_e = cv2.findEssentialMat(p0, p1, K, cv2.RANSAC, 0.999, cfg.ransac_px)
    Hm, inl_h = cv2.findHomography(p0, p1, cv2.RANSAC, cfg.ransac_px)
    n_e = int(inl_e.sum()) if inl_e is not None else 0
    n_h = int(inl_h.sum()) if inl_h is not None else 0
    record.update(essential_inliers=n_e / len(p0), homography_inliers=n_h / len(p0))
    if E is None or E.shape != (3, 3) or n_e < cfg.min_points:
        return None, dict(record, why="no essential matrix fits")
    if n_h >= cfg.homography_ratio * n_e:
        return None, dict(record, why=f"a homography explains the motion ({n_h} vs {n_e} inliers): a rotation "
                                      "about the camera centre or a distant plane, no baseline")
    _, R, t, mask = cv2.recoverPose(E, p0, p1, K, mask=inl_e.copy())
    good = mask.ravel() > 0
    P0 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P1 = K @ np.hstack([R, t])
    X = cv2.triangulatePoints(P0, P1, p0[good].T, p1[good].T)
    X = (X[:3] / X[3]).T
    front = (X[:, 2] > 0) & ((X @ R.T + t.T)[:, 2] > 0)
    X, ids = X[front], ids[good][front]
    Rs, ts = [np.eye(3)] * F, [np.zeros(3)] * F
    Rs[ref], ts[ref] = R, t.reshape(3)
    errs = []
    for j in range(1, F):
        if j == ref:
            continue
        seen = alive[j][ids]  # the triangulated points still tracked in frame j
        if seen.sum() < cfg.min_pnp_points:
            return None, dict(record, why=f"frame {j}: too few points tracked from the reference pair ({seen.sum()})")
        obj, img = X[seen], pos[j][ids[seen]]
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, reprojectionError=2.0 * cfg.ransac_px,
                                                 iterationsCount=200, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inl is None or len(inl) < cfg.min_pnp_points:
            return None, dict(record, why=f"frame {j}: no pose fits")
        Rs[j], ts[j] = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
        proj = (obj[inl.ravel()] @ Rs[j].T + tvec.T) @ K.T
        errs.append(float(np.sqrt(np.mean(np.sum((proj[:, :2] / proj[:, 2:3] - img[inl.ravel()]) ** 2, 1)))))
    Rs, ts = np.stack(Rs), np.stack(ts)
    record.update(points=int(len(X)), pnp_reprojection_rmse_px=float(np.mean(errs)) if errs else 0.0)
    if cfg.refine:
        Rs, ts, rec = _refine(Rs, ts, X, ids, pos, alive, K, ref, cfg)
        record["bundle_adjustment"] = rec
    record.update(estimated=True, reprojection_rmse_px=record.get("bundle_adjustment", {}).get(
        "reprojection_rmse_px", record["pnp_reprojection_rmse_px"]),
                  scale="the baseline from frame 0 to the reference frame is 1")
    return [Camera(float(fov_y_deg), np.eye(4))] + [gl_camera(Rs[j], ts[j], fov_y_deg) for j in range(1, F)], record


def _rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def pose_errors(true: list[Camera], est: list[Camera]) -> list[tuple[float, float, float]]:
    """Estimated cameras against the true ones, frame by frame from the second: (rotation error °, the true
    rotation from the first frame °, translation direction error °). Both sets are taken relative to their
    first frame (the estimate's world), so the clip's scale does not enter."""
    M0 = np.linalg.inv(np.asarray(true[0].cam_to_world, np.float64))
    E0 = np.linalg.inv(np.asarray(est[0].cam_to_world, np.float64))
    out = []
    for j in range(1, len(true)):
        t = M0 @ np.asarray(true[j].cam_to_world, np.float64)
        g = E0 @ np.asarray(est[j].cam_to_world, np.float64)
        a, b = g[:3, 3], t[:3, 3]
        cos = float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))
        out.append((_rotation_deg(g[:3, :3].T @ t[:3, :3]), _rotation_deg(t[:3, :3]),
                    float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))))
    return out


def _refine(Rs, ts, X, ids, pos, alive, K, ref: int, cfg: PoseConfig):
    """Bundle adjustment (runtime/stages/bundle_adjust.py) of every frame's pose and up to
    ``max_refine_points`` of the triangulated points, over every frame that still tracks them; the scale is
    then set again so that the reference frame's camera centre is 1 from frame 0's."""
    from diffren.runtime.stages.bundle_adjust import bundle_adjust

    keep = np.arange(len(X))
    if len(keep) > cfg.max_refine_points:
        keep = keep[np.linspace(0, len(keep) - 1, cfg.max_refine_points).round().astype(int)]
    Xk, idk = X[keep], ids[keep]
    seen = alive[:, idk]  # [F, P]
    cam, pt = np.nonzero(seen)
    obs = pos[cam, idk[pt]]
    Rs, ts, Xk, rec = bundle_adjust(Rs, ts, Xk, cam, pt, obs, K)
    c_ref = -Rs[ref].T @ ts[ref]
    scale = 1.0 / max(float(np.linalg.norm(c_ref)), 1e-12)
    return Rs, ts * scale, dict(rec, points=int(len(Xk)))
