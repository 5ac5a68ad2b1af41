"""A level floor: the ground plane of decomposed normals turned to face world up (a decompose post-stage, issue 12).

Measured on the stage-4 det. model (experiments/normal_error_regions.py, 2026-12-16): 41 % of the
normal error lies on the ground plane, and it is a *bias* — the estimate keeps a near-constant
floor orientation (camera-space z 0.45–0.66) whatever the camera's pitch. Where the clip's
cameras are known, the pitch is not something to infer: DESIGN §3.3 fixes world space as +Y up,
so a level floor's camera-space normal is the camera's rotation applied to up, Rᵀ·(0, 1, 0).

:class:`LevelFloor` finds each frame's floor in the estimate (:func:`floor_mask`: covered pixels
near the frame's dominant upward orientation), and where that orientation is within
``max_turn_deg`` of world up — the network saw a floor, only tilted — turns the floor pixels by the
one rotation that takes their mean to world up, and then (``flatten``, the default) gives every
floor pixel that up direction: a level floor is one plane, so what the estimate holds beyond its
mean orientation there is the network's noise and the shading it leaked, not detail (measured
2026-12-20, results/level_floor_*.md, against turning alone: tuning
normals 12.50° → 11.35°, the true floor's 3.23° → 1.39°; held-out 11.04° → 9.78°). Each pixel's length,
which carries the estimated coverage, is kept. A frame whose dominant upward surface is farther from level
than that (a ramp, a wall-dominated view, no floor) is left alone, and objects are never turned
(measured: turning the whole frame made the objects worse; what the floor mask takes in of them, faces
within its 12° of the floor's orientation such as a box's top, is flattened with the floor). Where depth is decoded too,
:class:`FloorPlaneDepth` then gives the levelled floor the depth profile of the plane its normal
defines (held-out depth si-RMSE 0.060 → 0.050 on 16 clips, experiments/floor_plane_check.py, 2026-12-20).

When it applies (runtime/cli.py ``--level-floor auto|off``): ``auto`` — the clip's cameras are known
(clip directories; footage's identity cameras are *unknown*, so never for footage) and normals are
decoded; ``off`` — never. The depth-based alternative, which needs no cameras, was measured and
dropped (experiments/ground_plane_check.py: the estimated depth is not accurate enough).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffren.runtime.geometry import camera_fovs, camera_rotations
from diffren.runtime.stages.base import split_alpha, with_alpha

#: ``--level-floor`` choices.
LEVEL_FLOOR_MODES = ("auto", "off")
#: World up (DESIGN §3.3: world space is +Y up).
WORLD_UP = np.array([0.0, 1.0, 0.0])
#: Fewest floor pixels a frame needs before its floor is turned.
MIN_FLOOR_PIXELS = 200


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(_unit(a) * _unit(b), axis=-1), -1.0, 1.0)))


def floor_mask(normal: np.ndarray, cover: np.ndarray, within_deg: float = 12.0, min_up: float = 0.3) -> tuple:
    """The floor of each frame from estimated normals ``[F, H, W, 3]``: covered pixels within
    ``within_deg`` of the frame's dominant upward orientation (the most common unit normal, to 0.05,
    among those with camera-space y > ``min_up``). → (mask ``[F, H, W]``, the mean floor normal of
    each frame, or None where fewer than :data:`MIN_FLOOR_PIXELS` qualify)."""
    n = _unit(np.asarray(normal, np.float64))
    cover = np.asarray(cover, bool)
    mask = np.zeros(n.shape[:3], bool)
    means: list = []
    for f in range(n.shape[0]):
        up = cover[f] & (n[f][..., 1] > min_up)
        if np.count_nonzero(up) < MIN_FLOOR_PIXELS:
            means.append(None)
            continue
        q = np.round(n[f][up] / 0.05).astype(np.int64) + 20  # each component in 0..40
        mode = int(np.bincount((q[:, 0] * 41 + q[:, 1]) * 41 + q[:, 2]).argmax())  # the most common cell
        dom = _unit((np.array([mode // (41 * 41), (mode // 41) % 41, mode % 41]) - 20) * 0.05)
        mask[f] = cover[f] & (_angle_deg(n[f], dom) < within_deg)
        means.append(_unit(n[f][mask[f]].mean(axis=0)) if np.count_nonzero(mask[f]) >= MIN_FLOOR_PIXELS else None)
    return mask, means


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the direction of ``a`` to that of ``b`` (3×3; Rodrigues)."""
    a, b = _unit(np.asarray(a, np.float64)), _unit(np.asarray(b, np.float64))
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1.0 + 1e-9:  # opposite: a half turn about any axis ⟂ a
        axis = _unit(np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]))
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


@dataclass
class LevelFloor:
    """Turn each frame's estimated floor to face world up (module docstring). ``max_turn_deg``: the
    largest correction made (chosen on the tuning split: 25° at first; 30° since 2026-12-20, when
    flattening made the turn worth more: tuning 11.51° → 11.35°, no tuning frame needs 30–50°, the
    held-out split has no frame between 25° and 30°); ``within_deg`` /
    ``min_up``: the floor mask (:func:`floor_mask`); ``flatten``: the turned floor pixels take world
    up exactly (lengths kept) rather than keeping their turned per-pixel directions."""

    max_turn_deg: float = 30.0
    within_deg: float = 12.0
    min_up: float = 0.3
    flatten: bool = True

    def __call__(self, normal: np.ndarray, cover: np.ndarray, rotations: np.ndarray) -> tuple[np.ndarray, list]:
        """``normal [F, H, W, 3]`` (unpremultiplied), ``cover [F, H, W]`` bool, ``rotations [F, 3, 3]``
        camera-to-world → (the normals with every trusted frame's floor turned, per frame the turn in
        degrees or None where the frame was left alone)."""
        out, turns, _ = self.level(normal, cover, rotations)
        return out, turns

    def level(self, normal: np.ndarray, cover: np.ndarray, rotations: np.ndarray) -> tuple[np.ndarray, list, np.ndarray]:
        """:meth:`__call__` and the floor mask ``[F, H, W]`` of the frames it turned (False elsewhere)."""
        normal = np.asarray(normal, np.float32)
        mask, means = floor_mask(normal, cover, self.within_deg, self.min_up)
        out = normal.copy()
        turns: list = []
        for f in range(normal.shape[0]):
            up = np.asarray(rotations[f], np.float64).T @ WORLD_UP  # world up in this frame's camera space
            turn = None if means[f] is None else float(_angle_deg(means[f], up))
            if turn is None or turn > self.max_turn_deg:
                turns.append(None)
                mask[f] = False
                continue
            sel = mask[f]
            if self.flatten:  # one plane: up, at each pixel's own length (its coverage)
                out[f][sel] = (np.linalg.norm(normal[f][sel].astype(np.float64), axis=-1, keepdims=True)
                               * up).astype(np.float32)
            else:  # the one rotation taking the floor's mean to up
                out[f][sel] = (normal[f][sel].astype(np.float64) @ rotation_between(means[f], up).T).astype(np.float32)
            turns.append(turn)
        return out, turns, mask


@dataclass
class FloorPlaneDepth:
    """The levelled floor's depth made the plane its normal defines (the level-floor stage's second
    step; issue 12). With the camera known, a level floor seen through pixel ray d (unit, camera
    space) lies at view depth Z = c / (n · d̃), d̃ = d / (−d_z) the ray at unit depth, n the floor's
    camera-space normal Rᵀ·up and c < 0 the (unknown) camera height. Decomposed depth is relative —
    an affine image a·Z + b of the truth at best — so per frame the floor pixels' estimate is fitted
    as A·g + b with g = 1/(n · d̃) (least squares, then again without the worst ``trim`` of the
    residuals), and replaced by the fit. A frame is left alone where the fit does not explain the
    estimate (correlation below ``min_corr``: the estimate does not see a receding floor there) or
    where its slope has the wrong sign (depth that falls with distance). Objects keep their depth."""

    trim: float = 0.2
    min_corr: float = 0.85  # chosen on the tuning split (experiments/floor_plane_check.py, 2026-12-20)

    def __call__(self, depth: np.ndarray, mask: np.ndarray, rotations: np.ndarray, fovs) -> tuple[np.ndarray, list]:
        """``depth [F, H, W, 1]`` (unpremultiplied relative Z), ``mask [F, H, W]`` the levelled floor
        (:meth:`LevelFloor.level`), ``rotations [F, 3, 3]`` camera-to-world, ``fovs`` vertical field
        of view per frame (degrees) → (the depth with each fitted frame's floor replaced, per frame
        the fit's correlation or None where the frame was left alone)."""
        from diffren.runtime.shading.classic import camera_rays

        depth = np.asarray(depth, np.float32)
        out = depth.copy()
        F, H, W = depth.shape[:3]
        fits: list = []
        for f in range(F):
            up = np.asarray(rotations[f], np.float64).T @ WORLD_UP
            d = camera_rays(H, W, float(fovs[f]))
            nd = d @ up  # < 0: the ray heads down into a floor below the camera
            z = depth[f, ..., 0].astype(np.float64)
            sel = np.asarray(mask[f], bool) & (nd < -1e-3) & (z > 0)
            if np.count_nonzero(sel) < MIN_FLOOR_PIXELS:
                fits.append(None)
                continue
            g = (-d[..., 2] / nd)[sel]  # 1 / (n · d̃)
            y = z[sel]
            keep = np.ones(g.shape, bool)
            for _ in range(2):
                A = np.stack([g[keep], np.ones(np.count_nonzero(keep))], -1)
                coef = np.linalg.lstsq(A, y[keep], rcond=None)[0]
                r = np.abs(g * coef[0] + coef[1] - y)
                keep = r <= np.quantile(r, 1.0 - self.trim)
            fit = g * coef[0] + coef[1]
            corr = float(np.corrcoef(fit, y)[0, 1]) if np.ptp(fit) > 0 and np.ptp(y) > 0 else 0.0
            # c < 0 and g < 0 below the horizon: a receding floor has A = a·c with a > 0, i.e. A < 0
            if coef[0] >= 0 or not corr >= self.min_corr:
                fits.append(None)
                continue
            out[f, ..., 0][sel] = np.clip(fit, y.min(), y.max()).astype(np.float32)
            fits.append(corr)
        return out, fits


@dataclass
class LevelFloorRecord:
    """What the level-floor stage did: per frame the floor's turn in degrees (None: left alone) and, where
    depth was estimated and a floor was turned, per frame the plane fit's correlation (None: left alone)."""

    turns: list
    plane_fits: list | None = None
    key = "level_floor"

    def to_json(self) -> dict:
        rec = {"turn_deg": [None if t is None else round(t, 2) for t in self.turns],
               "how": "floor turned to face world up +Y (runtime/ground.py)"}
        if self.plane_fits is not None:
            rec["plane_depth_corr"] = [None if c is None else round(c, 3) for c in self.plane_fits]
            rec["how"] += "; its depth the plane of that normal, fitted per frame"
        return rec


class LevelFloorStage:
    """The level floor as a post-stage, ``stage(buffers, ctx) -> (buffers, record)`` (runtime/stages/base.py):
    with ``ctx.options.level_floor == "auto"``, where the clip's cameras are known for every frame and the
    normal is estimated, :class:`LevelFloor` (``level``) turns each frame's floor, then, where depth is
    estimated too, :class:`FloorPlaneDepth` (``plane``) makes the turned floor's depth its plane."""

    key = "level_floor"

    def __init__(self, level: LevelFloor | None = None, plane: FloorPlaneDepth | None = None):
        self.level = level if level is not None else LevelFloor()
        self.plane = plane if plane is not None else FloorPlaneDepth()

    def __call__(self, buffers: dict, ctx) -> tuple[dict, LevelFloorRecord | None]:
        est, alpha = split_alpha(buffers)
        rotations = camera_rotations(ctx.cameras, ctx.n_frames) if ctx.options.level_floor == "auto" else None
        if rotations is None or "normal" not in est:
            return buffers, None
        with ctx.timer.stage("level floor"):  # the floor turned to face world up
            cover = (alpha[..., 0] > 0.5) if alpha is not None else np.linalg.norm(est["normal"], axis=-1) > 0.5
            est["normal"], turns, floor = self.level.level(est["normal"], cover, rotations)
            record = LevelFloorRecord(turns)
            if "depth" in est and floor.any():  # the known camera also fixes the floor's depth profile
                est["depth"], record.plane_fits = self.plane(est["depth"], floor, rotations,
                                                             camera_fovs(ctx.cameras, ctx.n_frames))
        return with_alpha(est, alpha), record


__all__ = ("FloorPlaneDepth", "LEVEL_FLOOR_MODES", "LevelFloor", "LevelFloorRecord", "LevelFloorStage",
           "MIN_FLOOR_PIXELS", "WORLD_UP", "floor_mask", "rotation_between")
