"""The real domain's data (paper §4.3 "real-world auto-labeling"; DESIGN §4 "Real domain").

1. :func:`make_real_clips` — "real videos" from real photographs. No video dataset can be
   fetched here, so the photographs scikit-image ships (``skimage.data``: astronaut,
   coffee, chelsea, rocket, the Middlebury motorcycle stereo pair) become short clips by
   a slow virtual camera pan + zoom: a crop window whose centre and size move linearly
   across the photo, resampled to ``size × size`` with OpenCV. The photo is first
   area-downsampled so the largest window is at most 1.25× the output (bilinear warps
   after that do not alias), then every frame is an affine warp at sub-pixel positions
   (smooth motion, no integer-crop jitter). sRGB values are linearised with
   :func:`runtime.encodings.srgb_decode` (× ``exposure``, default 1: a white pixel is
   radiance 1; the synthetic training clips' radiance has its 95th percentile near 0.5
   and the median of these photos is ≈ 0.2, the same range). Clips carry R,G,B only
   (no G-buffers, no coverage, no env), identity cameras with a vertical FOV that
   narrows as the window shrinks (a zoom), and their provenance in clip.json.

2. :func:`pseudo_label` — auto-labels: the inverse model run through the *runtime*
   (:meth:`runtime.pipeline.Renderer.decompose`, all five buffers; the deterministic
   one-step model when the bundle has it, else ``steps`` Euler steps), written into the
   clips (+ coverage A from the decoded normal), then a lighting fit per clip.

3. :func:`fit_sh_irradiance` — the lighting fit that stands in for the paper's
   DiffusionLight: the diffuse image model of runtime/classic.py,
   I(p) ≈ ρ(p)·E(n_p)/π with E(n) = sh9_basis(n) @ c (c = SH9 *irradiance* coefficients,
   [9, 3]; ρ = albedo·(1 − metallic), the split-sum diffuse colour), solved per colour
   channel by linear least squares over covered, unsaturated pixels of all frames
   (world = camera space: the clips' cameras are the identity), with a small Tikhonov
   term (a flat wall constrains few SH directions). :func:`sh_to_env` turns the fit into
   an equirect radiance map: L_lm = c_lm / Â_l (Ramamoorthi & Hanrahan 2001,
   Â = π, 2π/3, π/4), evaluated at the texel directions of DESIGN §3.3, clamped ≥ 0 —
   stored as the clip's env.exr. Residuals of the fit (and of the image re-lit by the
   clamped map's own SH irradiance) go into clip.json ``pseudo_label`` and a summary.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from diffren.runtime.shading.classic import _SH_BAND, prepare_env, sh9_basis
from diffren.runtime.encodings import equirect_directions, srgb_decode
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS, Camera, Clip, read_clip, write_clip

from .data import list_clips, log

#: Photographic (non-synthetic, non-microscopy) colour images of skimage.data.
PHOTOS: tuple[str, ...] = ("astronaut", "coffee", "chelsea", "rocket", "motorcycle_left", "motorcycle_right")
REAL_FOV_Y_DEG = 36.0  # FOV of frame 0's window (the synthetic clips' cameras span ≈ 31–37°)
ENV_SIZE = (64, 128)  # (H, W) of the env map made from the SH fit


def load_photo(name: str) -> np.ndarray:
    """An sRGB photo of skimage.data as uint8 ``[H, W, 3]``."""
    import skimage.data as sd

    if name in ("motorcycle_left", "motorcycle_right"):
        left, right, _ = sd.stereo_motorcycle()
        img = left if name == "motorcycle_left" else right
    elif name in PHOTOS:
        img = getattr(sd, name)()
    else:
        raise DiffrenError(f"unknown photo '{name}'; choose from {', '.join(PHOTOS)}")
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise DiffrenError(f"skimage.data.{name}: expected an RGB uint8 image, got {img.dtype} {img.shape}")
    return img


# --------------------------------------------------------------------------- 1. clips from photos


def camera_path(height: int, width: int, frames: int, rng: np.random.Generator,
                pan: float = 0.1, zoom: float = 0.1) -> list[tuple[float, float, float]]:
    """Square crop windows (cx, cy, side) in photo pixels: linear pan of up to ``pan`` of the
    shorter side and a zoom of up to ``zoom`` (in or out), all inside the photo. With the
    defaults and 8 frames the view moves ≲ 2.5 output pixels a frame (of 128)."""
    short = min(height, width)
    s0 = short * rng.uniform(0.55, 0.8)
    s1 = s0 * (1.0 + rng.uniform(-zoom, zoom))
    s_max = max(s0, s1)
    d = rng.normal(size=2)
    d *= rng.uniform(0.5, 1.0) * pan * short / max(np.linalg.norm(d), 1e-9)
    lo = np.array([s_max / 2, s_max / 2])  # window centres that keep the largest window inside
    hi = np.array([width - s_max / 2, height - s_max / 2])
    room = hi - lo
    d = d * min(1.0, float(np.min(np.where(np.abs(d) > 0, room / np.maximum(np.abs(d), 1e-9), np.inf))))
    a0, a1 = lo + np.maximum(-d, 0.0), hi - np.maximum(d, 0.0)  # c0 range so that c0 + d stays inside
    c0 = a0 + rng.random(2) * (a1 - a0)
    c1 = c0 + d
    out = []
    for f in range(frames):
        t = f / max(frames - 1, 1)
        c = (1 - t) * c0 + t * c1
        out.append((float(c[0]), float(c[1]), float((1 - t) * s0 + t * s1)))
    return out


def render_pan(photo: np.ndarray, windows, size: int) -> np.ndarray:
    """Frames ``[F, size, size, 3]`` (photo dtype → float32 in [0, 1]) of the crop windows."""
    import cv2

    img = np.asarray(photo, np.float32) / (255.0 if photo.dtype == np.uint8 else 1.0)
    s_min = min(w[2] for w in windows)
    k = min(1.0, 1.25 * size / s_min)  # pre-downsample: every window ≤ 1.25× the output
    if k < 1.0:
        img = cv2.resize(img, (max(1, round(img.shape[1] * k)), max(1, round(img.shape[0] * k))),
                         interpolation=cv2.INTER_AREA)
    frames = []
    for cx, cy, side in windows:
        a = side * k / size  # photo pixels per output pixel
        # output pixel centre (u + 0.5) ↦ photo point c + (u + 0.5 − size/2)·a, in pixel-centre coordinates
        M = np.array([[a, 0.0, cx * k - 0.5 - a * (size / 2 - 0.5)],
                      [0.0, a, cy * k - 0.5 - a * (size / 2 - 0.5)]], np.float64)
        frames.append(cv2.warpAffine(img, M, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=cv2.BORDER_REFLECT))
    return np.clip(np.stack(frames), 0.0, 1.0)


def make_real_clips(out_dir, photos=PHOTOS, clips_per_photo: int = 2, frames: int = 8, size: int = 128,
                    seed: int = 0, exposure: float = 1.0, fps: float = 8.0) -> list[Path]:
    """Write ``clips_per_photo`` pan/zoom clips per photo into ``out_dir/<photo>_<k>`` (RGB only)."""
    if frames < 1 or size < 8:
        raise DiffrenError(f"need frames ≥ 1 and size ≥ 8, got {frames}, {size}")
    if not (math.isfinite(exposure) and exposure > 0):
        raise DiffrenError(f"exposure must be > 0, got {exposure}")
    out_dir = Path(out_dir)
    written = []
    for pi, name in enumerate(photos):
        photo = load_photo(name)
        H, W = photo.shape[:2]
        for k in range(clips_per_photo):
            rng = np.random.default_rng([seed, pi, k])
            wins = camera_path(H, W, frames, rng)
            srgb = render_pan(photo, wins, size)
            rgb = (srgb_decode(srgb) * np.float32(exposure)).astype(np.float32)
            s0 = wins[0][2]
            t0 = math.tan(math.radians(REAL_FOV_Y_DEG) / 2)
            cams = [Camera(math.degrees(2 * math.atan(t0 * w[2] / s0)), np.eye(4)) for w in wins]
            meta = {"real": True, "source": f"skimage.data.{name}", "photo_size": [W, H],
                    "linearisation": "diffren.runtime.encodings.srgb_decode", "exposure": float(exposure),
                    "crop_windows": [[round(c, 2) for c in w] for w in wins], "seed": [int(seed), pi, k]}
            clip = Clip({"rgb": rgb}, cams, fps=fps, meta=meta)
            written.append(write_clip(out_dir / f"{name}_{k}", clip))
    log(f"wrote {len(written)} real clips ({frames} frames of {size}x{size}) into {out_dir}")
    return written


# --------------------------------------------------------------------------- 3. SH lighting fit


def sh_design(normals: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Per-channel design matrices ``[3, P, 9]``: ρ_c(p)/π · Y_k(n_p)."""
    Y = sh9_basis(np.asarray(normals, np.float64))  # [P, 9]
    return (np.asarray(rho, np.float64).T[:, :, None] / np.pi) * Y[None]


def fit_sh_irradiance(image: np.ndarray, normals: np.ndarray, rho: np.ndarray, ridge: float = 1e-3) -> tuple[np.ndarray, dict]:
    """Least-squares SH9 irradiance ``c [9, 3]`` with image ≈ ρ·(Y(n) @ c)/π.

    ``image``, ``rho`` [P, 3] linear; ``normals`` [P, 3] unit. ``ridge``: Tikhonov weight on
    the l ≥ 1 coefficients, relative to the mean diagonal of AᵀA (0 = plain least squares;
    the ambient l = 0 term is not shrunk). Returns (c, stats):
    rmse, relative rmse (÷ mean image), R² per channel, condition number of AᵀA.
    """
    I = np.asarray(image, np.float64)
    P = I.shape[0]
    if P < 9:
        raise DiffrenError(f"SH fit needs ≥ 9 covered pixels, got {P}")
    A = sh_design(normals, rho)  # [3, P, 9]
    coeffs = np.zeros((9, 3))
    conds = []
    for c in range(3):
        AtA = A[c].T @ A[c]
        lam = float(ridge) * float(np.trace(AtA)) / 9.0
        reg = np.diag([0.0] + [1.0] * 8)  # shrink the directional bands (l ≥ 1), never the ambient term
        coeffs[:, c] = np.linalg.solve(AtA + lam * reg, A[c].T @ I[:, c])
        conds.append(float(np.linalg.cond(AtA)))
    pred = np.einsum("cpk,kc->pc", A, coeffs)
    return coeffs, {**fit_residuals(I, pred), "cond": conds, "pixels": int(P), "ridge": float(ridge)}


def fit_residuals(image: np.ndarray, pred: np.ndarray) -> dict:
    err = pred - image
    rmse = float(np.sqrt(np.mean(err**2)))
    var = np.var(image, axis=0)
    r2 = [float(1.0 - np.mean(err[:, c] ** 2) / max(var[c], 1e-12)) for c in range(3)]
    return {"rmse": rmse, "rel_rmse": rmse / max(float(np.mean(image)), 1e-12), "r2": r2}


def sh_to_env(irradiance: np.ndarray, height: int = ENV_SIZE[0], width: int = ENV_SIZE[1]) -> tuple[np.ndarray, float]:
    """SH9 irradiance ``[9, 3]`` → equirect radiance map ``[H, W, 3]`` (L_lm = c_lm / Â_l, clamped ≥ 0).

    Returns (map, fraction of texel values the clamp changed)."""
    L = np.asarray(irradiance, np.float64) / _SH_BAND[:, None]
    env = sh9_basis(equirect_directions(height, width)) @ L
    clamped = float(np.mean(env < 0))
    return np.maximum(env, 0.0).astype(np.float32), clamped


def clip_fit_pixels(rgb, gb: dict, alpha, white: float | None = None, stride: int = 1):
    """(image, unit normals, diffuse colour) [P, 3] of covered (A > 0.5), unsaturated pixels.

    Buffers are premultiplied by A (DESIGN §3.2): divided out here. ``white``: the radiance
    of a clipped photo pixel (the clip's exposure); pixels with a channel ≥ 0.98·white are
    left out (clipping breaks the image model). ``stride``: keep every ``stride``-th pixel."""
    a = np.asarray(alpha, np.float64)[..., 0]
    rgb = np.asarray(rgb, np.float64)
    sat = np.max(rgb, axis=-1) >= 0.98 * white if white else np.zeros(a.shape, bool)
    n = np.asarray(gb["normal"], np.float64)
    nl = np.linalg.norm(n, axis=-1)
    m = (a > 0.5) & (nl > 1e-3) & ~sat & np.all(np.isfinite(rgb), axis=-1)
    idx = np.flatnonzero(m.ravel())[:: max(1, int(stride))]
    inv_a = 1.0 / a.ravel()[idx, None]
    normals = n.reshape(-1, 3)[idx] / nl.ravel()[idx, None]
    albedo = np.clip(np.asarray(gb["albedo"], np.float64).reshape(-1, 3)[idx] * inv_a, 0.0, 1.0)
    metal = np.clip(np.asarray(gb["metallic"], np.float64).reshape(-1, 1)[idx] * inv_a, 0.0, 1.0) \
        if "metallic" in gb else 0.0
    return rgb.reshape(-1, 3)[idx], normals, albedo * (1.0 - metal)


def fit_clip_lighting(rgb, gb: dict, alpha, ridge: float = 1e-3, env_size=ENV_SIZE,
                      white: float | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """SH fit of one clip (all frames; identity cameras) → (irradiance [9, 3], env map, report)."""
    img, normals, rho = clip_fit_pixels(rgb, gb, alpha, white)
    coeffs, stats = fit_sh_irradiance(img, normals, rho, ridge)
    env, clamped = sh_to_env(coeffs, *env_size)
    # what the stored (clamped) map gives back: its own SH irradiance, projected as the runtime does
    c_env = prepare_env(env).sh_irradiance
    pred_env = np.einsum("cpk,kc->pc", sh_design(normals, rho), c_env)
    report = {"fit": stats, "env_clamped_fraction": clamped, "env_refit": fit_residuals(img, pred_env),
              "covered_fraction": float(np.mean(np.asarray(alpha) > 0.5)),
              "sh_irradiance": np.round(coeffs, 6).tolist()}
    return coeffs, env, report


# --------------------------------------------------------------------------- 2. pseudo-labels


def pseudo_label(clips_dir, bundle_dir, out_dir, steps: int = 15, sampler: str = "euler", seed: int = 0,
                 det: bool | None = None, threads: int | None = None, ridge: float = 1e-3,
                 max_clips: int | None = None) -> dict:
    """Decompose every clip of ``clips_dir`` with the bundle's inverse model, fit its lighting,
    and write the labelled clip (RGB + five G-buffers + A + env.exr) to ``out_dir/<name>``.

    ``det``: None = the one-step model if the bundle has it. Returns a summary (per clip:
    seconds and the fit report; residual means) that is also written to
    ``out_dir/pseudo_label.json``.
    """
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    bundle = load_bundle(bundle_dir, threads=threads)
    use_det = bundle.has_graph("inverse_unet_det") if det is None else bool(det)
    rnd = Renderer(bundle)
    clips = list_clips(clips_dir)[:max_clips]
    if not clips:
        raise DiffrenError(f"{clips_dir}: holds no clip directories")
    out_dir = Path(out_dir)
    per_clip = {}
    for cdir in clips:
        t0 = time.perf_counter()
        clip = read_clip(cdir)
        clip.require("rgb")
        rgb = clip.buffers["rgb"]
        gb = rnd.decompose(rgb, GBUFFERS, steps=steps, sampler=sampler, seed=seed, det=use_det)
        t_dec = time.perf_counter() - t0
        alpha = gb.pop("alpha")
        white = clip.meta.get("exposure") if clip.meta.get("real") else None
        coeffs, env, rep = fit_clip_lighting(rgb, gb, alpha, ridge, white=white)
        bufs = {"rgb": rgb, **gb, "alpha": alpha}
        meta = dict(clip.meta)
        meta["pseudo_label"] = {"bundle": str(Path(bundle_dir).resolve()), "det": use_det,
                                "steps": None if use_det else int(steps), "sampler": None if use_det else sampler,
                                "seed": int(seed), "lighting": "SH9 least squares, image = albedo*(1-metallic)*E(n)/pi",
                                **rep}
        out = Clip(bufs, clip.cameras, fps=clip.fps, env=env, env_to_world=None, meta=meta)
        write_clip(out_dir / cdir.name, out)
        per_clip[cdir.name] = {"seconds": time.perf_counter() - t0, "decompose_seconds": t_dec,
                               "rel_rmse": rep["fit"]["rel_rmse"], "r2": rep["fit"]["r2"],
                               "env_refit_rel_rmse": rep["env_refit"]["rel_rmse"],
                               "env_clamped_fraction": rep["env_clamped_fraction"],
                               "covered_fraction": rep["covered_fraction"]}
        log(f"{cdir.name}: decomposed in {t_dec:.1f} s; SH fit rel. RMSE {rep['fit']['rel_rmse']:.3f} "
            f"(R² {np.mean(rep['fit']['r2']):.3f}), clamped env re-fit {rep['env_refit']['rel_rmse']:.3f}")
    summary = {"bundle": str(Path(bundle_dir).resolve()), "det": use_det, "clips": per_clip,
               "mean_rel_rmse": float(np.mean([v["rel_rmse"] for v in per_clip.values()])),
               "mean_r2": float(np.mean([np.mean(v["r2"]) for v in per_clip.values()])),
               "mean_env_refit_rel_rmse": float(np.mean([v["env_refit_rel_rmse"] for v in per_clip.values()]))}
    (out_dir / "pseudo_label.json").write_text(json.dumps(summary, indent=1))
    return summary
