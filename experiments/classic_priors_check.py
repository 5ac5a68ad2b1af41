"""What classic priors can still add to the default (det.) decomposition, measured (issue 12; 2026-12-20).

Each check runs the shipped decomposition (the clip's coverage and cameras given, as ``diffren eval``
does) on every clip of a split, applies one classic alternative, and scores it with Table 3's
protocol or the region split of experiments/normal_error_regions.py (true floor / the rest, from the
ground-truth normals). One shipped (the albedo gain's per-pixel residual, ``pixel-limit``); the
tables say why the others did not.

* ``floor-roughness`` — the floor's roughness as one number per clip, fitted through the classic
  renderer (runtime/hints.py ``preview_render``, the clip's own env map): for each roughness on a grid
  the floor is rendered, its albedo gain per channel fitted (median of the ratio, as
  runtime/albedo_gain.py does), and the roughness with the least mean |log(1 + render) − log(1 + V)|
  over the floor wins. ``--oracle``: every other buffer is the truth (albedo, normals, depth,
  metallic, the true floor mask): if this cannot find the floor's roughness, no estimate will.
* ``intrinsic-ratio`` — the albedo corrected per pixel by the classic renderer's shading: with P₁
  the render of the (gained) estimate and P₀ that with albedo 0, the albedo × (V − P₀)/(P₁ − P₀),
  clipped to [1/c, c], on the levelled floor only or on every covered pixel; and the ratio's low
  (Gaussian σ px) and high (the rest, floor only) frequencies alone.
* ``pixel-limit`` — the albedo gain's per-pixel residual (runtime/albedo_gain.py ``pixel_limit``,
  which shipped from this check: 1.5, chosen on the tuning split) at several limits and with a 3×3
  median of the ratio against the frames' noise.
* ``ratio-relight`` — relighting that keeps the frames' own residual against the forward renderer
  under their own light (relit = F(new) · (V / F(old))^w, whole or by frequency band); needs relit
  twins (``diffren synth … --relit``).
* ``normals-from-shape`` — object normals (off the true floor) from shape cues: the object mask
  inflated (a circular profile over its distance transform: shape from contour), with the true and
  the estimated mask, alone and blended with the estimate; and normals back-projected from the
  decoded depth (with the per-frame affine map to the true depth given: an oracle of the depth's
  scale and shift), raw and Gaussian-smoothed, alone and blended; the true depth as the check.
* ``refine-variants`` — the edge refinement (runtime/refine.py) with the normals' interior kept (a
  pixel keeps its own value in proportion to its confidence c^p) or with the estimated normal added
  to the range kernel's guide (σ_n): whether the refinement's flattening within texture cells, which
  the pictures show as facets on textured objects, costs accuracy.

    python experiments/classic_priors_check.py CHECK SPLIT [--max-clips N] [--oracle] [--out results/stage14/…md]
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from normal_error_regions import regions
from diffren.runtime.eval import metrics
from diffren.runtime.stages.albedo_gain import AlbedoGain, albedo_renders
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.shading.classic import camera_rays
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import gbuffer_scores, list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.stages.ground import floor_mask
from diffren.runtime.geometry import camera_fovs
from diffren.runtime.pipelines.renderer import Renderer
from diffren.runtime.stages.refine import EdgeRefine

ROUGHNESS_GRID = np.round(np.linspace(0.1, 1.0, 10), 2)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-8)


def _true(c):
    a = c.buffers["alpha"]
    cov = a[..., 0] > 0.5
    gt = _unit(c.buffers["normal"])
    _, floor, _ = regions(gt, cov)
    return a, cov, gt, floor


def _table(title: str, cols: list[str], rows: list[dict], fmt: str = "{:.2f}") -> list[str]:
    out = [title, "", "| clip | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for x in rows:
        out.append(f"| {x['clip']} | " + " | ".join(fmt.format(x[k]) if isinstance(x[k], float) else str(x[k])
                                                    for k in cols) + " |")
    m = {k: float(np.nanmean([x[k] for x in rows])) for k in cols if isinstance(rows[0][k], float)}
    out.append("| **mean** | " + " | ".join(f"**{fmt.format(m[k])}**" if k in m else "" for k in cols) + " |")
    return out


def _lowpass(x: np.ndarray, cov: np.ndarray, s: float) -> np.ndarray:
    w = cov.astype(np.float32)
    return np.stack([np.stack([cv2.GaussianBlur(x[f, ..., ch] * w[f], (0, 0), s) for ch in range(3)], -1)
                     / np.maximum(cv2.GaussianBlur(w[f], (0, 0), s), 1e-6)[..., None] for f in range(len(x))])


# --------------------------------------------------------------------------- floor roughness


def floor_roughness(r: Renderer, split: str, clips: int | None, oracle: bool) -> list[str]:
    rows = []
    for d in list_clips(split)[:clips]:
        c = read_clip(d)
        a, cov, _, floor = _true(c)
        if floor.sum() < 500:
            continue
        truth = float(np.median((c.buffers["roughness"][..., 0] / np.maximum(a[..., 0], 1e-6))[floor]))
        if oracle:
            gb, fm = {k: c.buffers[k] for k in GBUFFERS + ("alpha",)}, floor
        else:
            gb = r.decompose(c.buffers["rgb"], GBUFFERS, det=True, alpha=a, cameras=c.cameras)
            gb["alpha"] = a
            fm = floor_mask(gb["normal"], cov)[0] & cov
        V = c.buffers["rgb"]
        est = float(np.median((gb["roughness"][..., 0] / np.maximum(a[..., 0], 1e-6))[fm]))
        errs = []
        for rough in ROUGHNESS_GRID:
            g = dict(gb)
            g["roughness"] = np.where(fm[..., None], rough * a, gb["roughness"]).astype(np.float32)
            P1, P0 = albedo_renders(g, c.env, c.cameras, c.env_to_world)
            D = P1 - P0
            ok = fm[..., None] & (D > 1e-4)
            gain = np.array([np.median(((V - P0)[..., ch] / np.where(ok, D, 1.0)[..., ch])[ok[..., ch]]) for ch in range(3)])
            pred = np.maximum(P0 + gain * D, 0.0)
            errs.append(float(np.mean(np.abs(np.log1p(pred[fm]) - np.log1p(np.maximum(V[fm], 0.0))))))
        fit = float(ROUGHNESS_GRID[int(np.argmin(errs))])
        rows.append({"clip": d.name, "truth": truth, "estimate": est, "fit": fit, "residual at the fit": min(errs),
                     "residual at the truth's grid point": errs[int(np.argmin(np.abs(ROUGHNESS_GRID - truth)))]})
        print(rows[-1], flush=True)
    t, e, f = (np.array([x[k] for x in rows]) for k in ("truth", "estimate", "fit"))
    rm = lambda p: float(np.sqrt(np.mean((p - t) ** 2)))  # noqa: E731
    return (_table(f"Floor roughness per clip ({'oracle: every other buffer true' if oracle else 'the estimate'}); "
                   f"grid {ROUGHNESS_GRID.tolist()}:", ["truth", "estimate", "fit", "residual at the fit",
                                                       "residual at the truth's grid point"], rows, "{:.3f}")
            + ["", f"Over {len(rows)} clips: RMSE of the estimate {rm(e):.3f}, of the fit {rm(f):.3f}, of the split's "
               f"mean {rm(np.full_like(t, t.mean())):.3f}; correlation with the truth: estimate "
               f"{np.corrcoef(e, t)[0, 1]:+.2f}, fit {np.corrcoef(f, t)[0, 1]:+.2f}."])


# --------------------------------------------------------------------------- intrinsic ratio


def intrinsic_ratio(r: Renderer, split: str, clips: int | None) -> list[str]:
    gain = AlbedoGain(pixel_limit=None)
    rows = []
    for d in list_clips(split)[:clips]:
        c = read_clip(d)
        a, cov, _, _ = _true(c)
        gt = {b: c.buffers[b] for b in GBUFFERS}
        est = r.decompose(c.buffers["rgb"], GBUFFERS, det=True, alpha=a, cameras=c.cameras)
        g, _ = gain(est, c.buffers["rgb"], c.env, c.cameras, c.env_to_world)
        V = c.buffers["rgb"]
        _, ratio, ok = gain._fit(g, V, c.env, c.cameras, c.env_to_world)  # the frames over the gained render
        ratio = np.where(ok, ratio, 1.0)
        fm = floor_mask(g["normal"], cov)[0] & cov
        variants = {"gain only": g["albedo"]}
        for where, m in (("floor", fm), ("all", cov)):
            for lim in (2.0, 4.0):
                variants[f"per pixel, {where}, ≤{lim:g}×"] = np.where(m[..., None], g["albedo"] * np.clip(ratio, 1 / lim, lim),
                                                                     g["albedo"])
        lr = np.log(np.clip(ratio, 0.25, 4.0)).astype(np.float32)
        for s in (2.0, 6.0):
            low = _lowpass(lr, cov, s)
            variants[f"low frequencies (σ {s:g} px), all"] = g["albedo"] * np.exp(low)
            variants[f"high frequencies (σ {s:g} px), floor"] = np.where(fm[..., None], g["albedo"] * np.exp(lr - low), g["albedo"])
        row = {"clip": d.name}
        for k, alb in variants.items():
            b = dict(g)
            b["albedo"] = np.minimum(alb, a).astype(np.float32)
            row[k] = gbuffer_scores(b, gt, a)["albedo_psnr"]
        rows.append(row)
        print(row, flush=True)
    return _table("Albedo PSNR (dB, Table 3's protocol) after the clip's albedo gain alone (runtime/albedo_gain.py, "
                  "pixel_limit=None), then per-pixel corrections by the classic renderer's shading:",
                  [k for k in rows[0] if k != "clip"], rows)


# --------------------------------------------------------------------------- the albedo gain's per-pixel limit


def pixel_limit(r: Renderer, split: str, clips: int | None) -> list[str]:
    """runtime/albedo_gain.py's per-pixel residual at several limits, and with a 3×3 median of the ratio."""
    limits = (None, 1.25, 1.5, 2.0, 3.0)
    keys = ("albedo_psnr", "albedo_si_psnr", "albedo_grey_chroma")
    rows = []
    for d in list_clips(split)[:clips]:
        c = read_clip(d)
        a = c.buffers["alpha"]
        gt = {b: c.buffers[b] for b in GBUFFERS}
        est = r.decompose(c.buffers["rgb"], GBUFFERS, det=True, alpha=a, cameras=c.cameras)
        args = (c.buffers["rgb"], c.env, c.cameras, c.env_to_world)
        row = {"clip": d.name}
        outs = {("gain only" if L is None else f"≤{L:g}×"): AlbedoGain(pixel_limit=L)(est, *args)[0] for L in limits}
        gains, ratio, ok = AlbedoGain()._fit(est, *args)  # the same ratio, 3×3-median filtered
        g = np.array([1.0 if x is None else x for x in gains], np.float32)
        res = np.where(ok, np.clip(ratio / g, 1 / 1.5, 1.5), 1.0).astype(np.float32)
        res = np.stack([cv2.medianBlur(np.ascontiguousarray(f), 3) for f in res])
        outs["≤1.5×, 3×3 median"] = dict(est, albedo=np.minimum(est["albedo"] * g * res, a).astype(np.float32))
        for name, b in outs.items():
            sc = gbuffer_scores(b, gt, a)
            row.update({f"{name}: {k}": float(sc.get(k, np.nan)) for k in keys})
        rows.append(row)
        print(d.name, flush=True)
    cols = [k for k in rows[0] if k != "clip"]
    m = {k: float(np.nanmean([x[k] for x in rows])) for k in cols}
    out = [f"Albedo (Table 3's protocol) after runtime/albedo_gain.py with each per-pixel limit; mean over {len(rows)} clips:",
           "", "| variant | PSNR | si-PSNR | grey chroma |", "|---|---|---|---|"]
    for name in dict.fromkeys(k.split(": ")[0] for k in cols):
        out.append(f"| {name} | " + " | ".join(f"{m[f'{name}: {k}']:.3f}" for k in keys) + " |")
    return out


# --------------------------------------------------------------------------- normals from shape


def inflate(mask: np.ndarray) -> np.ndarray:
    """Camera-space normals ``[H, W, 3]`` of a mask inflated with a circular profile: height
    h = √(2Rd − d²) over the distance d to the outline (R: the component's largest d)."""
    m8 = mask.astype(np.uint8)
    d = cv2.distanceTransform(cv2.copyMakeBorder(m8, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0), cv2.DIST_L2, 5)
    d = d[1:-1, 1:-1].astype(np.float64)
    n_lab, lab = cv2.connectedComponents(m8)
    h = np.zeros_like(d)
    for k in range(1, n_lab):
        sel = lab == k
        R = d[sel].max()
        h[sel] = np.sqrt(np.maximum(2 * R * d[sel] - d[sel] ** 2, 0.0))
    g_row, g_col = np.gradient(h)  # image rows grow downward: camera y = −row
    return _unit(np.stack([-g_col, g_row, np.ones_like(h)], -1)) * mask[..., None]


def normals_from_depth(Z: np.ndarray, fov: float, mask: np.ndarray, smooth: float = 0.0) -> np.ndarray:
    """Camera-space normals of view depth ``Z [H, W]`` back-projected through the pinhole of ``fov``."""
    H, W = Z.shape
    d = camera_rays(H, W, fov)
    if smooth > 0:
        w = mask.astype(np.float32)
        Z = cv2.GaussianBlur((Z * w).astype(np.float32), (0, 0), smooth) / np.maximum(cv2.GaussianBlur(w, (0, 0), smooth), 1e-6)
    P = d / (-d[..., 2:3]) * Z[..., None]
    px, py = np.zeros_like(P), np.zeros_like(P)
    px[:, 1:-1], py[1:-1] = P[:, 2:] - P[:, :-2], P[:-2] - P[2:]  # +x right, +y up
    return _unit(np.cross(px, py))


def normals_from_shape(r: Renderer, split: str, clips: int | None) -> list[str]:
    rows = []
    for d in list_clips(split)[:clips]:
        c = read_clip(d, load_env=False)
        a, cov, gt, floor = _true(c)
        rest = cov & ~floor
        if not rest.any():
            continue
        est = r.decompose(c.buffers["rgb"], ("normal", "depth"), det=True, alpha=a, cameras=c.cameras)
        n = _unit(est["normal"])
        score = lambda x: metrics.angular_error_deg(x, gt, rest)  # noqa: E731
        row = {"clip": d.name, "estimate": score(n)}
        masks = {"true mask": rest, "estimated mask": cov & ~(floor_mask(est["normal"], cov)[0])}
        for name, m in masks.items():
            inf = np.stack([inflate(m[f]) for f in range(c.frames)])
            row[f"inflated, {name}"] = score(np.where(m[..., None], inf, n))
            row[f"30 % inflated, {name}"] = score(np.where(m[..., None], _unit(0.3 * inf + 0.7 * n), n))
        fovs = camera_fovs(c.cameras, c.frames)
        Zt = c.buffers["depth"][..., 0] / np.maximum(a[..., 0], 1e-6)
        Ze = est["depth"][..., 0] / np.maximum(a[..., 0], 1e-6)
        row["from the true depth"] = score(np.stack([normals_from_depth(Zt[f], fovs[f], cov[f]) for f in range(c.frames)]))
        Za = np.zeros_like(Ze)
        for f in range(c.frames):  # the oracle affine map of the relative depth to the truth
            A = np.stack([Ze[f][cov[f]], np.ones(int(cov[f].sum()))], 1)
            (s, o), *_ = np.linalg.lstsq(A, Zt[f][cov[f]], rcond=None)
            Za[f] = s * Ze[f] + o
        for sm in (0.0, 3.0):
            nz = np.stack([normals_from_depth(Za[f], fovs[f], cov[f], sm) for f in range(c.frames)])
            row[f"from the decoded depth, σ {sm:g} px"] = score(nz)
            row[f"50 % from the decoded depth, σ {sm:g} px"] = score(_unit(0.5 * nz + 0.5 * n))
        rows.append(row)
        print(row, flush=True)
    return _table("Mean angular error (°) of the normals off the true floor (objects), the estimate as shipped and "
                  "with shape cues:", [k for k in rows[0] if k != "clip"], rows)


# --------------------------------------------------------------------------- refinement variants


@dataclass(frozen=True)
class KeepInterior(EdgeRefine):
    """The edge refinement, then each normal keeps c^power of its own value (c: its confidence)."""

    power: float = 1.0

    def __call__(self, buffers, rgb, coverage=None, threads=1):
        res = EdgeRefine.__call__(self, buffers, rgb, coverage, threads)
        if "normal" in buffers:
            x = np.asarray(buffers["normal"], np.float32)
            c = self.confidence(x)[..., None] ** np.float32(self.power)
            res["normal"] = _unit(c * x + (1.0 - c) * res["normal"]).astype(np.float32)
        return res


@dataclass(frozen=True)
class NormalRange(EdgeRefine):
    """The edge refinement with the normals' range kernel also on the estimated normal (σ_n)."""

    sigma_n: float = 0.2

    def __call__(self, buffers, rgb, coverage=None, threads=1):
        res = EdgeRefine.__call__(self, {k: v for k, v in buffers.items() if k != "normal"}, rgb, coverage, threads)
        if "normal" in buffers:
            n = np.asarray(buffers["normal"], np.float32)
            out = np.empty_like(n)
            for f0 in range(0, len(n), 2):
                sl = slice(f0, f0 + 2)
                guide = np.concatenate([self.guide(rgb[sl]), n[sl] * np.float32(self.sigma_range / self.sigma_n)], -1)
                c = self.confidence(n[sl], None if coverage is None else coverage[sl])[..., None]
                s = self._pass(self._pass(np.concatenate([n[sl] * c, c], -1), guide, 2), guide, 1)
                out[sl] = _unit(s[..., :3] / np.maximum(s[..., 3:4], 1e-12))
            res["normal"] = out
        return res


def refine_variants(r: Renderer, split: str, clips: int | None) -> list[str]:
    base = r.decomposer.edges
    variants = {"none": None, "edges (shipped)": base}
    variants.update({f"interior kept, c^{p:g}": KeepInterior(power=p) for p in (0.5, 1.0, 2.0)})
    variants.update({f"normal in the range kernel, σ_n {s:g}": NormalRange(sigma_n=s) for s in (0.1, 0.2, 0.4)})
    rows = []
    for d in list_clips(split)[:clips]:
        c = read_clip(d, load_env=False)
        a, cov, gt, floor = _true(c)
        row = {"clip": d.name}
        for name, e in variants.items():
            r.decomposer.edges = base if e is None else e
            n = r.decompose(c.buffers["rgb"], ("normal",), det=True, alpha=a, cameras=c.cameras,
                            refine="none" if e is None else "edges")["normal"]
            row[name] = metrics.angular_error_deg(n, gt, cov)
        r.decomposer.edges = base
        rows.append(row)
        print(row, flush=True)
    return _table("Mean angular error (°) of the normals over covered pixels (Table 3's metric; normals decoded alone):",
                  list(variants), rows)


# --------------------------------------------------------------------------- ratio relighting


def ratio_relight(r: Renderer, split: str, clips: int | None) -> list[str]:
    """Relighting as `relight` runs (det. buffers, albedo gain, `fast`) against the relit twin, and the
    frames' own residual against the forward render under their own light carried over: relit =
    F(new) · q^w, q = V / F(old) clipped to [1/4, 4], whole or split into its low (Gaussian σ px over
    the coverage, in log) and high frequencies with their own weights."""
    from diffren.runtime.eval.evaluate import image_scores
    from diffren.runtime.pipelines.renderer import QUALITY_PRESETS

    fast = QUALITY_PRESETS["fast"]
    rows = []
    for d in list_clips(split)[:clips]:
        twin = d.with_name(d.name + ".relit")
        if not twin.is_dir():
            continue
        c, t = read_clip(d), read_clip(twin)
        a, V = c.buffers["alpha"], c.buffers["rgb"]
        est = r.decompose(V, GBUFFERS, det=True, alpha=a, cameras=c.cameras)
        est = r.gain(est, V, c.env, c.cameras, c.env_to_world)[0]
        F = lambda env, e2w: r.render(dict(est), env, c.cameras, e2w, steps=fast.steps, sampler=fast.sampler,  # noqa: E731
                                      seed=0, hint_quality=fast.hints)
        new, old = F(t.env, t.env_to_world), F(c.env, c.env_to_world)
        cov = a[..., 0] > 0.5
        lq = np.log(np.clip(V / np.maximum(old, 1e-6), 0.25, 4.0)).astype(np.float32)
        out = {"direct (shipped)": new}
        for w in (0.25, 0.5, 1.0):
            out[f"q^{w:g}"] = np.where(cov[..., None], new * np.exp(w * lq), new)
        for sg in (1.0, 4.0):
            lf = _lowpass(lq, cov, sg)
            for whf, wlf in ((0.5, 0.0), (1.0, 0.0), (0.5, 0.25)):
                out[f"σ {sg:g}: high^{whf:g} low^{wlf:g}"] = np.where(cov[..., None], new * np.exp(whf * (lq - lf) + wlf * lf), new)
        row = {"clip": d.name}
        for k, v in out.items():
            row[k] = float(image_scores(v, t.buffers["rgb"], t.buffers["alpha"])["psnr"])
        rows.append(row)
        print(row, flush=True)
    cols = [k for k in rows[0] if k != "clip"]
    base = np.array([x["direct (shipped)"] for x in rows])
    out = [f"Relighting PSNR (dB, Table 2's protocol) against the relit twin; {len(rows)} clips:", "",
           "| variant | mean | change | worst clip's change | clips better |", "|---|---|---|---|---|"]
    for k in cols:
        v = np.array([x[k] for x in rows])
        out.append(f"| {k} | {v.mean():.3f} | {v.mean() - base.mean():+.3f} | {np.min(v - base):+.2f} | "
                   f"{int(np.sum(v > base))}/{len(v)} |")
    return out


CHECKS = {"floor-roughness": floor_roughness, "ratio-relight": ratio_relight, "intrinsic-ratio": intrinsic_ratio, "pixel-limit": pixel_limit,
          "normals-from-shape": normals_from_shape, "refine-variants": refine_variants}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("check", choices=sorted(CHECKS))
    ap.add_argument("split")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--oracle", action="store_true", help="floor-roughness: every other buffer from the truth")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    r = Renderer(load_bundle(a.bundle))
    kw = {"oracle": a.oracle} if a.check == "floor-roughness" else {}
    lines = CHECKS[a.check](r, a.split, a.max_clips, **kw)
    text = "\n".join([f"`python experiments/classic_priors_check.py {a.check} {a.split}{' --oracle' if a.oracle else ''}`; "
                      f"shipped bundle, det. decomposition with the clip's coverage and cameras; CPU {isa_summary()}.", ""]
                     + lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
