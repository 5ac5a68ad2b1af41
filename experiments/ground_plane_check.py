"""Measured, not shipped: the ground plane's orientation from the decomposition's relative depth
(the stage that shipped, runtime/ground.py LevelFloor, takes it from the clip's cameras instead).

The ground plane's orientation from the relative depth: a decompose post-stage (issue 12).

Measured on the stage-4 det. model (experiments/normal_error_regions.py, 2026-12-16): 41 % of the
normal error lies on the ground plane, and it is a *bias* — the estimate keeps a near-constant
floor orientation whatever the camera's pitch. Yet the same decomposition's depth carries the
pitch: a plane seen by a pinhole camera has an inverse depth that is *affine in the image*,

    1/Z(u, v) = a·u + b·v + c,   u = x_ndc·tan(fov_x/2), v = y_ndc·tan(fov_y/2),

with the plane's camera-space normal ∝ (a, b, −c) (plane n·P = d and P = Z·(u, v, −1)). The
estimated depth is *relative*, an unknown affine map of Z (runtime/decoders.py RELATIVE_DEPTH:
the clip's near..far mapped to 1..2), so Z ∝ D − β for one unknown β per clip; the scale drops
out of the normal. :func:`fit_ground_plane` finds β as the value that makes 1/(D − β) most
nearly affine on the floor pixels of every frame (one β per clip, one plane per frame: the camera
may move), then reads each frame's normal off the fit.

:class:`GroundPlane` applies it: floor pixels are those whose estimated normal lies near the
frame's dominant upward orientation; the fitted plane replaces that orientation only where the
evidence holds (the affine fit explains the floor's inverse depth, and the plane is within
``max_turn_deg`` of the network's floor orientation — larger turns are where the depth estimate
is the one that failed), by rotating the floor pixels' normals with the one rotation that takes
the network's mean floor normal to the plane's (per-pixel detail is kept). Frames without enough
floor are left as they are.

The measurement (results/ground_plane.md): on the shipped det. model the correction does not pay —
with the *true* depth (affinely renormalised) the fit recovers each frame's floor normal to < 1° on
most held-out clips, but the *estimated* depth's curvature, which fixes β, is not accurate enough:
on a tuning split (24 clips, seed 700000) the normals got worse (17.49° → 18.52° at the defaults,
no threshold setting better than leaving them alone), on the held-out split unchanged (15.87° →
15.86°). So the decompose stage does not apply it; this script keeps the method and the check.

For every clip of a split: the det. decomposition (the clip's coverage given, as `diffren eval`
does), then its normals as decoded and re-oriented by :class:`GroundPlane`, scored against the
truth: mean angular error over covered pixels (Table 3's metric) and over the true floor
(experiments/normal_error_regions.py's region), and how many frames were corrected.

    python experiments/ground_plane_check.py SPLIT [--bundle DIR] [--clips N] [--out results/ground_plane.md]
        [--grid]   # also a grid of the trust thresholds (choose them on a split that is not the report's)
"""
from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffren.runtime.eval import metrics
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.models.gbuffer_decoders import RELATIVE_DEPTH
from diffren.runtime.eval.evaluate import list_clips
from diffren.runtime.io.formats import read_clip
from diffren.runtime.stages.ground import MIN_FLOOR_PIXELS, _angle_deg, _unit, floor_mask, rotation_between
from diffren.runtime.pipelines.renderer import Renderer




def image_plane_coords(height: int, width: int, fov_y_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) of pixel centres on the z = −1 image plane (OpenGL camera, runtime/classic.py camera_rays)."""
    t = np.tan(np.radians(float(fov_y_deg)) / 2.0)
    x = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * t * (width / height)
    y = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * t
    u, v = np.broadcast_arrays(x[None, :], y[:, None])
    return u, v


@dataclass
class PlaneFit:
    """:func:`fit_ground_plane`'s result: the clip's depth offset β (Z ∝ D − β), and per frame the
    plane's unit camera-space normal (facing the camera; None without enough floor) and the
    fraction of the inverse depth's variance the affine fit leaves unexplained (1 − R²)."""

    beta: float
    normals: list
    unexplained: list


def _beta_grid(n: int = 64) -> np.ndarray:
    """Offsets β for relative depth D ∈ [near_rel, far_rel] = RELATIVE_DEPTH: the clip's true
    near / far ratio ρ ∈ [0.01, 0.6] gives Z ∝ D − β with β = near_rel − ρ·(far_rel − near_rel)/(1 − ρ)."""
    lo, hi = RELATIVE_DEPTH
    rho = np.geomspace(0.01, 0.6, n)
    return lo - rho * (hi - lo) / (1.0 - rho)


def fit_ground_plane(depth: np.ndarray, floor: np.ndarray, fov_y_deg) -> PlaneFit:
    """Fit the ground plane of every frame to relative depth.

    ``depth [F, H, W]`` relative depth (unpremultiplied; RELATIVE_DEPTH on surfaces), ``floor
    [F, H, W]`` bool (the pixels to fit), ``fov_y_deg`` one value or ``[F]``. β is chosen on a grid
    (:func:`_beta_grid`) to minimise the summed unexplained variance of the frames' affine fits of
    1/(D − β); each frame's plane then gives its normal (module docstring).
    """
    depth = np.asarray(depth, np.float64)
    F, H, W = depth.shape
    fovs = np.broadcast_to(np.asarray(fov_y_deg, np.float64).reshape(-1), (F,))
    rows = []
    for f in range(F):
        m = np.asarray(floor[f], bool) & (depth[f] > 0)
        if np.count_nonzero(m) < MIN_FLOOR_PIXELS:
            rows.append(None)
            continue
        u, v = image_plane_coords(H, W, fovs[f])
        rows.append((np.stack([u[m], v[m], np.ones(np.count_nonzero(m))], -1), depth[f][m]))
    used = [r for r in rows if r is not None]
    if not used:
        return PlaneFit(float("nan"), [None] * F, [None] * F)
    d_min = min(float(d.min()) for _, d in used)

    gram = [None if r is None else (r[0], r[1], np.linalg.inv(r[0].T @ r[0] + 1e-12 * np.eye(3))) for r in rows]

    def evaluate(beta: float):  # least squares by the normal equations: O(pixels) per frame and β
        total, normals, unexplained = 0.0, [], []
        for r in gram:
            if r is None:
                normals.append(None)
                unexplained.append(None)
                continue
            A, d, inv_ata = r
            y = 1.0 / (d - beta)
            aty = A.T @ y
            x = inv_ata @ aty
            var = float(y @ y - y.sum() ** 2 / y.size)
            u_f = max(float(y @ y - x @ aty), 0.0) / var if var > 0 else 1.0
            total += u_f
            n = _unit(np.array([x[0], x[1], -x[2]]))
            normals.append(n if n[2] >= 0 else -n)  # the side facing the camera
            unexplained.append(u_f)
        return total, normals, unexplained

    grid = [b for b in _beta_grid() if b < d_min - 1e-3]
    if not grid:
        return PlaneFit(float("nan"), [None] * F, [None] * F)
    costs = [evaluate(b)[0] for b in grid]
    i = int(np.argmin(costs))
    # refine between the grid neighbours (golden section; the cost is smooth in β)
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    lo, hi = min(lo, hi), max(lo, hi)
    g = (np.sqrt(5.0) - 1.0) / 2.0
    c, d = hi - g * (hi - lo), lo + g * (hi - lo)
    fc, fd = evaluate(c)[0], evaluate(d)[0]
    for _ in range(24):
        if fc < fd:
            hi, d, fd = d, c, fc
            c = hi - g * (hi - lo)
            fc = evaluate(c)[0]
        else:
            lo, c, fc = c, d, fd
            d = lo + g * (hi - lo)
            fd = evaluate(d)[0]
    beta = min((grid[i], costs[i]), (c, fc), (d, fd), key=lambda t: t[1])[0]
    _, normals, unexplained = evaluate(float(beta))
    return PlaneFit(float(beta), normals, unexplained)


@dataclass
class GroundPlane:
    """Re-orient the ground plane of decomposed normals by the plane fitted to the decomposed depth.

    ``max_turn_deg``: the largest correction trusted (beyond it the depth estimate is the likelier
    failure and the frame is left alone); ``max_unexplained``: the largest 1 − R² of a frame's
    affine fit of inverse depth that counts as a plane; ``within_deg`` / ``min_up``: the floor
    mask (:func:`floor_mask`)."""

    max_turn_deg: float = 20.0
    max_unexplained: float = 0.1
    within_deg: float = 12.0
    min_up: float = 0.3

    def __call__(self, normal: np.ndarray, depth: np.ndarray, cover: np.ndarray, fov_y_deg) -> tuple[np.ndarray, dict]:
        """``normal [F, H, W, 3]`` and ``depth [F, H, W, 1]`` unpremultiplied, ``cover [F, H, W]``
        bool → (normals with each trusted frame's floor re-oriented, a report: β and per frame the
        turn in degrees, or None where the frame was left alone)."""
        n = _unit(np.asarray(normal, np.float64))
        mask, means = floor_mask(n, cover, self.within_deg, self.min_up)
        fit = fit_ground_plane(np.asarray(depth)[..., 0], mask, fov_y_deg)
        out = np.array(normal, np.float32, copy=True)
        turns: list = []
        for f in range(n.shape[0]):
            p, m, u = fit.normals[f], means[f], fit.unexplained[f]
            turn = None if p is None or m is None else float(_angle_deg(m, p))
            if turn is None or u > self.max_unexplained or turn > self.max_turn_deg:
                turns.append(None)
                continue
            R = rotation_between(m, p)
            sel = mask[f]
            out[f][sel] = (np.asarray(normal, np.float64)[f][sel] @ R.T).astype(np.float32)
            turns.append(turn)
        return out, {"beta": fit.beta, "turn_deg": turns}



def _true_floor(n: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """The true normals' dominant orientation per frame, within 2° (normal_error_regions.py's floor)."""
    out = np.zeros(cov.shape, bool)
    for f in range(n.shape[0]):
        if not cov[f].any():
            continue
        q = np.round(n[f][cov[f]] * 20) / 20
        vals, cnt = np.unique(q, axis=0, return_counts=True)
        dom = _unit(vals[cnt.argmax()].astype(np.float64))
        out[f] = cov[f] & (np.degrees(np.arccos(np.clip((n[f] * dom).sum(-1), -1, 1))) < 2.0)
    return out


def decompositions(split, bundle, clips):
    r = Renderer(load_bundle(bundle, threads=None))
    for d in list_clips(split)[:clips]:
        c = read_clip(d, load_env=False)
        a = c.buffers["alpha"]
        est = r.decompose(c.buffers["rgb"], ("normal", "depth"), det=True, alpha=a)
        inv = np.where(a > 1e-4, 1.0 / np.maximum(a, 1e-4), 0.0)
        cov = a[..., 0] > 0.5
        yield {"name": d.name, "kind": str((c.meta.get("synth") or {}).get("kind", "?")), "cov": cov, "alpha": a,
               "n_est": est["normal"] * inv, "d_est": est["depth"] * inv, "n_gt": _unit(c.buffers["normal"]),
               "floor": _true_floor(_unit(c.buffers["normal"]), cov),
               "fov": np.array([cam.fov_y_deg for cam in c.cameras])}


def score(clips, stage: GroundPlane | None) -> dict:
    rows = []
    for c in clips:
        n = c["n_est"]
        turns = []
        if stage is not None:
            n, rep = stage(n, c["d_est"], c["cov"], c["fov"])
            turns = [t for t in rep["turn_deg"] if t is not None]
        rows.append({"clip": c["name"], "kind": c["kind"],
                     "all_deg": metrics.angular_error_deg(n * c["alpha"], c["n_gt"], c["cov"]),
                     "floor_deg": metrics.angular_error_deg(n, c["n_gt"], c["floor"]) if c["floor"].any() else float("nan"),
                     "frames_corrected": len(turns), "frames": int(n.shape[0]),
                     "mean_turn_deg": float(np.mean(turns)) if turns else 0.0})
    return {"rows": rows, "all_deg": float(np.mean([r["all_deg"] for r in rows])),
            "floor_deg": float(np.nanmean([r["floor_deg"] for r in rows]))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("split")
    p.add_argument("--bundle", default=None)
    p.add_argument("--clips", type=int, default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--grid", action="store_true")
    a = p.parse_args()
    clips = list(decompositions(a.split, a.bundle, a.clips))
    base, on = score(clips, None), score(clips, GroundPlane())
    lines = [f"Split `{a.split}`, {len(clips)} clips, det. decomposition with the clip's coverage; CPU {isa_summary()}.",
             "", "Mean angular error of the normals (°): over covered pixels (Table 3) and over the true floor.", "",
             "| clip | kind | decoded: all | decoded: floor | + ground plane: all | + ground plane: floor | frames corrected | mean turn |",
             "|---|---|---|---|---|---|---|---|"]
    for b, g in zip(base["rows"], on["rows"]):
        lines.append(f"| {b['clip']} | {b['kind']} | {b['all_deg']:.2f} | {b['floor_deg']:.2f} | {g['all_deg']:.2f} | "
                     f"{g['floor_deg']:.2f} | {g['frames_corrected']}/{g['frames']} | {g['mean_turn_deg']:.1f}° |")
    lines.append(f"| **mean** | | **{base['all_deg']:.2f}** | **{base['floor_deg']:.2f}** | **{on['all_deg']:.2f}** | "
                 f"**{on['floor_deg']:.2f}** | | |")
    grid = []
    if a.grid:
        lines += ["", "Trust thresholds (GroundPlane max_turn_deg × max_unexplained; within_deg 12):", "",
                  "| max turn | max 1 − R² | all | floor |", "|---|---|---|---|"]
        for turn, unexp in itertools.product((10.0, 15.0, 20.0, 25.0, 30.0), (0.02, 0.05, 0.1, 0.2)):
            s = score(clips, GroundPlane(max_turn_deg=turn, max_unexplained=unexp))
            grid.append({"max_turn_deg": turn, "max_unexplained": unexp, "all_deg": s["all_deg"], "floor_deg": s["floor_deg"]})
            lines.append(f"| {turn:g}° | {unexp:g} | {s['all_deg']:.2f} | {s['floor_deg']:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)
        Path(a.out).with_suffix(".json").write_text(json.dumps({"decoded": base, "ground_plane": on, "grid": grid}, indent=1))


if __name__ == "__main__":
    main()
