"""runtime/stages/bundle_adjust.py: the joint refinement of poses and points."""
from __future__ import annotations

import numpy as np

from diffren.runtime.stages.bundle_adjust import _residuals, _rodrigues, bundle_adjust
from diffren.runtime.stages.poses import intrinsics

H = W = 96


def _rig(frames=8, points=400, seed=0):
    """Cameras on a 30° arc looking at a cloud of points 3–4 units ahead (OpenCV extrinsics, frame 0 the
    identity), and every point seen by every frame."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-0.8, 0.8, (points, 2)), rng.uniform(3.0, 4.0, points)]
    Rs, ts = [], []
    centre = np.array([0.0, 0.0, 3.5])
    for a in np.radians(np.linspace(0, 30, frames)):
        R = _rodrigues(np.array([0.0, -a, 0.0]))  # turned about y, keeping the centre in view
        c = centre - R.T @ np.array([0.0, 0.0, 3.5])  # the camera's centre on the arc
        Rs.append(R)
        ts.append(-R @ c)
    cam, pt = np.nonzero(np.ones((frames, points), bool))
    return np.stack(Rs), np.stack(ts), X, cam, pt, intrinsics(40.0, H, W)


def _perturbed(Rs, ts, X, rng):
    R0, t0 = Rs.copy(), ts.copy()
    R0[1:] = _rodrigues(rng.normal(0, 0.03, (len(Rs) - 1, 3))) @ Rs[1:]
    t0[1:] += rng.normal(0, 0.05, t0[1:].shape)
    return R0, t0, X + rng.normal(0, 0.05, X.shape)


def _rot_err_deg(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A.transpose(0, 2, 1) @ B, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def test_exact_observations_give_back_the_true_poses():
    """Noise-free observations: the truth is the minimum (zero cost), and LM from a start 2° and 0.05
    units off reaches it; the scale (a free direction) is fixed by comparing after one scale."""
    Rs, ts, X, cam, pt, K = _rig()
    obs = _residuals(Rs, ts, X, cam, pt, np.zeros((len(cam), 2)), K)[0]
    R0, t0, X0 = _perturbed(Rs, ts, X, np.random.default_rng(1))
    R, t, Xb, rec = bundle_adjust(R0, t0, X0, cam, pt, obs, K)
    assert rec["cost_after"] < 1e-8 * rec["cost_before"]
    assert _rot_err_deg(R, Rs).max() < 1e-4
    s = np.linalg.norm(ts[-1]) / np.linalg.norm(t[-1])
    np.testing.assert_allclose(t * s, ts, atol=1e-5)
    assert np.allclose(R[0], np.eye(3)) and np.allclose(t[0], 0)  # frame 0 is kept


def test_noisy_observations_reach_the_minimum_the_truth_descends_to_and_outliers_are_left_out():
    """Gaussian pixel noise (0.3 px) and 5 % of the observations moved by 20 px: from a start 2° and 0.05 units
    off, LM reaches the minimum it reaches from the truth itself (what the data determine; on this rig the
    two agree to 1e-4°), its cost at most the truth's, and the moved observations are what the Huber loss
    leaves out."""
    from diffren.runtime.stages.bundle_adjust import _robust

    rng = np.random.default_rng(2)
    Rs, ts, X, cam, pt, K = _rig()
    obs = _residuals(Rs, ts, X, cam, pt, np.zeros((len(cam), 2)), K)[0] + rng.normal(0, 0.3, (len(cam), 2))
    bad = rng.random(len(cam)) < 0.05
    obs[bad] += 20.0
    R0, t0, X0 = _perturbed(Rs, ts, X, rng)
    R, t, _, rec = bundle_adjust(R0, t0, X0, cam, pt, obs, K)
    Rt, tt, _, rec_t = bundle_adjust(Rs, ts, X, cam, pt, obs, K)
    assert rec["cost_after"] <= _robust(_residuals(Rs, ts, X, cam, pt, obs, K)[0], 1.0)[1]
    assert _rot_err_deg(R, Rt).max() < 1e-3 and abs(rec["cost_after"] - rec_t["cost_after"]) < 1e-6 * rec_t["cost_after"]
    assert _rot_err_deg(R, Rs).max() < 0.5 * _rot_err_deg(R0, Rs).max()
    assert abs(rec["inlier_fraction"] - (1 - bad.mean())) < 0.01
