"""Bundle adjustment: the joint refinement of camera poses and 3-D points by their reprojection error.

Levenberg–Marquardt over the poses of frames 1 … F−1 (frame 0 is fixed: it sets the world frame) and the
points, in numpy, with the points eliminated by the Schur complement (each point's 3×3 block is inverted
on its own, the reduced system is 6(F−1) square), and a Huber loss (``huber_px``) on each observation's
reprojection error so that a few wrong tracks do not pull the poses. Poses are OpenCV extrinsics
(x_cam = R·x_world + t) with one focal length and principal point ``K``; a rotation is updated on the left,
R ← exp([δω]×)·R. The clip's scale is a free direction (the damping keeps it still); the caller fixes it.

Used by runtime/stages/poses.py, whose first estimates come from one reference pair and a PnP per frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BundleConfig:
    iterations: int = 30
    huber_px: float = 1.0
    initial_damping: float = 1e-3
    tolerance: float = 1e-7  # relative decrease of the cost below which it stops


def _skew(v: np.ndarray) -> np.ndarray:
    """[..., 3] → [..., 3, 3] cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1), np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrices of rotation vectors ``[..., 3]``."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    k = _skew(w / np.maximum(theta[..., 0], 1e-12))
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def _residuals(R, t, X, cam, pt, obs, K):
    Xc = np.einsum("nab,nb->na", R[cam], X[pt]) + t[cam]
    z = Xc[:, 2]
    u = np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], -1)
    return u - obs, Xc


def _robust(r: np.ndarray, huber: float) -> tuple[np.ndarray, float]:
    """IRLS weights of the Huber loss on each residual's norm, and the loss."""
    n = np.linalg.norm(r, axis=1)
    w = np.where(n <= huber, 1.0, huber / np.maximum(n, 1e-12))
    cost = np.where(n <= huber, 0.5 * n * n, huber * (n - 0.5 * huber)).sum()
    return w, float(cost)


def bundle_adjust(R: np.ndarray, t: np.ndarray, X: np.ndarray, cam: np.ndarray, pt: np.ndarray, obs: np.ndarray,
                  K: np.ndarray, config: BundleConfig = BundleConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Refine ``R [F, 3, 3]``, ``t [F, 3]`` (frame 0 kept) and points ``X [P, 3]`` from observations: point
    ``pt[k]`` seen by frame ``cam[k]`` at pixel ``obs[k]`` (x, y). Returns the refined arrays and a record
    (costs before and after, iterations, the reprojection RMSE of the observations within 3 Huber widths)."""
    cfg = config
    R, t, X = R.astype(np.float64).copy(), t.astype(np.float64).copy(), X.astype(np.float64).copy()
    cam, pt, obs = np.asarray(cam), np.asarray(pt), np.asarray(obs, np.float64)
    F, P = len(R), len(X)
    nc = F - 1
    fx, fy = K[0, 0], K[1, 1]
    r, Xc = _residuals(R, t, X, cam, pt, obs, K)
    w, cost = _robust(r, cfg.huber_px)
    cost0, lam, it = cost, cfg.initial_damping, 0
    for it in range(1, cfg.iterations + 1):
        z = Xc[:, 2]
        dU = np.zeros((len(obs), 2, 3))  # d(pixel)/d(camera-space point)
        dU[:, 0, 0], dU[:, 0, 2] = fx / z, -fx * Xc[:, 0] / z ** 2
        dU[:, 1, 1], dU[:, 1, 2] = fy / z, -fy * Xc[:, 1] / z ** 2
        Jp = dU @ R[cam]  # [N, 2, 3]
        RX = Xc - t[cam]
        Jc = np.concatenate([-dU @ _skew(RX), dU], -1)  # [N, 2, 6]: δω (left), δt
        wr = w[:, None] * r
        Hpp = np.zeros((P, 3, 3))
        np.add.at(Hpp, pt, np.einsum("nai,n,naj->nij", Jp, w, Jp))
        gp = np.zeros((P, 3))
        np.add.at(gp, pt, np.einsum("nai,na->ni", Jp, wr))
        moving = cam > 0  # frame 0's observations constrain the points only
        ci = cam[moving] - 1
        Hcc = np.zeros((nc, 6, 6))
        np.add.at(Hcc, ci, np.einsum("nai,n,naj->nij", Jc[moving], w[moving], Jc[moving]))
        gc = np.zeros((nc, 6))
        np.add.at(gc, ci, np.einsum("nai,na->ni", Jc[moving], wr[moving]))
        Hcp = np.zeros((P, nc, 6, 3))  # each (point, frame) pair is observed once
        Hcp[pt[moving], ci] = np.einsum("nai,n,naj->nij", Jc[moving], w[moving], Jp[moving])
        while True:
            Hpp_d = Hpp + lam * (np.einsum("nii->ni", Hpp)[..., None] * np.eye(3) + 1e-9 * np.eye(3))
            Hpp_inv = np.linalg.inv(Hpp_d)
            Y = np.einsum("pjab,pbc->pjac", Hcp, Hpp_inv)  # [P, nc, 6, 3]
            S = np.zeros((nc, 6, nc, 6))
            S[np.arange(nc), :, np.arange(nc), :] = Hcc + lam * (np.einsum("nii->ni", Hcc)[..., None] * np.eye(6)
                                                                 + 1e-9 * np.eye(6))
            A = Y.transpose(1, 2, 0, 3).reshape(6 * nc, 3 * P)  # Σ_p Y_p·Hcp_pᵀ as one matrix product
            S -= (A @ Hcp.transpose(1, 2, 0, 3).reshape(6 * nc, 3 * P).T).reshape(nc, 6, nc, 6)
            b = -gc + np.einsum("pjac,pc->ja", Y, gp)
            try:
                dc = np.linalg.solve(S.reshape(6 * nc, 6 * nc), b.reshape(-1)).reshape(nc, 6)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            dp = np.einsum("pab,pb->pa", Hpp_inv, -gp - np.einsum("pjca,jc->pa", Hcp, dc))
            R_new = R.copy()
            R_new[1:] = _rodrigues(dc[:, :3]) @ R[1:]
            t_new = t.copy()
            t_new[1:] = t[1:] + dc[:, 3:]
            X_new = X + dp
            r_new, Xc_new = _residuals(R_new, t_new, X_new, cam, pt, obs, K)
            ok = np.all(Xc_new[:, 2] > 1e-9)
            w_new, cost_new = _robust(r_new, cfg.huber_px) if ok else (w, np.inf)
            if cost_new < cost:
                break
            lam *= 4.0
            if lam > 1e8:
                break
        if not cost_new < cost:
            break
        decrease = (cost - cost_new) / max(cost, 1e-12)
        R, t, X, r, Xc, w, cost = R_new, t_new, X_new, r_new, Xc_new, w_new, cost_new
        lam = max(lam / 3.0, 1e-9)
        if decrease < cfg.tolerance:
            break
    n = np.linalg.norm(r, axis=1)
    inl = n <= 3.0 * cfg.huber_px
    rec = {"cost_before": cost0, "cost_after": cost, "iterations": it, "observations": int(len(obs)),
           "inlier_fraction": float(inl.mean()) if len(n) else 0.0,
           "reprojection_rmse_px": float(np.sqrt(np.mean(n[inl] ** 2))) if inl.any() else float("nan")}
    return R, t, X, rec


__all__ = ("BundleConfig", "bundle_adjust")
