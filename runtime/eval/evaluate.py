"""`diffren eval`: the paper's tables on a held-out synth split (DESIGN §6).

* Table 1 — forward rendering from ground-truth G-buffers: ours vs split-sum vs SSRT,
* Table 2 — relighting from estimated G-buffers (needs ``relit`` pairs: a clip directory
  ``clip_X.relit`` holding the same scene under another env map),
* Table 3 — inverse rendering per buffer (sampled and det. variants), plus the image
  (per-frame) variant: the same model run on each frame alone (F = 1).

Protocol (written into every table): frames are compared after
:func:`runtime.encodings.tonemap`; PSNR is over surface pixels (ground-truth A > 0.5);
SSIM over whole frames with every prediction composited over the ground-truth background
(so no method is scored on the env backdrop); G-buffer metrics on surface pixels, buffers
divided by A. LPIPS is not reported: it needs pretrained weights that are not shipped.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from diffren.runtime.eval import metrics
from diffren.runtime.shading.classic import render_splitsum, render_ssrt
from diffren.runtime.encodings import srgb_encode, tonemap
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS, atomic_write_bytes, read_clip
from diffren.runtime.stages.ensemble import resolve_ensemble

PROTOCOL = (
    "tone map sRGB(x/(1+x)); PSNR over surface pixels (GT A>0.5); SSIM over whole frames, predictions "
    "composited over the GT background; G-buffers divided by A, metrics on surface pixels; no LPIPS (no weights ship)"
)


def list_clips(split: str | Path) -> list[Path]:
    split = Path(split)
    clips = sorted(p for p in split.iterdir() if (p / "clip.json").is_file() and not p.name.endswith(".relit"))
    if not clips:
        raise DiffrenError(f"{split}: no clip directories (with clip.json) found")
    return clips


def _unpremultiply(buf: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    return np.where(alpha > 1e-4, buf / np.maximum(alpha, 1e-4), 0.0)


def image_scores(pred_hdr: np.ndarray, gt_hdr: np.ndarray, alpha: np.ndarray) -> dict:
    """PSNR (surface pixels) / SSIM (composited) / flicker of HDR frames ``[F, H, W, 3]``."""
    p, g = tonemap(pred_hdr), tonemap(gt_hdr)
    a = np.clip(alpha, 0.0, 1.0)
    comp = a * p + (1.0 - a) * g
    mask = alpha[..., 0] > 0.5
    return {
        "psnr": metrics.psnr(p, g, mask),
        "ssim": metrics.ssim(comp, g),
        "flicker": metrics.temporal_flicker(comp, g),
    }


def gbuffer_scores(pred: dict, gt: dict, alpha: np.ndarray) -> dict:
    mask = alpha[..., 0] > 0.5
    out = {}
    if "albedo" in pred:
        pa, ga = _unpremultiply(pred["albedo"], alpha), _unpremultiply(gt["albedo"], alpha)
        # albedo compared in sRGB display space, like images
        out["albedo_psnr"] = metrics.psnr(srgb_encode(pa), srgb_encode(ga), mask)
        out["albedo_si_psnr"] = metrics.si_psnr(srgb_encode(pa), srgb_encode(ga), mask)
        # colour cast (issue 12): mean chroma (max − min of the sRGB channels) of the estimate where
        # the true albedo is grey or white (its own chroma < 0.04, value > 0.2)
        gs, ps = srgb_encode(np.clip(ga, 0, 1)), srgb_encode(np.clip(pa, 0, 1))
        grey = mask & (np.ptp(gs, axis=-1) < 0.04) & (gs.max(axis=-1) > 0.2)
        out["albedo_grey_chroma"] = float(np.ptp(ps, axis=-1)[grey].mean()) if np.any(grey) else float("nan")
        # temporal flicker (issue 12): mean |frame-to-frame change| of the sRGB albedo over pixels
        # covered in both frames, of the estimate and of the truth (the truth's is ~0 on a static camera)
        if len(mask) > 1 and np.any(mask[1:] & mask[:-1]):
            both = mask[1:] & mask[:-1]
            out["albedo_flicker"] = float(np.abs(np.diff(ps, axis=0))[both].mean())
            out["albedo_flicker_gt"] = float(np.abs(np.diff(gs, axis=0))[both].mean())
    for b in ("roughness", "metallic"):
        if b in pred:
            out[f"{b}_rmse"] = metrics.rmse(_unpremultiply(pred[b], alpha), _unpremultiply(gt[b], alpha), mask)
    if "normal" in pred:
        out["normal_angular_deg"] = metrics.angular_error_deg(pred["normal"], gt["normal"], mask)
    if "depth" in pred and np.any(mask):
        # decomposed depth is relative: fitted to the truth by a scale and a shift (least squares), the
        # RMSE then divided by the truth's depth range on surfaces (scale/shift-invariant, unitless)
        pd, gd = _unpremultiply(pred["depth"], alpha)[mask][:, 0], _unpremultiply(gt["depth"], alpha)[mask][:, 0]
        A = np.stack([pd, np.ones_like(pd)], -1).astype(np.float64)
        coef, *_ = np.linalg.lstsq(A, gd.astype(np.float64), rcond=None)
        out["depth_si_rmse"] = float(np.sqrt(np.mean((A @ coef - gd) ** 2)) / max(float(np.ptp(gd)), 1e-6))
    return out


#: Table 3's reference predictor that does not look at the image: grey albedo (0.5 in sRGB), normals
#: facing the camera, roughness 0.5, no metal, constant depth. A buffer's score means something only
#: where it beats this one's.
CONSTANT_PREDICTOR = "Constant (no image)"
#: Table 3's row of the default decomposition with the albedo gain from the clip's own env map
#: (runtime/albedo_gain.py; not the default: it makes the albedo follow the frames' exposure)
GAIN_ROW = "Ours (det., albedo gain from the clip's env)"


def constant_gbuffers(shape: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """The G-buffers of :data:`CONSTANT_PREDICTOR` for ``F × H × W`` frames (premultiplied by A = 1)."""
    from diffren.runtime.encodings import srgb_decode

    F, H, W = shape
    full = lambda v, c: np.broadcast_to(np.asarray(v, np.float32), (F, H, W, c)).copy()  # noqa: E731
    return {"albedo": full(srgb_decode(np.float32(0.5)), 3), "normal": full((0.0, 0.0, 1.0), 3),
            "depth": full(1.0, 1), "roughness": full(0.5, 1), "metallic": full(0.0, 1)}


def _mean_rows(rows: list[dict]) -> dict:
    keys = sorted({k for r in rows for k in r})
    return {k: float(np.nanmean([r[k] for r in rows if k in r])) for k in keys}


def evaluate_split(
    split: str | Path,
    renderer=None,
    out_dir: str | Path | None = None,
    steps: int = 15,
    sampler: str = "euler",
    seed: int = 0,
    max_clips: int | None = None,
    image_variant: bool = True,
    progress: bool = True,
) -> dict:
    """Run the tables over a split. ``renderer``: a :class:`runtime.pipeline.Renderer` or
    None (then only the classic baselines of Table 1 are computed)."""
    from tqdm import tqdm

    clips = list_clips(split)[: max_clips or None]
    ev = _Eval(renderer, steps, sampler, seed, image_variant)
    grids = []
    for path in tqdm(clips, desc="eval", disable=not progress):
        clip = read_clip(path)
        clip.require("rgb", "alpha", *GBUFFERS)
        if clip.env is None:
            raise DiffrenError(f"{path}: eval clips need an env map")
        row = ev.clip(path, clip)
        if len(grids) < 4:
            grids.append((path.name, clip.buffers["rgb"], row, {b: clip.buffers[b] for b in GBUFFERS}))
    result = {
        "split": str(split),
        "clips": len(clips),
        "protocol": PROTOCOL,
        "sampler": sampler,
        "vae": renderer.vae if renderer is not None else None,
        "gbuffer_decoder": renderer.gbuffer_decoder if renderer is not None else None,
        "steps": steps,
        "seed": seed,
        "table1_forward": {k: _mean_rows(v) for k, v in ev.t1.items() if v},
        "table2_relighting": {k: _mean_rows(v) for k, v in ev.t2.items() if v},
        "table3_inverse": {k: _mean_rows(v) for k, v in ev.t3.items() if v},
        "table4_cycle": {k: _mean_rows(v) for k, v in ev.t4.items() if v},
        "seconds_total": ev.timings,
    }
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out_dir / "eval.json", json.dumps(result, indent=1).encode())
        atomic_write_bytes(out_dir / "eval.md", to_markdown(result).encode())
        _write_grids(out_dir, grids)
    return result


class _Eval:
    """The tables of :func:`evaluate_split` as they fill, clip by clip: Table 1 (forward), 2 (relighting),
    3 (inverse), 4 (cycle), and the seconds of each method over the split."""

    def __init__(self, renderer, steps: int, sampler: str, seed: int, image_variant: bool):
        from diffren.runtime.pipelines.renderer import QUALITY_PRESETS

        self.r, self.steps, self.sampler, self.seed, self.image = renderer, steps, sampler, seed, image_variant
        self.fast = QUALITY_PRESETS["fast"]  # the tier of the cycle check and of relighting the det. buffers
        self.t1: dict[str, list] = {"SSRT": [], "SplitSum": []}
        self.t2: dict[str, list] = {}
        self.t3: dict[str, list] = {}
        self.t4: dict[str, list] = {}
        self.timings: dict[str, float] = {}
        if renderer is not None:
            self.t1["Ours"] = []
            if image_variant:
                self.t1["Ours (image)"] = []
            self.t3 = {"Ours": []}
            if image_variant:
                self.t3["Ours (image)"] = []
            if renderer.bundle.has_graph("inverse_unet_det"):
                self.t3["Ours (det.)"] = []
            self.t3[CONSTANT_PREDICTOR] = []
            self.t2 = {"Ours": []}

    def timed(self, name, fn, *a, **k):
        t = time.perf_counter()
        r = fn(*a, **k)
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t
        return r

    def clip(self, path: Path, clip) -> dict:
        """Every table's rows of one clip; returns the images of its grid."""
        gt_rgb, alpha = clip.buffers["rgb"], clip.buffers["alpha"]
        gb = {b: clip.buffers[b] for b in GBUFFERS}
        ss = self.timed("SplitSum", render_splitsum, gb, clip.env, clip.cameras, clip.env_to_world, alpha)
        rt = self.timed("SSRT", render_ssrt, gb, clip.env, clip.cameras, clip.env_to_world, alpha)
        self.t1["SplitSum"].append(image_scores(ss, gt_rgb, alpha))
        self.t1["SSRT"].append(image_scores(rt, gt_rgb, alpha))
        row = {"splitsum": ss, "ssrt": rt}
        if self.r is None:
            return row
        self._forward(clip, gb, row)
        self.t3[CONSTANT_PREDICTOR].append(gbuffer_scores(constant_gbuffers(gt_rgb.shape[:3]), gb, alpha))
        r, (steps, sampler, seed) = self.r, (self.steps, self.sampler, self.seed)
        est = self.timed("Ours decompose", r.decompose, gt_rgb, GBUFFERS, steps, sampler, seed, alpha=alpha,
                         cameras=clip.cameras)  # as `diffren decompose CLIP` (static scene: auto)
        self.t3["Ours"].append(gbuffer_scores(est, gb, alpha))
        row["est"] = est
        det = det_g = None
        if "Ours (det.)" in self.t3:
            det, det_g = self._det(clip, gb, row)
        if self.image:
            self._image_inverse(clip, gb)
        relit_dir = path.with_name(path.name + ".relit")
        if relit_dir.is_dir():
            self._relit(read_clip(relit_dir), est, det, det_g, alpha)
        return row

    def _forward(self, clip, gb: dict, row: dict) -> None:
        """Table 1: ours from the ground-truth G-buffers, as a clip and (image variant) frame by frame."""
        r, gt_rgb, alpha = self.r, clip.buffers["rgb"], clip.buffers["alpha"]
        gba = dict(gb, alpha=alpha)
        kw = dict(steps=self.steps, sampler=self.sampler, seed=self.seed)
        ours = self.timed("Ours render", r.render, gba, clip.env, clip.cameras, clip.env_to_world, **kw)
        self.t1["Ours"].append(image_scores(ours, gt_rgb, alpha))
        row["ours"] = ours
        if self.image:
            frames = [r.render({k: v[f:f + 1] for k, v in gba.items()}, clip.env, clip.cameras[f:f + 1],
                               None if clip.env_to_world is None else clip.env_to_world[f:f + 1], **kw)
                      for f in range(clip.frames)]
            self.t1["Ours (image)"].append(image_scores(np.concatenate(frames), gt_rgb, alpha))

    def _det(self, clip, gb: dict, row: dict) -> tuple[dict, dict]:
        """Table 3's det. rows (the default decomposition, without refinement / material head, mirrored, with
        the albedo gain) and Table 4's cycle check; returns (the det. buffers, with the albedo gain)."""
        r, t3, gt_rgb, alpha, cams = self.r, self.t3, clip.buffers["rgb"], clip.buffers["alpha"], clip.cameras
        det = self.timed("Ours decompose (det.)", r.decompose, gt_rgb, GBUFFERS, det=True, alpha=alpha, cameras=cams)
        t3["Ours (det.)"].append(gbuffer_scores(det, gb, alpha))
        row["det"] = det  # the default decomposition: what the grids show
        # the networks' buffers as decoded, without the edge refinement (runtime/refine.py)
        det_raw = self.timed("Ours decompose (det., no refinement)", r.decompose, gt_rgb, GBUFFERS, det=True,
                             alpha=alpha, cameras=cams, refine="none")
        t3.setdefault("Ours (det., no edge refinement)", []).append(gbuffer_scores(det_raw, gb, alpha))
        if r.decomposer.head.available:  # roughness, metallic as decoded (runtime/materials.py)
            det_nm = self.timed("Ours decompose (det., no material head)", r.decompose, gt_rgb, GBUFFERS, det=True,
                                alpha=alpha, cameras=cams, materials="none")
            t3.setdefault("Ours (det., no material head)", []).append(gbuffer_scores(det_nm, gb, alpha))
        # the test-time mirror ensemble (runtime/stages/ensemble.py): the default for the pixel network; the
        # row is the other choice (one pass where the default mirrors, the mirror where it does not)
        other = "none" if resolve_ensemble("auto", r.decomposer.auto_estimator(True)) == "mirror" else "mirror"
        det_m = self.timed(f"Ours decompose (det., ensemble {other})", r.decompose, gt_rgb, GBUFFERS, det=True,
                           alpha=alpha, cameras=cams, ensemble=other)
        label = "Ours (det., no mirror ensemble)" if other == "none" else "Ours (det., mirror ensemble)"
        t3.setdefault(label, []).append(gbuffer_scores(det_m, gb, alpha))
        # the albedo's gain from the clip's own light (runtime/albedo_gain.py, `--albedo-gain env`): the
        # last stage, so applied to the default decomposition
        det_g = self.timed("Ours albedo gain (det.)", lambda: r.gain(
            det, gt_rgb, clip.env, cams, clip.env_to_world, threads=r.bundle.threads)[0])
        t3.setdefault(GAIN_ROW, []).append(gbuffer_scores(det_g, gb, alpha))
        # cycle check (issue 12; Ouroboros uses it as a loss): forward(inverse(V), its own env) vs V
        fast = dict(steps=self.fast.steps, sampler=self.fast.sampler, seed=self.seed, hint_quality=self.fast.hints)
        cyc = self.timed("Ours cycle", r.render, dict(det), clip.env, cams, clip.env_to_world, **fast)
        self.t4.setdefault("Ours (det. → fast)", []).append(image_scores(cyc, gt_rgb, alpha))
        cyc_g = self.timed("Ours cycle (albedo gain)", r.render, dict(det_g), clip.env, cams, clip.env_to_world, **fast)
        self.t4.setdefault("Ours (det., albedo gain from the clip's env → fast)", []).append(
            image_scores(cyc_g, gt_rgb, alpha))
        return det, det_g

    def _image_inverse(self, clip, gb: dict) -> None:
        """Table 3's image rows: each frame with its own camera, as a one-frame clip would get it (level
        floor: yes; static scene: no, one frame)."""
        r, gt_rgb, alpha = self.r, clip.buffers["rgb"], clip.buffers["alpha"]
        per = [r.decompose(gt_rgb[f:f + 1], GBUFFERS, self.steps, self.sampler, self.seed, alpha=alpha[f:f + 1],
                           cameras=clip.cameras[f:f + 1])
               for f in range(clip.frames)]
        est_img = {b: np.concatenate([p[b] for p in per]) for b in GBUFFERS}
        self.t3["Ours (image)"].append(gbuffer_scores(est_img, gb, alpha))
        if "Ours (det.)" in self.t3:  # the default (det.) model, one frame at a time
            per = [r.decompose(gt_rgb[f:f + 1], GBUFFERS, det=True, alpha=alpha[f:f + 1],
                               cameras=clip.cameras[f:f + 1])
                   for f in range(clip.frames)]
            self.t3.setdefault("Ours (det., image)", []).append(
                gbuffer_scores({b: np.concatenate([p[b] for p in per]) for b in GBUFFERS}, gb, alpha))

    def _relit(self, tgt, est: dict, det: dict | None, det_g: dict | None, alpha) -> None:
        """Table 2: the estimate relit under the relit twin ``tgt``'s light, against its frames; the default
        decomposition too, relit by us and by the classic renderers."""
        r, seed, fast = self.r, self.seed, self.fast
        relit = self.timed("Ours relight", r.render, dict(est), tgt.env, tgt.cameras, tgt.env_to_world,
                           steps=self.steps, sampler=self.sampler, seed=seed)
        self.t2["Ours"].append(image_scores(relit, tgt.buffers["rgb"], tgt.buffers["alpha"]))
        if det is None:
            return
        ta, kw = tgt.buffers["alpha"], dict(steps=fast.steps, sampler=fast.sampler, seed=seed, hint_quality=fast.hints)
        for name, fn in (("Ours (det. buffers)", lambda: r.render(dict(det), tgt.env, tgt.cameras, tgt.env_to_world,
                                                                  **kw)),
                         ("Ours (det. buffers, albedo gain from the source clip's env)",
                          lambda: r.render(dict(det_g), tgt.env, tgt.cameras, tgt.env_to_world, **kw)),
                         ("SplitSum (det. buffers)", lambda: render_splitsum(
                             {b: det[b] for b in GBUFFERS}, tgt.env, tgt.cameras, tgt.env_to_world, alpha)),
                         ("SSRT (det. buffers)", lambda: render_ssrt(
                             {b: det[b] for b in GBUFFERS}, tgt.env, tgt.cameras, tgt.env_to_world, alpha))):
            self.t2.setdefault(name, []).append(image_scores(fn(), tgt.buffers["rgb"], ta))


def _fmt(v, nd=2):
    return "—" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{nd}f}"


def to_markdown(r: dict) -> str:
    lines = [f"Split `{r['split']}`, {r['clips']} clips; sampler {r['sampler']}, {r['steps']} steps, seed {r['seed']}"
             + (f", VAE {r['vae']}" if r.get("vae") not in (None, "full") else "")
             + (f", G-buffers decoded {r['gbuffer_decoder']}" if r.get("gbuffer_decoder") == "joint" else "") + ".",
             f"Protocol: {r['protocol']}.", ""]
    lines += ["**Table 1 — forward rendering from ground-truth G-buffers**", "",
              "| method | PSNR ↑ | SSIM ↑ | flicker ↓ |", "|---|---|---|---|"]
    for k, v in r["table1_forward"].items():
        lines.append(f"| {k} | {_fmt(v.get('psnr'))} | {_fmt(v.get('ssim'), 3)} | {_fmt(v.get('flicker'), 4)} |")
    if r["table2_relighting"]:
        lines += ["", "**Table 2 — relighting from estimated G-buffers**", "",
                  "| method | PSNR ↑ | SSIM ↑ |", "|---|---|---|"]
        for k, v in r["table2_relighting"].items():
            lines.append(f"| {k} | {_fmt(v.get('psnr'))} | {_fmt(v.get('ssim'), 3)} |")
    if r["table3_inverse"]:
        lines += ["", "**Table 3 — inverse rendering**", "",
                  "| method | albedo PSNR ↑ / si-PSNR ↑ | metallic RMSE ↓ | roughness RMSE ↓ | normals angular error ↓ "
                  "| depth si-RMSE ↓ | grey-albedo chroma ↓ | albedo flicker (estimate / truth) |",
                  "|---|---|---|---|---|---|---|---|"]
        for k, v in r["table3_inverse"].items():
            lines.append(
                f"| {k} | {_fmt(v.get('albedo_psnr'), 1)} / {_fmt(v.get('albedo_si_psnr'), 1)} | "
                f"{_fmt(v.get('metallic_rmse'), 3)} | {_fmt(v.get('roughness_rmse'), 3)} | "
                f"{_fmt(v.get('normal_angular_deg'), 2)}° | {_fmt(v.get('depth_si_rmse'), 3)} | "
                f"{_fmt(v.get('albedo_grey_chroma'), 3)} | "
                f"{_fmt(v.get('albedo_flicker'), 4)} / {_fmt(v.get('albedo_flicker_gt'), 4)} |")
    if r.get("table4_cycle"):
        lines += ["", "**Cycle check — forward(inverse(V), its own env map) against V**", "",
                  "| method | PSNR ↑ | SSIM ↑ |", "|---|---|---|"]
        for k, v in r["table4_cycle"].items():
            lines.append(f"| {k} | {_fmt(v.get('psnr'))} | {_fmt(v.get('ssim'), 3)} |")
    return "\n".join(lines) + "\n"


def _write_grids(out_dir: Path, grids) -> None:
    """PNG grids to look at: per clip rows input / ours / split-sum / SSRT (first 4 frames), then the
    truth and the default (det.) decomposition of each buffer (albedo sRGB-encoded, as displayed)."""
    import cv2

    def tile(img_hdr):
        return (np.clip(tonemap(img_hdr), 0, 1) * 255).astype(np.uint8)

    for name, gt, row, gb in grids:
        rows = [("ground truth", gt)]
        for key, label in (("ours", "ours"), ("splitsum", "split-sum"), ("ssrt", "SSRT")):
            if key in row:
                rows.append((label, row[key]))
        n = min(4, gt.shape[0])
        strips = []
        for label, frames in rows:
            strip = np.concatenate([tile(frames[f]) for f in range(n)], axis=1)
            strip = np.ascontiguousarray(strip[..., ::-1])
            cv2.putText(strip, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            strips.append(strip)
        key = "det" if "det" in row else "est"  # the default (det.) decomposition where there is one
        if key in row:
            est, tag = row[key], "est (det.)" if key == "det" else "est"

            def vis(b, x):  # albedo as displayed (sRGB), normals mapped to [0, 1]
                return srgb_encode(np.clip(x, 0, 1)) if b == "albedo" else x * 0.5 + 0.5 if b == "normal" else x

            for b in ("albedo", "normal", "roughness", "metallic"):
                for label, v in ((f"{b} GT", vis(b, gb[b])), (f"{b} {tag}", vis(b, est[b]))):
                    v = np.repeat(v, 3, -1) if v.shape[-1] == 1 else v
                    strip = np.concatenate([(np.clip(v[f], 0, 1) * 255).astype(np.uint8) for f in range(n)], axis=1)
                    strip = np.ascontiguousarray(strip[..., ::-1])
                    cv2.putText(strip, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
                    strips.append(strip)
        sheet = np.concatenate(strips, axis=0)
        ok, buf = cv2.imencode(".png", sheet)
        if ok:
            atomic_write_bytes(out_dir / f"grid_{name}.png", buf.tobytes())
