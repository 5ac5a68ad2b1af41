"""Depth from the clip's own motion, measured: runtime/stages/multiview.py (and, for footage, the poses of
runtime/stages/poses.py) against a synthetic split's true depth.

    python -m diffren.runtime.eval.multiview_eval SPLIT --out results/multiview.md

Per clip whose camera moves (the generator's orbit and dolly paths; pans turn about the camera centre):

* **with the clip's cameras** — depth abs-rel on the covered pixels the stage is confident about
  (confidence ≥ ½), after each frame's scale and shift (least squares of the relative error), and with no
  fitting at all (metric);
* **from an 8-bit video of the same frames** (the sRGB OETF of the clipped linear frames, decoded as the
  footage reader decodes 8-bit sRGB), with the cameras estimated from the frames at the assumed 40° field of
  view (the true one where it is known is not given): abs-rel after each frame's scale and shift, and after
  one scale for the whole clip;

with the fraction of covered pixels that carry a confident hint, and the time per clip; and the estimated poses
against the clip's true cameras (runtime/stages/poses.py ``pose_errors``: the worst frame's rotation error and
translation direction error), at the assumed 40° and, to separate the estimator's error from the assumed
focal length's, with the clip's own field of view.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _absrel(pred, true, m, fit: str) -> float:
    if m.sum() < 16:
        return float("nan")
    p, t = pred[m].astype(np.float64), true[m].astype(np.float64)
    if fit == "scale-shift":  # the relative error's least squares: rows weighted by 1/t
        A = np.stack([p, np.ones_like(p)], 1) / t[:, None]
        (a, b), *_ = np.linalg.lstsq(A, np.ones_like(t), rcond=None)
        p = a * p + b
    elif fit == "scale":
        p = p * np.median(t / p)
    return float(np.mean(np.abs(p - t) / t))


def _per_frame(pred, true, m, fit):
    vals = [_absrel(pred[f], true[f], m[f], fit) for f in range(len(pred))]
    vals = [v for v in vals if np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def _as_video(rgb: np.ndarray) -> np.ndarray:
    from diffren.runtime.encodings import srgb_decode, srgb_encode

    x = rgb * np.float32(0.18 / max(float(np.median(rgb.mean(-1))), 1e-6))  # a metered exposure
    y8 = np.round(srgb_encode(np.clip(x, 0.0, 1.0)) * 255.0)
    return srgb_decode(y8 / 255.0)


def moving_camera(clip) -> bool:
    """Whether a synthetic clip's camera orbits or dollies (the clips this evaluation scores)."""
    return clip.meta.get("synth", {}).get("camera_path") in ("orbit", "dolly")


def true_depth(clip) -> tuple[np.ndarray, np.ndarray]:
    """A clip's covered pixels ``[F, H, W]`` and its true view-space depth there (0 elsewhere)."""
    a = clip.buffers["alpha"][..., 0]
    cov = a > 0.5
    return cov, np.where(cov, clip.buffers["depth"][..., 0] / np.maximum(a, 1e-6), 0.0)


def known_scores(hint, cov: np.ndarray, Z: np.ndarray) -> dict:
    """A hint against the true depth: the covered pixels with a confident hint (confidence ≥ ½) and their
    abs-rel after each frame's best scale and shift and with no fitting (metric)."""
    m = cov & (hint.confidence >= 0.5)
    return {"hinted": float(m.sum() / max(cov.sum(), 1)), "known_ss": _per_frame(hint.depth, Z, m, "scale-shift"),
            "known_metric": _per_frame(hint.depth, Z, m, "none")}


def clip_scores(clip, method: str = "flow", **config) -> dict | None:
    from diffren.runtime.stages.multiview import MultiViewConfig, MultiViewDepth
    from diffren.runtime.stages.poses import estimate_poses, pose_errors

    s = clip.meta.get("synth", {})
    if not moving_camera(clip):
        return None
    cov, Z = true_depth(clip)
    out = {"name": clip.path.name if clip.path else "", "layout": s.get("layout", s.get("kind")),
           "camera_path": s["camera_path"]}
    t0 = time.perf_counter()
    stage = MultiViewDepth(MultiViewConfig(method=method, **config))
    hint, rec = stage(clip.buffers["rgb"], clip.cameras)
    out["seconds"] = time.perf_counter() - t0
    if hint is not None:
        out.update(known_scores(hint, cov, Z))
    else:
        out.update(hinted=0.0, why=rec["why"])
    video = _as_video(clip.buffers["rgb"])
    cams, prec = estimate_poses(video, 40.0)
    out["fov_y_deg"] = float(clip.cameras[0].fov_y_deg)
    for key, est in (("pose40", cams), ("pose_fov", estimate_poses(video, out["fov_y_deg"])[0])):
        if est is not None:
            rot_err, rot, dir_err = np.max(pose_errors(clip.cameras, est), axis=0)
            out[key] = {"rot_err_max": float(rot_err), "rot_max": float(rot), "dir_err_max": float(dir_err)}
    if cams is not None:
        hv, _ = stage(video, cams)
        if hv is not None:
            m = cov & (hv.confidence >= 0.5)
            out.update(video_hinted=float(m.sum() / max(cov.sum(), 1)),
                       video_ss=_per_frame(hv.depth, Z, m, "scale-shift"), video_scale=_absrel(hv.depth, Z, m, "scale"))
    else:
        out.update(video_hinted=0.0, video_why=prec["why"])
    return out


def evaluate(split: Path, max_clips: int | None = None, method: str = "flow", **config) -> dict:
    from diffren.runtime.io.formats import read_clip

    rows = []
    for d in sorted(Path(split).glob("clip_?????"))[:max_clips]:
        r = clip_scores(read_clip(d), method, **config)
        if r is not None:
            rows.append(r)

    def mean(k):
        v = [r[k] for r in rows if k in r and np.isfinite(r[k])]
        return float(np.mean(v)) if v else float("nan")

    keys = ("hinted", "known_ss", "known_metric", "video_hinted", "video_ss", "video_scale", "seconds")
    from diffren.runtime.cpu import isa_summary

    def pose_summary(key):
        got = [r[key] for r in rows if key in r]
        med = lambda k: float(np.median([g[k] for g in got])) if got else float("nan")  # noqa: E731
        return {"estimated": len(got), "median_rot_err_max": med("rot_err_max"),
                "median_dir_err_max": med("dir_err_max"),
                "within_target": sum(g["rot_err_max"] < 1.0 and g["dir_err_max"] < 3.0 for g in got)}

    poses = {key: pose_summary(key) for key in ("pose40", "pose_fov")}
    return {"split": str(split), "clips": len(rows), "date": time.strftime("%Y-%m-%d"), "method": method,
            "config": config, "cpu": isa_summary(), "rows": rows,
            "mean": {k: mean(k) for k in keys}, "poses": poses}


def markdown(res: dict) -> str:
    m = res["mean"]
    method = res.get("method", "flow")
    how = {"sweep": "plane sweep, runtime/stages/plane_sweep.py",
           "flow": "optical flow + triangulation, runtime/stages/multiview.py"}[method]
    lines = [f"# Depth from the clip's own motion ({res['clips']} moving-camera clips of {Path(res['split']).name}), "
             f"{res['date']}", "", f"`python -m diffren.runtime.eval.multiview_eval {res['split']} --method {method}"
             + "".join(f" --{k} {v}" if not isinstance(v, bool) else (f" --{k}" if v else "") for k, v in res.get("config", {}).items())
             + " --out "
             f"results/multiview.md` ({how}; CPU {res.get('cpu', '?')}). Depth abs-rel on the covered pixels with a "
             "confident hint (confidence ≥ ½); means over the clips that get one.", "",
             "| | pixels with a hint | abs-rel, per-frame scale + shift | abs-rel, metric / one scale per clip |",
             "|---|---|---|---|",
             f"| with the clip's cameras | {100 * m['hinted']:.0f} % | {m['known_ss']:.3f} | {m['known_metric']:.3f} "
             "(metric) |",
             f"| from an 8-bit video, poses estimated | {100 * m['video_hinted']:.0f} % | {m['video_ss']:.3f} | "
             f"{m['video_scale']:.3f} (one scale) |", "",
             f"Time per 8-frame clip (the stage with known cameras, one thread): {m['seconds']:.2f} s.", ""]
    if "poses" in res:
        lines += ["Poses estimated from the 8-bit video against the clip's cameras (the worst frame of each clip; medians "
                  "over the clips that get poses; the target is rotation within 1° and translation direction within 3°):",
                  "", "| field of view | clips with poses | rotation error ° | translation direction error ° | "
                  "clips within the target |", "|---|---|---|---|---|"]
        for key, name in (("pose40", "assumed 40° (footage)"), ("pose_fov", "the clip's own")):
            q = res["poses"][key]
            lines.append(f"| {name} | {q['estimated']} | {q['median_rot_err_max']:.2f} | {q['median_dir_err_max']:.2f} | "
                         f"{q['within_target']} |")
        lines.append("")
    lines += ["| clip | layout | path | fov ° | hint | known: ss / metric | video: hint, ss / scale | poses at 40°: "
              "rot / dir ° | own fov: rot / dir ° (of rot °) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        known = f"{r['known_ss']:.3f} / {r['known_metric']:.3f}" if "known_ss" in r else r.get("why", "")
        video = (f"{100 * r['video_hinted']:.0f} %, {r['video_ss']:.3f} / {r['video_scale']:.3f}" if "video_ss" in r
                 else r.get("video_why", "no hint"))
        pz = ["—" if k not in r else f"{r[k]['rot_err_max']:.2f} / {r[k]['dir_err_max']:.1f}" for k in ("pose40", "pose_fov")]
        if "pose_fov" in r:
            pz[1] += f" ({r['pose_fov']['rot_max']:.1f})"
        lines.append(f"| {r['name']} | {r['layout']} | {r['camera_path']} | {r.get('fov_y_deg', float('nan')):.0f} | "
                     f"{100 * r['hinted']:.0f} % | {known} | {video} | {pz[0]} | {pz[1]} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffren.runtime.eval.multiview_eval", description=__doc__.split("\n\n")[0])
    p.add_argument("split")
    p.add_argument("--out", required=True, help="Markdown file (a .json beside it)")
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--method", choices=("flow", "sweep"), default="flow",
                   help="the depth estimator (runtime/stages/multiview.py MultiViewConfig.method)")
    p.add_argument("--neighbours", type=int, default=None, help="partner frames each side (MultiViewConfig.neighbours)")
    p.add_argument("--chain", action="store_true", help="partners through the neighbours' composed flows")
    a = p.parse_args(argv)
    config = {k: v for k, v in (("neighbours", a.neighbours), ("chain", a.chain)) if v}
    res = evaluate(Path(a.split), a.max_clips, a.method, **config)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(markdown(res))
    out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
