#!/usr/bin/env python
"""Naive vs guided upsampling of the footage path (issue 13 part 2) → results/upsampling.md.

The same synth scenes are rendered at 128² and 512² (``diffren synth --seed S --frames 4
--spp 16 --relit``, clips 0…N−1 at both sizes; clip k is the same scene and cameras at both).
Scored against the 512² ground truth (runtime/evaluate.py ``gbuffer_scores``; radiance with
``image_scores``):

* **model**: the 512² frames through the footage path — area-downscaled to the models'
  128² (runtime/footage.py ``plan_geometry`` / ``Geometry.to_work``), decomposed by the
  bundle (det. one-step, the CLI's default; no coverage given, as for footage), every buffer
  brought back to 512² by each upsampler (``upsample_gbuffers``, the code the CLI runs);
* **oracle**: the 128² *ground-truth* buffers upsampled to 512² with the 512² frame as the
  guide — the upsampler's own error, without the model's;
* **relit**: the 128² relit ground truth (``clip_X.relit``: the same scene under another env
  map; oracle) or the bundle's 128² relighting of the downscaled input (decompose det. +
  render euler × 15 under the relit env; model), brought to 512² guided by the 512² input
  frame (the original light), vs the 512² relit ground truth; ``direct`` upsamples the relit
  frame (display space), ``ratio`` the ratio relit / input (``upsample_radiance``);
* **reference**: the model at its own 128² on the 128² render, vs the 128² ground truth.

"edges" columns restrict the metric to surface pixels within 3 px (at 512²) of an edge of
the ground truth (albedo, normal or coverage discontinuity), where upsamplers differ; the
other columns are over all surface pixels. The upsamplers' parameters were chosen on the
first seed (the sweep tables); the second seed is held out.

    python experiments/measure_upsampling.py [--seeds 900000,901000] [--clips 4] [--work /tmp/diffren_upsampling]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from diffren.runtime.io import footage as FT  # noqa: E402
from diffren.runtime.eval.evaluate import gbuffer_scores, image_scores  # noqa: E402
from diffren.runtime.io.formats import GBUFFERS, read_clip  # noqa: E402

METHODS = ("bilinear", "jbf", "guided", "jbu")
RELIT_METHODS = ("bilinear", "guided", "jbu")
COLS = [("albedo PSNR ↑", "albedo_psnr"), ("albedo si-PSNR ↑", "albedo_si_psnr"), ("normal ° ↓", "normal_angular_deg"),
        ("roughness RMSE ↓", "roughness_rmse"), ("metallic RMSE ↓", "metallic_rmse"),
        ("edges: albedo PSNR ↑", "edge_albedo_psnr"), ("edges: normal ° ↓", "edge_normal_angular_deg"),
        ("edges: roughness RMSE ↓", "edge_roughness_rmse")]
ND = {"roughness_rmse": 4, "metallic_rmse": 4, "edge_roughness_rmse": 4}


def synth(out: Path, res: int, clips: int, seed: int) -> None:
    if (out / "index.json").is_file() and len(list(out.glob("clip_*.relit"))) >= clips:
        return
    cmd = [sys.executable, "-m", "diffren.runtime.cli", "synth", "--out", str(out), "--clips", str(clips), "--seed", str(seed),
           "--res", str(res), "--frames", "4", "--spp", "16", "--relit", "--no-progress"]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True)


def edge_mask(gt: dict, alpha: np.ndarray, width: int = 3) -> np.ndarray:
    """Surface pixels within ``width`` px of an albedo / normal / coverage discontinuity of the GT."""
    import cv2

    out = np.zeros(alpha.shape[:3], bool)
    k = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
    for f in range(alpha.shape[0]):
        e = np.zeros(alpha.shape[1:3], np.float32)
        for b, thr in (("albedo", 0.04), ("normal", 0.15), ("alpha", 0.5)):
            x = gt[b][f] if b != "alpha" else alpha[f]
            gy, gx = np.abs(np.diff(x, axis=0, append=x[-1:])), np.abs(np.diff(x, axis=1, append=x[:, -1:]))
            e = np.maximum(e, ((gx.max(-1) > thr) | (gy.max(-1) > thr)).astype(np.float32))
        out[f] = cv2.dilate(e.astype(np.uint8), k) > 0
    return out & (alpha[..., 0] > 0.5)


def scores(pred: dict, gt: dict, alpha: np.ndarray, edges: np.ndarray) -> dict:
    s = gbuffer_scores(pred, gt, alpha)
    e = gbuffer_scores(pred, gt, alpha * edges[..., None])
    s.update({f"edge_{k}": v for k, v in e.items() if k in ("albedo_psnr", "normal_angular_deg", "roughness_rmse")})
    return s


def upsample_clip(lr: dict, guide_lr: np.ndarray, hi_rgb: np.ndarray, method: str) -> dict:
    out = {b: [] for b in lr}
    for f in range(hi_rgb.shape[0]):
        u = FT.upsample_gbuffers({b: lr[b][f] for b in lr}, guide_lr[f], FT.display(hi_rgb[f]), method)
        for b in lr:
            out[b].append(u[b])
    return {b: np.stack(v) for b, v in out.items()}


def mean_rows(rows: list[dict]) -> dict:
    keys = sorted({k for r in rows for k in r})
    return {k: float(np.nanmean([r[k] for r in rows if k in r])) for k in keys}


def fmt(v, nd=2):
    return "–" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"


class _Params:
    """Temporarily set runtime.footage's module parameters (the sweeps)."""

    def __init__(self, **kw):
        self.kw, self.old = kw, {}

    def __enter__(self):
        for k, v in self.kw.items():
            self.old[k] = getattr(FT, k)
            setattr(FT, k, v)

    def __exit__(self, *exc):
        for k, v in self.old.items():
            setattr(FT, k, v)


def _sweep_upsample(gt_lo, guide_lr, hi_rgb, method, params):
    with _Params(**params):
        out = {b: [] for b in gt_lo}
        for f in range(hi_rgb.shape[0]):
            gh = FT.display(hi_rgb[f])
            stack = np.concatenate([gt_lo[b][f] for b in gt_lo], -1)
            if method == "jbu":
                up = FT.jbu_upsample(stack, guide_lr[f], gh, FT.JBU_RADIUS, FT.JBU_SIGMA_S, FT.JBU_SIGMA_R)
            else:
                up = FT.guided_upsample(stack, guide_lr[f], gh, FT.GUIDED_RADIUS, FT.GUIDED_EPS)
            c = 0
            for b in gt_lo:
                n = gt_lo[b].shape[-1]
                out[b].append(up[..., c:c + n])
                c += n
    return {b: np.stack(v) for b, v in out.items()}


SWEEP = [("jbu", dict(JBU_RADIUS=r, JBU_SIGMA_S=s, JBU_SIGMA_R=sr)) for r in (1, 2) for s in (0.5, 1.0)
         for sr in (0.05, 0.1)] + [("guided", dict(GUIDED_RADIUS=r, GUIDED_EPS=e)) for r in (1, 2) for e in (1e-4, 1e-3)]


def measure(seed: int, lo_dir: Path, hi_dir: Path, clips: int, renderer, det: bool, sweep: bool) -> dict:
    rows = {k: [] for k in ("reference", *[f"model {m}" for m in METHODS], *[f"oracle {m}" for m in METHODS])}
    relit = {f"{who} {m} {mode}": [] for who in ("oracle", "model") for m in RELIT_METHODS
             for mode in ("direct", "ratio")}
    sw = {}
    times = {m: [] for m in METHODS}
    names = sorted(p.name for p in hi_dir.iterdir() if p.name.startswith("clip_") and not p.name.endswith(".relit"))
    for name in names[:clips]:
        hi, lo = read_clip(hi_dir / name), read_clip(lo_dir / name)
        gt_hi = {b: hi.buffers[b] for b in GBUFFERS}
        gt_lo = {b: lo.buffers[b] for b in (*GBUFFERS, "alpha")}
        alpha = hi.buffers["alpha"]
        edges = edge_mask(gt_hi, alpha)
        geo = FT.plan_geometry(hi.height, hi.width, 128, renderer.bundle.pad_multiple)
        rgb_lr = np.stack([geo.to_work(f) for f in hi.buffers["rgb"]])
        guide_lr = np.stack([FT.display(f) for f in rgb_lr])

        ref = renderer.decompose(lo.buffers["rgb"], GBUFFERS, det=det)
        rows["reference"].append(gbuffer_scores(ref, {b: lo.buffers[b] for b in GBUFFERS}, lo.buffers["alpha"]))
        gb_lr = renderer.decompose(rgb_lr, GBUFFERS, det=det)
        for m in METHODS:
            t0 = time.perf_counter()
            up = upsample_clip(gb_lr, guide_lr, hi.buffers["rgb"], m)
            times[m].append((time.perf_counter() - t0) / hi.frames)
            rows[f"model {m}"].append(scores(up, gt_hi, alpha, edges))
            rows[f"oracle {m}"].append(scores(upsample_clip(gt_lo, guide_lr, hi.buffers["rgb"], m), gt_hi, alpha, edges))
        if sweep:
            for method, params in SWEEP:
                key = (method, tuple(params.items()))
                sw.setdefault(key, []).append(scores(_sweep_upsample(gt_lo, guide_lr, hi.buffers["rgb"], method, params),
                                                     gt_hi, alpha, edges))

        rl_hi, rl_lo = read_clip(hi_dir / f"{name}.relit"), read_clip(lo_dir / f"{name}.relit")
        relit_lr = renderer.render(gb_lr, rl_hi.env, hi.cameras, rl_hi.env_to_world, 15, "euler", 0)
        for who, src in (("oracle", rl_lo.buffers["rgb"]), ("model", relit_lr)):
            for m in RELIT_METHODS:
                for mode in ("direct", "ratio"):
                    up = np.stack([FT.upsample_radiance(src[f], rgb_lr[f], hi.buffers["rgb"][f], m, mode=mode)
                                   for f in range(hi.frames)])
                    relit[f"{who} {m} {mode}"].append(image_scores(up, rl_hi.buffers["rgb"], alpha))
        print(f"seed {seed} {name}: done", flush=True)
    return {"gbuffers": {k: mean_rows(v) for k, v in rows.items()},
            "relit": {k: mean_rows(v) for k, v in relit.items()},
            "sweep": {k: mean_rows(v) for k, v in sw.items()},
            "ms_per_frame": {m: float(np.mean(times[m]) * 1000) for m in METHODS}, "clips": min(clips, len(names))}


def to_markdown(results: dict, bundle, det: bool) -> str:
    seeds = list(results)
    L = ["# Upsampling the footage path: naive vs guided (512² from the models' 128²)", "",
         f"Produced by `experiments/measure_upsampling.py`: synth clips of seeds {', '.join(map(str, seeds))} "
         f"({', '.join(str(results[s]['clips']) for s in seeds)} clips, 4 frames each), each rendered at 128² and "
         f"512²; bundle `{Path(bundle.path).name}`, decompose {'det. one-step' if det else 'sampled'}. G-buffers "
         "scored with runtime/evaluate.py `gbuffer_scores` against the 512² ground truth (surface pixels, buffers "
         "divided by A); *edges* = surface pixels within 3 px of a ground-truth albedo, normal or coverage edge. "
         "*model*: the 512² frames downscaled to 128², decomposed, upsampled (the CLI's footage path). *oracle*: the "
         "128² ground-truth buffers upsampled (the upsampler's own error). Upsamplers (runtime/footage.py): "
         "`bilinear` (no guide), `jbf` (bilinear, then OpenCV's joint bilateral filter with the 512² frame), "
         f"`guided` (fast guided filter, radius {FT.GUIDED_RADIUS} at 128², eps {FT.GUIDED_EPS:g}), `jbu` (joint "
         f"bilateral upsampling, {2 * FT.JBU_RADIUS}×{2 * FT.JBU_RADIUS} low-res taps, σ_s {FT.JBU_SIGMA_S:g} px, "
         f"σ_r {FT.JBU_SIGMA_R:g}; the default). Parameters were chosen on seed {seeds[0]} (sweep below)"
         + (f"; seed {seeds[1]} is held out." if len(seeds) > 1 else "."), ""]
    for i, s in enumerate(seeds):
        r = results[s]
        L += [f"## G-buffers, seed {s}" + (" (held out)" if i else ""), "",
              "| rows | " + " | ".join(c for c, _ in COLS) + " |", "|---|" + "---|" * len(COLS)]
        for k, v in r["gbuffers"].items():
            label = "model at 128², vs 128² GT (no upsampling)" if k == "reference" else k
            L.append(f"| {label} | " + " | ".join(fmt(v.get(c), ND.get(c, 2)) for _, c in COLS) + " |")
        L += ["", "Upsampling time per 512² frame, all six buffers (2 busy cores): " +
              ", ".join(f"{m} {t:.0f} ms" for m, t in r["ms_per_frame"].items()) + ".", ""]
    for i, s in enumerate(seeds):
        r = results[s]
        L += [f"## Relit radiance, seed {s}" + (" (held out)" if i else ""), "",
              "PSNR over surface pixels after the tone map, SSIM composited (runtime/evaluate.py `image_scores`). "
              "*oracle*: the 128² relit ground truth upsampled, guided by the 512² input (original light); *model*: "
              "the bundle's 128² relighting (decompose det. + render euler × 15 under the relit env), upsampled. "
              "*direct*: the relit frame upsampled; *ratio*: input_512 × U(relit_128 / input_128) (the default).", "",
              "| upsampler U | mode | oracle PSNR ↑ | oracle SSIM ↑ | model PSNR ↑ | model SSIM ↑ |",
              "|---|---|---|---|---|---|"]
        for m in RELIT_METHODS:
            for mode in ("direct", "ratio"):
                o, md = r["relit"][f"oracle {m} {mode}"], r["relit"][f"model {m} {mode}"]
                L.append(f"| {m} | {mode} | {fmt(o['psnr'])} | {fmt(o['ssim'], 4)} | {fmt(md['psnr'])} | "
                         f"{fmt(md['ssim'], 4)} |")
        L.append("")
    sw = results[seeds[0]]["sweep"]
    if sw:
        L += [f"## Parameter sweep (oracle G-buffers, seed {seeds[0]})", "",
              "| upsampler | parameters | albedo PSNR ↑ | normal ° ↓ | roughness RMSE ↓ | edges: albedo PSNR ↑ | "
              "edges: normal ° ↓ |", "|---|---|---|---|---|---|---|"]
        for (m, params), v in sw.items():
            ps = ", ".join(f"{k.split('_', 1)[1].lower()} {val:g}" for k, val in params)
            L.append(f"| {m} | {ps} | {fmt(v['albedo_psnr'])} | {fmt(v['normal_angular_deg'])} | "
                     f"{fmt(v['roughness_rmse'], 4)} | {fmt(v['edge_albedo_psnr'])} | "
                     f"{fmt(v['edge_normal_angular_deg'])} |")
        L.append("")
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="900000,901000", help="comma-separated synth seeds (the first: parameter sweep)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/diffren_upsampling"), help="where the synth clips go")
    ap.add_argument("--clips", type=int, default=4)
    ap.add_argument("--bundle", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "upsampling.md")
    a = ap.parse_args(argv)

    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    bundle = load_bundle(a.bundle, threads=a.threads)
    renderer = Renderer(bundle)
    det = bundle.has_graph("inverse_unet_det")
    results = {}
    for i, seed in enumerate(int(s) for s in a.seeds.split(",")):
        lo, hi = a.work / f"s{seed}_128", a.work / f"s{seed}_512"
        synth(lo, 128, a.clips, seed)
        synth(hi, 512, a.clips, seed)
        results[seed] = measure(seed, lo, hi, a.clips, renderer, det, sweep=i == 0)
    md = to_markdown(results, bundle, det)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(md)
    a.out.with_suffix(".json").write_text(json.dumps(
        {str(s): {**r, "sweep": {f"{m} {dict(p)}": v for (m, p), v in r["sweep"].items()}} for s, r in results.items()},
        indent=1))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
