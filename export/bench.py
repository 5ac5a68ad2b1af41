"""``diffren bench SPLIT --out DIR``: the speed/accuracy ladder, measured (DESIGN §1, §5).

Lives in export/ (not runtime/) because it also runs the graphs under torch eager for the
comparison the issue asks for; the runtime itself never imports torch.

On a bundle and an eval split (clip directories with path-traced ground truth, e.g. what
``diffren synth`` writes for eval), for every combination of precision × resolution ×
sampler × steps (plus the one-step det. model and the zero-step classic renderers):

* **decompose** — latency of estimating all five G-buffers; albedo PSNR / si-PSNR, normal
  angular error, roughness / metallic RMSE against the ground truth;
* **render** — latency of forward rendering the ground-truth G-buffers under the clip's
  env map; PSNR / SSIM against the path-traced frames;
* **relight** — decompose + render under the env map of the clip's ``.relit`` twin (the
  same scene path-traced under another light), PSNR against it; a clip without a twin is
  relit under its own env map (target = its own frames; the table says which). Its latency
  is the decompose latency plus the render latency under the new light (what
  :meth:`Renderer.relight` runs).

Protocol as ``diffren eval`` (runtime/evaluate.py): frames compared after
:func:`runtime.encodings.tonemap`, PSNR over surface pixels (GT A > 0.5). Resolution R
means every buffer of the clip area-resampled to height R (width in proportion).

Then, on one denoiser step (forward_unet, B = 1, F = the clip's frames, at the first
resolution), with the inputs the pipeline really feeds it:

* achieved GFLOP/s per precision: 2 × the graph's Conv/MatMul/Gemm MACs (counted from
  tensor shapes given by ONNX shape inference; needs the ``onnx`` package) ÷ the step's
  median time, against this machine's measured fp32 GEMM peak (numpy and onnxruntime on a
  large square matmul);
* onnxruntime vs torch eager on the *same graph* (the ONNX graph executed op by op with
  torch functions, same weights; torch is optional, skipped with a note; imported only
  here, never by the runtime proper) and vs OpenVINO on the same ONNX files (optional);
* true fp16 compute (the graph converted to fp16 ops) vs fp32 and fp16w: the DESIGN's
  claim that fp16 is a storage format on this provider, measured;
* session tuning: free-dimension overrides, IO binding, spinning on/off;
* peak RSS of the process after each section.

Writes BENCH.md, bench.json and bench.png (latency vs quality per task; matplotlib when
installed, else drawn with OpenCV) into --out. ``--quick``: one clip, its first 2 frames,
resolution 64, Euler 1 and 2 steps, every available precision, the full and the tiny VAE
(seconds on the tiny test bundle). ``--vaes``: the VAE choices (runtime/pipeline.py
VAE_CHOICES) crossed with the precisions; rows of a non-full VAE are labelled
``precision+vae``. A last table times each VAE graph against one denoiser step.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from runtime.errors import DiffrenError


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise DiffrenError(f"diffren bench: {message}")


def _csv(cast):
    def parse(s):
        try:
            return [cast(v.strip()) for v in s.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"bad list '{s}'") from None
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="diffren bench", description="Latency vs quality over sampler × steps × precision × "
                                                  "resolution, denoiser GFLOP/s, torch / OpenVINO comparison.")
    p.add_argument("split", help="directory of eval clips with ground truth (or one clip directory)")
    p.add_argument("--out", required=True, help="directory for BENCH.md, bench.json, bench.png")
    p.add_argument("--bundle", default=None, help="model bundle (default: the shipped one)")
    p.add_argument("--quick", action="store_true", help="1 clip, 2 frames, 64 px, euler 1,2 steps")
    p.add_argument("--tasks", type=_csv(str), default=None, help="decompose,render,relight (default all)")
    p.add_argument("--samplers", type=_csv(str), default=None, help="default euler,heun,dpmpp_2m")
    p.add_argument("--steps", type=_csv(int), default=None, help="default 1,4,15")
    p.add_argument("--precisions", type=_csv(str), default=None,
                   help="default: fp32 and every variant the bundle has")
    p.add_argument("--vaes", type=_csv(str), default=None,
                   help="full,tiny-decoder,tiny (default: full and every tiny choice the bundle has)")
    p.add_argument("--engines", type=_csv(str), default=None,
                   help="onnxruntime,openvino,openvino-bf16 for the ladder (default: onnxruntime, plus openvino and, "
                        "where the CPU has bf16, openvino-bf16 when installed and not --no-openvino; other engines "
                        "run the stored graphs only)")
    p.add_argument("--resolutions", type=_csv(int), default=None, help="frame heights, default: the clips' own")
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--frames", type=int, default=None, help="first N frames of each clip (default all)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default all cores)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=None, help="timed runs of one denoiser step (default 10, quick 3)")
    p.add_argument("--no-torch", action="store_true", help="skip the torch eager comparison")
    p.add_argument("--no-openvino", action="store_true", help="skip the OpenVINO comparison")
    p.add_argument("--no-classic", action="store_true", help="skip the split-sum / SSRT rows")
    p.add_argument("--plot", choices=["auto", "matplotlib", "cv2"], default="auto", help="plot backend")
    p.add_argument("--label", default="", help="a note written into BENCH.md (e.g. 'machine under load')")
    return p


# --------------------------------------------------------------------------- data


def _clips(split: Path, max_clips: int | None) -> list[Path]:
    if (split / "clip.json").is_file():
        return [split]
    from runtime.evaluate import list_clips

    return list_clips(split)[: max_clips or None]


def _resize_clip(clip, frames: int | None, height: int | None):
    """(buffers, cameras, env_to_world) of the first ``frames`` frames, area-resampled to ``height``.

    Premultiplied buffers stay premultiplied (a box filter averages A·x); normals are
    renormalised to A × unit mean normal (DESIGN §3.2)."""
    import cv2

    F = clip.frames if not frames else min(frames, clip.frames)
    bufs = {k: v[:F] for k, v in clip.buffers.items()}
    cams = clip.cameras[:F] if clip.cameras is not None else None
    e2w = clip.env_to_world[:F] if clip.env_to_world is not None else None
    if height and height != clip.height:
        W = max(8, int(round(clip.width * height / clip.height)))
        interp = cv2.INTER_AREA if height < clip.height else cv2.INTER_LINEAR

        def rs(a):
            out = np.stack([cv2.resize(f, (W, height), interpolation=interp) for f in a])
            return out.reshape(out.shape[:3] + (a.shape[-1],)).astype(np.float32)

        bufs = {k: rs(v) for k, v in bufs.items()}
        if "normal" in bufs and "alpha" in bufs:
            n = bufs["normal"]
            n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
            bufs["normal"] = (n * bufs["alpha"]).astype(np.float32)
    return bufs, cams, e2w


def _load_cases(paths, frames, height):
    from runtime.formats import read_clip

    out = []
    for p in paths:
        clip = read_clip(p)
        clip.require("rgb", "alpha", "albedo", "normal")
        if clip.env is None:
            raise DiffrenError(f"{p}: bench clips need an env map")
        bufs, cams, e2w = _resize_clip(clip, frames, height)
        relit = Path(str(p) + ".relit")
        target = None
        if relit.is_dir():
            t = read_clip(relit)
            tb, tc, te = _resize_clip(t, frames, height)
            target = {"rgb": tb["rgb"], "alpha": tb.get("alpha", bufs["alpha"]), "env": t.env, "cameras": tc,
                      "env_to_world": te, "kind": "relit twin"}
        if target is None:
            target = {"rgb": bufs["rgb"], "alpha": bufs["alpha"], "env": clip.env, "cameras": cams,
                      "env_to_world": e2w, "kind": "own env (no .relit twin)"}
        out.append({"name": p.name, "bufs": bufs, "cams": cams, "e2w": e2w, "env": clip.env, "target": target})
    return out


# --------------------------------------------------------------------------- the ladder


def _timed(fn, *a, **k):
    t = time.perf_counter()
    r = fn(*a, **k)
    return r, time.perf_counter() - t


def run_ladder(bundle_dir, cases, tasks, samplers, steps_list, precisions, threads, seed, classic=True, log=print,
               vaes=("full",), engines=("onnxruntime",)):
    from runtime.bundle import load_bundle
    from runtime.classic import render_splitsum, render_ssrt
    from runtime.edm import NFE_PER_STEP
    from runtime.evaluate import gbuffer_scores, image_scores
    from runtime.formats import GBUFFERS
    from runtime.pipeline import Renderer

    rows, notes, cold = [], [], []

    def add(task, precision, sampler, steps, nfe, res, secs, scores, clip, vae="full", engine="onnxruntime"):
        # the row label carries the VAE choice when it is not the full VAE ("fp32+tiny") and the
        # engine when it is not onnxruntime ("fp16w+tiny@openvino")
        label = (precision if vae == "full" else f"{precision}+{vae}") + ("" if engine == "onnxruntime" else f"@{engine}")
        rows.append({"task": task, "precision": label, "vae": vae, "engine": engine,
                     "sampler": sampler, "steps": steps, "nfe": nfe, "resolution": res, "seconds": secs,
                     "clip": clip, **scores})

    # onnxruntime over every precision × VAE; other engines on the stored graphs (their int8 is slower)
    combos = [(p, v, "onnxruntime") for p in precisions for v in vaes]
    combos += [("fp32", v, e) for e in engines if e != "onnxruntime" for v in vaes]
    for prec, vae, engine in combos:
        bundle = load_bundle(bundle_dir, threads=threads, precision=prec, engine=engine)
        notes += [f"{prec}: {n}" for n in bundle.notes]
        r = Renderer(bundle, vae=vae)
        label = prec
        if prec == "fp32" and set(bundle.precisions.values()) == {"fp16w"}:
            label = "fp16w"  # a bundle stored fp16w: its own graphs are the fp16w ones
        configs = [(s, n) for s in samplers for n in steps_list]
        if bundle.has_graph("inverse_unet_det"):
            configs.append(("det", 1))
        for res, cs in cases.items():
            for c in cs:
                b = c["bufs"]
                gb = {k: b[k] for k in GBUFFERS if k in b}
                gba = dict(gb, alpha=b["alpha"])
                # sessions created (OpenVINO: compiled for these shapes) outside the timings; the
                # cold start is reported on its own
                t0 = time.perf_counter()
                r.decompose(b["rgb"], GBUFFERS, 1, "euler", seed, alpha=b["alpha"])
                if bundle.has_graph("inverse_unet_det"):
                    r.decompose(b["rgb"], GBUFFERS, det=True, alpha=b["alpha"])
                r.render(gba, c["env"], c["cams"], c["e2w"], steps=1)
                cold.append({"precision": label if vae == "full" else f"{label}+{vae}", "engine": engine,
                             "vae": vae, "resolution": res, "clip": c["name"], "seconds": time.perf_counter() - t0})
                for sampler, steps in configs:
                    det = sampler == "det"
                    nfe = 1 if det else (2 * steps - 1 if sampler == "heun" else steps * NFE_PER_STEP[sampler])
                    est = None
                    if "decompose" in tasks or "relight" in tasks:
                        est, t_dec = _timed(r.decompose, b["rgb"], GBUFFERS, steps, "euler" if det else sampler,
                                            seed, det=det, alpha=b["alpha"])
                        if "decompose" in tasks:
                            add("decompose", label, sampler, steps, nfe, res, t_dec,
                                gbuffer_scores(est, gb, b["alpha"]), c["name"], vae, engine)
                    if det:
                        sampler_r, steps_r = "euler", 1  # the forward model has no one-step variant
                    else:
                        sampler_r, steps_r = sampler, steps
                    if "render" in tasks and not det:
                        img, t = _timed(r.render, gba, c["env"], c["cams"], c["e2w"], steps=steps_r,
                                        sampler=sampler_r, seed=seed)
                        add("render", label, sampler, steps, nfe, res, t, image_scores(img, b["rgb"], b["alpha"]),
                            c["name"], vae, engine)
                    if "relight" in tasks:
                        tg = c["target"]
                        img, t = _timed(r.render, dict(est), tg["env"], tg["cameras"], tg["env_to_world"],
                                        steps=steps_r, sampler=sampler_r, seed=seed)
                        sc = image_scores(img, tg["rgb"], tg["alpha"])
                        sc["target"] = tg["kind"]
                        add("relight", label, f"{sampler}+euler1" if det else sampler, steps, nfe, res, t_dec + t, sc,
                            c["name"], vae, engine)
                    log(f"bench: {label} {vae} {engine} {res}px {sampler} {steps}: done")
    if classic and "render" in tasks:
        for res, cs in cases.items():
            for c in cs:
                b = c["bufs"]
                gb = {k: b[k] for k in GBUFFERS if k in b}
                for name, fn in (("splitsum", render_splitsum), ("ssrt", render_ssrt)):
                    try:
                        img, t = _timed(fn, gb, c["env"], c["cams"], c["e2w"], b["alpha"])
                    except DiffrenError as e:
                        notes.append(f"classic {name}: skipped ({e})")
                        continue
                    add("render", "classic", name, 0, 0, res, t, image_scores(img, b["rgb"], b["alpha"]), c["name"])
    return _aggregate(rows), rows, notes, cold


def bench_targets(bundle_dir, case, threads: int, repeats: int, engines=("onnxruntime",), log=print) -> dict:
    """The issue's ratios measured head to head: each pair (or set) of settings runs on the same
    clip *interleaved*, ``repeats`` rounds, so slow moments of the machine hit every side alike;
    median seconds per setting (the pipeline call only: scoring is not timed), ratios of
    medians, and the quality of each setting.

    * det. one-step vs Euler × 20 (decompose, same VAE, precision and engine), per precision
      (stored, int8) and engine;
    * int8 vs the stored (fp16w / fp32) graphs (render Euler × 4, relight det. + Euler × 1);
    * the five G-buffers sampled as one batch vs one at a time (decompose Euler × 4);
    * each engine on the stored graphs (decompose det., render Euler × 4).
    """
    from runtime.bundle import load_bundle
    from runtime.evaluate import gbuffer_scores, image_scores
    from runtime.formats import GBUFFERS
    from runtime.pipeline import Renderer

    b, rgb, alpha = case["bufs"], case["bufs"]["rgb"], case["bufs"]["alpha"]
    gb = {k: b[k] for k in GBUFFERS if k in b}
    gba = dict(gb, alpha=alpha)
    tg = case["target"]

    def renderer(**kw):
        r = Renderer(load_bundle(bundle_dir, threads=threads, precision=kw.pop("precision", "fp32"),
                                 engine=kw.pop("engine", "onnxruntime")), **kw)
        r.decompose(rgb, GBUFFERS, 1, "euler", 0, alpha=alpha)  # sessions / compilation for these shapes
        if r.bundle.has_graph("inverse_unet_det"):
            r.decompose(rgb, GBUFFERS, det=True, alpha=alpha)
        r.render(gba, case["env"], case["cams"], case["e2w"], steps=1)
        return r

    # each setting: (the work that is timed, its scoring, untimed)
    def dec(r, det=False, steps=20):
        return (lambda: r.decompose(rgb, GBUFFERS, steps, "euler", 0, det=det, alpha=alpha),
                lambda est: gbuffer_scores(est, gb, alpha))

    def ren(r, steps=4):
        return (lambda: r.render(gba, case["env"], case["cams"], case["e2w"], steps=steps),
                lambda img: image_scores(img, b["rgb"], alpha))

    def relight(r):
        def fn():
            est = r.decompose(rgb, GBUFFERS, det=True, alpha=alpha)
            return r.render(est, tg["env"], tg["cameras"], tg["env_to_world"], steps=1)
        return fn, lambda img: image_scores(img, tg["rgb"], tg["alpha"])

    def race(name, settings: dict) -> dict:
        ts = {k: [] for k in settings}
        scores = {}
        for _ in range(max(1, repeats)):
            for k, (work, score) in settings.items():
                t0 = time.perf_counter()
                result = work()
                ts[k].append(time.perf_counter() - t0)
                scores[k] = score(result)
        med = {k: float(np.median(v)) for k, v in ts.items()}
        first = next(iter(settings))
        log(f"bench: targets {name} done")
        return {"name": name, "repeats": max(1, repeats),
                "settings": [{"setting": k, "median_s": med[k], "min_s": float(np.min(ts[k])),
                              "vs_first": med[k] / med[first], **scores[k]} for k in settings]}

    base = renderer()
    out = {"vae": base.vae, "gbuffer_decoder": base.gbuffer_decoder, "races": []}
    has_det = base.bundle.has_graph("inverse_unet_det")
    have_int8 = any("int8" in (g.get("variants") or {}) for g in base.bundle.manifest["graphs"].values())
    if has_det:
        # the ratio depends on how the VAE's cost compares with one UNet call, which differs per
        # precision and engine: one interleaved pair per configuration, each at equal graphs
        configs = [("stored", "onnxruntime")] + ([("int8", "onnxruntime")] if have_int8 else [])
        for e in engines:
            if e != "onnxruntime":
                configs += [("stored", e)] + ([("int8", e)] if have_int8 and e == "openvino" else [])
        for prec, e in configs:
            r = base if (prec, e) == ("stored", "onnxruntime") else renderer(
                precision="int8" if prec == "int8" else "fp32", engine=e)
            tag = prec if e == "onnxruntime" else f"{prec} @{e}"
            out["races"].append(race(f"decompose: det. one-step vs Euler × 20 ({tag}; same VAE, same graphs)",
                                     {"Euler × 20": dec(r), "det.": dec(r, det=True)}))
            del r
    if have_int8:
        # int8 on onnxruntime, and on OpenVINO when it is benched (its int8 kernels differ)
        sides = {"stored": base, "int8": renderer(precision="int8")}
        if "openvino" in engines:
            sides.update({"stored @openvino": renderer(engine="openvino"),
                          "int8 @openvino": renderer(precision="int8", engine="openvino")})
        out["races"].append(race("render Euler × 4: int8 vs stored graphs", {k: ren(r) for k, r in sides.items()}))
        if has_det:
            out["races"].append(race("relight det. + Euler × 1: int8 vs stored graphs",
                                     {k: relight(r) for k, r in sides.items()}))
        del sides
    if base.bundle.has_graph("gbuffer_decoder") and has_det:
        per = renderer(gbuffer_decoder="per-buffer")
        r_joint = base if base.gbuffer_decoder == "joint" else renderer(gbuffer_decoder="joint")
        out["races"].append(race("decompose det.: G-buffers decoded one by one vs in one joint pass",
                                 {"per-buffer": dec(per, det=True), "joint": dec(r_joint, det=True)}))
        out["races"].append(race("decompose: det. one-step vs Euler × 20, G-buffers decoded one by one (per-buffer)",
                                 {"Euler × 20": dec(per), "det.": dec(per, det=True)}))
        del per, r_joint
    one = renderer(buffer_batch=1)
    out["races"].append(race("decompose Euler × 4: one buffer per call vs the five as one batch",
                             {"buffer_batch=1": dec(one, steps=4), "buffer_batch=5 (default)": dec(base, steps=4)}))
    del one
    others = {e: renderer(engine=e) for e in engines if e != "onnxruntime"}
    if others:
        rs = {"onnxruntime": base, **others}
        if has_det:
            out["races"].append(race("decompose det.: engines on the stored graphs",
                                     {e: dec(r, det=True) for e, r in rs.items()}))
        out["races"].append(race("render Euler × 4: engines on the stored graphs", {e: ren(r) for e, r in rs.items()}))
    return out


def _aggregate(rows):
    """Mean over clips per (task, precision, sampler, steps, resolution)."""
    groups: dict[tuple, list] = {}
    for r in rows:
        groups.setdefault((r["task"], r["precision"], r["sampler"], r["steps"], r["resolution"]), []).append(r)
    out = []
    for (task, prec, sampler, steps, res), rs in groups.items():
        agg = {"task": task, "precision": prec, "sampler": sampler, "steps": steps, "resolution": res,
               "nfe": rs[0]["nfe"], "clips": len(rs)}
        for k in rs[0]:
            if k in agg or k == "clip":
                continue
            vals = [x[k] for x in rs if isinstance(x.get(k), (int, float))]
            if vals:
                agg[k] = float(np.nanmean(vals)) if not all(np.isnan(vals)) else float("nan")
            elif isinstance(rs[0].get(k), str):
                agg[k] = rs[0][k]
        out.append(agg)
    return out


# --------------------------------------------------------------------------- one denoiser step


def record_step_feeds(bundle_dir, case, threads, seed, decompose: bool = False) -> dict:
    """The forward_unet inputs the pipeline feeds at one step (recorded from a 1-step render);
    with ``decompose``, the inverse_unet inputs of a 1-step decomposition of one buffer."""
    from runtime.bundle import load_bundle
    from runtime.formats import GBUFFERS
    from runtime.pipeline import Renderer

    bundle = load_bundle(bundle_dir, threads=threads)
    rec = {}
    orig = bundle.run

    want = "inverse_unet" if decompose else "forward_unet"

    def run(name, feeds):
        if name == want and not rec:
            rec.update({k: np.array(v, copy=True) for k, v in feeds.items()})
        return orig(name, feeds)

    bundle.run = run
    b = case["bufs"]
    if decompose:
        Renderer(bundle).decompose(b["rgb"], ["albedo"], 1, "euler", seed)
        return rec
    Renderer(bundle).render(dict({k: b[k] for k in GBUFFERS if k in b}, alpha=b["alpha"]), case["env"], case["cams"],
                            case["e2w"], steps=1, seed=seed)
    return rec


def bench_vae_graphs(bundle_dir, rgb: np.ndarray, threads: int, repeats: int, peak_gflops=None) -> dict:
    """Median time and FLOPs of one call of each VAE graph (full and tiny) on the clip's frames,
    as the pipeline feeds them (one batch of ``Renderer.batch`` frames, padded size)."""
    from runtime.bundle import load_bundle
    from runtime.encodings import rgb_encode
    from runtime.pipeline import Renderer, pad_frames

    bundle = load_bundle(bundle_dir, threads=threads)
    r = Renderer(bundle)
    x, _ = pad_frames(rgb_encode(rgb[: r.batch]), bundle.pad_multiple)
    img = np.ascontiguousarray(x.transpose(0, 3, 1, 2), np.float32)
    lat = np.asarray(bundle.run("vae_encoder", {"image": img})["latent"], np.float32)
    unet = None
    out = {"frames": int(img.shape[0]), "height": int(img.shape[2]), "width": int(img.shape[3]), "threads": threads,
           "repeats": max(1, repeats), "graphs": {}}
    from runtime.encodings import pack_gbuffer_latents
    from runtime.formats import GBUFFERS

    scaled = lat * np.float32(bundle.latent_scale)
    for g in ("vae_encoder", "vae_encoder_tiny", "vae_decoder", "vae_decoder_tiny", "gbuffer_decoder"):
        if not bundle.has_graph(g):
            continue
        if g == "gbuffer_decoder":  # all five buffers of these frames in one call
            feeds = {"latents": pack_gbuffer_latents({b: scaled for b in GBUFFERS})}
        else:
            feeds = {"image": img} if "encoder" in g else {"latent": lat}
        t = _time_calls(lambda g=g, feeds=feeds: bundle.run(g, feeds), repeats)
        try:
            t["gflop"] = count_macs(bundle.graph_file(g), feeds)["gflop"]
            t["gflops"] = t["gflop"] / t["median_s"]
            t["pct_peak"] = 100 * t["gflops"] / peak_gflops if peak_gflops else None
        except Exception as e:  # onnx missing or shapes unresolved: time only
            t["flops_error"] = str(e)[:200]
        out["graphs"][g] = t
    rec = record_step_feeds(bundle_dir, {"bufs": {"rgb": rgb[: r.batch]}, "env": None, "cams": None, "e2w": None},
                            threads, 0, decompose=True) if bundle.has_graph("inverse_unet") else None
    if rec:
        unet = _time_calls(lambda: bundle.run("inverse_unet", rec), repeats)["median_s"]
        out["inverse_unet_step_s"] = unet
        for t in out["graphs"].values():
            t["unet_steps"] = t["median_s"] / unet
    return out


#: Ops that only compute shapes (dynamic-shape bookkeeping), grouped in the op profile.
_SHAPE_OPS = ("Shape", "Gather", "Unsqueeze", "Squeeze", "Concat", "Slice", "Reshape", "ConstantOfShape", "Range",
              "Expand", "Cast", "Equal", "Where")


def profile_ops(path, feeds: dict, threads: int, runs: int = 10) -> dict:
    """Share of onnxruntime kernel time per op type over ``runs`` calls (its own profiler):
    where a denoiser step's time goes besides the GEMM-like Conv / MatMul / Gemm."""
    with tempfile.TemporaryDirectory() as tmp:
        sess = _ort_session(path, threads, profile_prefix=str(Path(tmp) / "prof"))
        cast = {i.name: np.ascontiguousarray(feeds[i.name], np.float32 if i.type == "tensor(float)" else np.int64)
                for i in sess.get_inputs()}
        sess.run(None, cast)  # warm-up, in the profile but dropped below by run count
        for _ in range(max(1, runs)):
            sess.run(None, cast)
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: dict[str, float] = {}
    for e in events:
        if e.get("cat") == "Node" and str(e.get("name", "")).endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            per_op[op] = per_op.get(op, 0.0) + float(e["dur"])
    total = sum(per_op.values()) or 1.0
    out = {"runs": runs + 1, "kernel_ms_per_run": total / (runs + 1) / 1e3, "share": {}}
    shape_share = sum(v for k, v in per_op.items() if k in _SHAPE_OPS) / total
    for op, v in sorted(per_op.items(), key=lambda kv: -kv[1]):
        if op not in _SHAPE_OPS:
            out["share"][op] = v / total
    out["share"]["shape ops (" + "/".join(k for k in _SHAPE_OPS if k in per_op) + ")"] = shape_share
    out["gemm_like_share"] = sum(out["share"].get(k, 0.0) for k in ("Conv", "MatMul", "Gemm", "FusedConv",
                                                                      "FusedMatMul", "QLinearConv"))
    return out


def bench_buffer_batch(bundle_dir, rgb: np.ndarray, threads: int, repeats: int, peak_gflops=None) -> dict:
    """The inverse denoiser as decompose runs it: one buffer per call (B = 1) against all five
    G-buffers in one call (B = 5, the pipeline's default ``buffer_batch``): ms per buffer
    evaluation, GFLOP/s and % of the GEMM peak, for the sampled and the det. graph."""
    from runtime.bundle import load_bundle
    from runtime.formats import GBUFFERS

    rec = record_step_feeds(bundle_dir, {"bufs": {"rgb": rgb}, "env": None, "cams": None, "e2w": None},
                            threads, 0, decompose=True)
    bundle = load_bundle(bundle_dir, threads=threads)
    n = len(GBUFFERS)
    rng = np.random.default_rng(0)
    out = {"frames": int(rec["x"].shape[1]), "latent": list(rec["x"].shape[-2:]), "threads": threads, "rows": []}
    for graph in ("inverse_unet", "inverse_unet_det"):
        if not bundle.has_graph(graph):
            continue
        feeds = {}
        for B in (1, n):
            feeds[B] = {"x": rng.standard_normal((B,) + rec["x"].shape[1:]).astype(np.float32),
                        "c_noise": np.full((B,), rec["c_noise"][0], np.float32),
                        "cond": np.repeat(rec["cond"], B, axis=0), "domain": np.arange(B, dtype=np.int64)}
            bundle.run(graph, feeds[B])  # warm-up
        # interleaved: n calls of B = 1, then one call of B = n, ``repeats`` times (one machine state for both)
        ts: dict[int, list] = {1: [], n: []}
        for _ in range(max(1, repeats)):
            for B, calls in ((1, n), (n, 1)):
                t0 = time.perf_counter()
                for _ in range(calls):
                    bundle.run(graph, feeds[B])
                ts[B].append((time.perf_counter() - t0) / calls)
        for B in (1, n):
            t = {"median_s": float(np.median(ts[B])), "min_s": float(np.min(ts[B])), "runs": len(ts[B])}
            row = {"graph": graph, "B": B, **t, "ms_per_buffer": 1e3 * t["median_s"] / B,
                   "speedup_per_buffer": (np.median(ts[1]) * n / np.median(ts[n])) if B == n else 1.0}
            try:
                row["gflop"] = count_macs(bundle.graph_file(graph), feeds[B])["gflop"]
                row["gflops"] = row["gflop"] / t["median_s"]
                row["pct_peak"] = 100 * row["gflops"] / peak_gflops if peak_gflops else None
            except Exception as e:  # onnx missing or shapes unresolved: time only
                row["flops_error"] = str(e)[:200]
            out["rows"].append(row)
        if graph == "inverse_unet":
            out["profile"] = profile_ops(bundle.graph_file(graph), feeds[n], threads, runs=max(3, repeats // 2))
    return out


def _ort_session(path, threads, overrides=None, spinning=False, profile_prefix=None):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    so.log_severity_level = 3
    if profile_prefix is not None:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    for k, v in (overrides or {}).items():
        so.add_free_dimension_override_by_name(k, int(v))
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _time_calls(fn, repeats: int) -> dict:
    fn()  # warm-up
    ts = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return {"median_s": float(np.median(ts)), "min_s": float(np.min(ts)), "runs": len(ts)}


def count_macs(path, feeds: dict) -> dict:
    """Conv / MatMul / Gemm multiply-accumulates of the graph at the shapes of ``feeds``.

    Shapes come from ONNX shape inference (with data propagation, on the graph with its
    inputs fixed to these shapes); any Conv/MatMul/Gemm whose shapes inference leaves
    unknown is reported in ``unresolved``."""
    import onnx
    from onnx import numpy_helper, shape_inference

    m = onnx.load(str(path))
    for i in m.graph.input:
        if i.name in feeds:
            dims = i.type.tensor_type.shape.dim
            for d, n in zip(dims, np.shape(feeds[i.name])):
                d.ClearField("dim_param")
                d.dim_value = int(n)
    m = shape_inference.infer_shapes(m, data_prop=True)
    shapes = {}
    for v in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        dims = v.type.tensor_type.shape.dim
        if all(d.HasField("dim_value") for d in dims):
            shapes[v.name] = [int(d.dim_value) for d in dims]
    for init in m.graph.initializer:
        shapes[init.name] = list(init.dims)
    for n in m.graph.node:
        if n.op_type == "Constant" and n.attribute and n.attribute[0].name == "value":
            shapes[n.output[0]] = list(numpy_helper.to_array(n.attribute[0].t).shape)
    macs = {"Conv": 0, "MatMul": 0, "Gemm": 0}
    wanted = [t for n in m.graph.node if n.op_type in macs for t in (n.input[0], n.input[1], n.output[0])]
    missing = sorted({t for t in wanted if t not in shapes})
    method = "onnx shape inference (data_prop)"
    if missing:  # Reshapes fed by Shape arithmetic defeat onnx's inference: read those shapes off one run
        shapes.update(_shapes_from_run(path, feeds, missing))
        method += f" + one onnxruntime run for {len(missing)} tensors it left unknown"
    unresolved = []
    for n in m.graph.node:
        if n.op_type not in macs:
            continue
        a, b, y = shapes.get(n.input[0]), shapes.get(n.input[1]), shapes.get(n.output[0])
        if a is None or b is None or y is None:
            unresolved.append(n.name or n.op_type)
            continue
        if n.op_type == "Conv":  # W [Cout, Cin/g, k...]: each output value takes Cin/g·Πk MACs
            macs["Conv"] += int(np.prod(y)) * int(np.prod(b[1:]))
        elif n.op_type == "MatMul":
            macs["MatMul"] += int(np.prod(y)) * int(a[-1])
        else:
            trans_a = next((at.i for at in n.attribute if at.name == "transA"), 0)
            macs["Gemm"] += int(np.prod(y)) * int(a[0] if trans_a else a[-1])
    return {"macs": macs, "total_macs": int(sum(macs.values())), "gflop": 2 * sum(macs.values()) / 1e9,
            "unresolved": unresolved, "shape_method": method}


def _shapes_from_run(path, feeds: dict, names: list[str]) -> dict:
    """Shapes of the tensors ``names`` from one onnxruntime run with them added as graph outputs
    (graph optimisation off, so every named tensor still exists)."""
    import onnx
    import onnxruntime as ort

    m = onnx.load(str(path))
    known = {o.name for o in m.graph.output}
    for t in names:
        if t not in known:
            m.graph.output.append(onnx.ValueInfoProto(name=t))
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.log_severity_level = 3
    s = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    types = {i.name: (np.int64 if "int64" in i.type else np.float32) for i in s.get_inputs()}
    outs = s.run(names, {k: np.asarray(feeds[k], types[k]) for k in types})
    return {k: list(np.shape(v)) for k, v in zip(names, outs)}


def _matmul_model(n: int):
    """An ONNX graph of one fp32 ``C = A @ B`` with A, B ``[n, n]`` (ImportError without onnx)."""
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("MatMul", ["A", "B"], ["C"])], "gemm",
                          [helper.make_tensor_value_info("A", TensorProto.FLOAT, [n, n]),
                           helper.make_tensor_value_info("B", TensorProto.FLOAT, [n, n])],
                          [helper.make_tensor_value_info("C", TensorProto.FLOAT, [n, n])])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def gemm_peak(n: int, threads: int, repeats: int = 5) -> dict:
    """Measured fp32 GEMM throughput of an n×n×n matmul: numpy (its BLAS) and onnxruntime."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    b = rng.standard_normal((n, n)).astype(np.float32)
    flop = 2.0 * n ** 3
    t_np = _time_calls(lambda: a @ b, repeats)
    out = {"n": n, "numpy_gflops": flop / t_np["min_s"] / 1e9}
    try:
        model = _matmul_model(n)
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
        t = _time_calls(lambda: s.run(None, {"A": a, "B": b}), repeats)
        out["ort_gflops"] = flop / t["min_s"] / 1e9
    except ImportError:
        out["ort_gflops"] = None
    out["peak_gflops"] = max(v for v in (out["numpy_gflops"], out["ort_gflops"]) if v)
    # bf16 keeps climbing past n (measured: 2048³ ≈ 250, 4096³ ≈ 460 GFLOP/s here): best of n and 2n
    big = rng.standard_normal((2 * n, 2 * n)).astype(np.float32)
    bf16 = [_bf16_gemm_peak(x, x, threads, repeats) for x in (a, big)]
    out["bf16_gflops"] = max(bf16) if all(v is not None for v in bf16) else None
    out["bf16_n"] = 2 * n if out["bf16_gflops"] is not None and bf16[1] >= bf16[0] else n
    return out


def _bf16_gemm_peak(a: np.ndarray, b: np.ndarray, threads: int, repeats: int) -> float | None:
    """bf16 GEMM throughput of ``a @ b`` (square) on OpenVINO (bf16 compute hint), where the CPU
    has bf16 (AVX512-BF16 / AMX): the peak an OpenVINO bf16 step is held against. None if
    OpenVINO or bf16 is missing."""
    try:
        import onnx
        import openvino as ov
    except ImportError:
        return None
    if "BF16" not in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        return None
    from runtime.openvino_engine import OpenVINOSession

    model = _matmul_model(a.shape[0])
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "gemm.onnx"
        onnx.save(model, str(path))
        sess = OpenVINOSession(path, threads, "bf16")
        t = _time_calls(lambda: sess.run(["C"], {"A": a, "B": b}), repeats)
    return 2.0 * a.shape[0] ** 3 / t["min_s"] / 1e9


def bench_step(bundle_dir, feeds, precisions, threads, repeats, want_torch, want_ov, log=print) -> dict:
    """One forward_unet evaluation: ORT per precision, true fp16, session tuning, torch, OpenVINO."""
    from runtime.bundle import load_bundle

    res: dict = {"graph": "forward_unet", "shapes": {k: list(np.shape(v)) for k, v in feeds.items()},
                 "threads": threads, "ort": {}, "notes": []}
    fp32 = load_bundle(bundle_dir, threads=threads)
    path32 = fp32.graph_file("forward_unet")
    try:
        res["flops"] = count_macs(path32, feeds)
    except ImportError:
        res["flops"] = None
        res["notes"].append("FLOP count skipped: the onnx package is not installed")
    ref = None
    for prec in precisions:
        b = load_bundle(bundle_dir, threads=threads, precision=prec)
        stored = prec == "fp32"  # the bundle's own graph, whatever its storage (fp32 or fp16w)
        if b.graph_precision("forward_unet") != prec and not stored:
            continue
        out = b.run("forward_unet", feeds)["F_x"]
        ref = out if stored else ref
        prec = b.graph_precision("forward_unet")
        t = _time_calls(lambda: b.run("forward_unet", feeds), repeats)
        t["file_bytes"] = b.graph_file("forward_unet").stat().st_size
        if ref is not None:
            t["max_abs_diff_vs_fp32"] = float(np.max(np.abs(out - ref)))
        res["ort"][prec] = t
    if res["flops"]:
        for prec, t in res["ort"].items():
            t["gflops"] = res["flops"]["gflop"] / t["median_s"]

    sess32 = _ort_session(path32, threads)
    cast = {i.name: np.ascontiguousarray(feeds[i.name], np.float32 if i.type == "tensor(float)" else np.int64)
            for i in sess32.get_inputs()}
    # true fp16 compute: the DESIGN's "fp16 is a storage format on the CPU provider", measured
    try:
        import onnx
        from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16
        from onnx import TensorProto, numpy_helper

        m16 = convert_float_to_float16(onnx.load(str(path32)), keep_io_types=True, disable_shape_infer=True,
                                       op_block_list=list(DEFAULT_OP_BLOCK_LIST) + ["Resize"])
        consts = {n.output[0]: n for n in m16.graph.node if n.op_type == "Constant"}
        for node in m16.graph.node:
            if node.op_type == "Resize":
                for k in (1, 2):
                    c = consts.get(node.input[k]) if len(node.input) > k else None
                    if c is not None and c.attribute[0].t.data_type == TensorProto.FLOAT16:
                        a = numpy_helper.to_array(c.attribute[0].t).astype(np.float32)
                        c.attribute[0].t.CopyFrom(numpy_helper.from_array(a, c.attribute[0].t.name))
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.log_severity_level = 3
        s16 = ort.InferenceSession(m16.SerializeToString(), so, providers=["CPUExecutionProvider"])
        o16 = s16.run(None, cast)[0]
        t = _time_calls(lambda: s16.run(None, cast), repeats)
        t["max_abs_diff_vs_fp32"] = float(np.max(np.abs(o16 - ref))) if ref is not None else None
        t["casts_in_graph"] = sum(1 for n in m16.graph.node if n.op_type == "Cast")
        res["true_fp16"] = t
    except Exception as e:  # onnx missing, or a converter that cannot handle the graph
        res["true_fp16"] = None
        res["notes"].append(f"true fp16 compute not measured ({type(e).__name__}: {str(e)[:120]})")

    # session tuning (measured, not assumed)
    tuning = {}
    dims = {"B": cast["x"].shape[0], "F": cast["x"].shape[1], "h": cast["x"].shape[3], "w": cast["x"].shape[4]}
    for name, kw in (("dynamic (shipped)", {}), ("override B=1", {"overrides": {"B": dims["B"]}}),
                     ("override B,F,h,w", {"overrides": dims}), ("allow_spinning=1", {"spinning": True})):
        try:
            s = _ort_session(path32, threads, **kw)
            tuning[name] = _time_calls(lambda s=s: s.run(None, cast), repeats)
        except Exception as e:
            tuning[name] = {"error": str(e)[:200]}
    io = sess32.io_binding()
    for k, v in cast.items():
        io.bind_cpu_input(k, v)
    out_buf = np.empty(cast["x"].shape, np.float32)
    io.bind_output("F_x", "cpu", 0, np.float32, list(out_buf.shape), out_buf.ctypes.data)
    tuning["io binding (preallocated output)"] = _time_calls(lambda: sess32.run_with_iobinding(io), repeats)
    res["session_tuning"] = tuning

    if want_torch:
        try:
            import torch  # noqa: F401  (optional: only this comparison uses it)
        except ImportError:
            res["torch"] = None
            res["notes"].append("torch eager skipped: torch is not installed")
        else:
            try:
                res["torch"] = _torch_eager(path32, cast, threads, repeats, ref)
            except Exception as e:
                res["torch"] = None
                res["notes"].append(f"torch eager failed ({type(e).__name__}: {str(e)[:160]})")
    else:
        res["notes"].append("torch eager skipped (--no-torch)")
    if want_ov:
        res["openvino"] = _openvino(bundle_dir, res, cast, threads, repeats, ref, precisions)
    else:
        res["notes"].append("OpenVINO skipped (--no-openvino)")
    log("bench: denoiser step measured")
    return res


def _openvino(bundle_dir, res, cast, threads, repeats, ref, precisions):
    """One forward_unet step on OpenVINO through the runtime's own engine
    (runtime/openvino_engine.py: static shapes, LATENCY hint, explicit inference precision)."""
    try:
        import openvino as ov
    except ImportError:
        res["notes"].append("OpenVINO skipped: not installed (pip install openvino)")
        return None
    from runtime.bundle import load_bundle
    from runtime.openvino_engine import OpenVINOSession

    out = {"version": ov.__version__}

    def step(path, precision):
        sess = OpenVINOSession(path, threads, precision)
        o = sess.run(["F_x"], cast)[0]  # compiles for these shapes
        t = _time_calls(lambda: sess.run(["F_x"], cast), repeats)
        t["max_abs_diff_vs_ort_fp32"] = float(np.max(np.abs(o - ref))) if ref is not None else None
        return t

    for prec in precisions:
        b = load_bundle(bundle_dir, precision=prec)
        if b.graph_precision("forward_unet") != prec and prec != "fp32":
            continue
        prec = b.graph_precision("forward_unet")
        try:
            out[prec] = step(b.graph_file("forward_unet"), "f32")
        except Exception as e:
            out[prec] = {"error": f"{type(e).__name__}: {str(e)[:200]}"}
    res["notes"].append("OpenVINO: CPU plugin through runtime/openvino_engine.py (INFERENCE_PRECISION_HINT=f32, no "
                        "silent bf16; static shapes; LATENCY hint; same thread count)")
    try:  # bf16 compute where the CPU has it (AVX512-BF16 / AMX): the same file, a measured accuracy cost
        if "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
            out["bf16 compute"] = step(load_bundle(bundle_dir).graph_file("forward_unet"), "bf16")
            res["notes"].append("OpenVINO bf16 compute: INFERENCE_PRECISION_HINT=bf16 on the stored graph (this CPU "
                                "reports BF16); its % of peak is against the bf16 GEMM peak; offered as --engine openvino-bf16")
    except Exception as e:
        out["bf16 compute"] = {"error": f"{type(e).__name__}: {str(e)[:200]}"}
    return out


# --------------------------------------------------------------------------- torch eager on the ONNX graph


def _torch_eager(path, feeds, threads, repeats, ref) -> dict:
    """Execute the ONNX graph op by op with torch functions (eager), same weights and inputs."""
    import onnx
    import torch

    torch.set_num_threads(int(threads))
    run = _torch_program(onnx.load(str(path)))
    tfeeds = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in feeds.items()}
    with torch.inference_mode():
        out = run(tfeeds)[0].numpy()
        t = _time_calls(lambda: run(tfeeds), repeats)
    # the graph's shape arithmetic (Shape/Gather/Concat…) runs as torch ops too, one Python call each:
    # a fair account of eager execution of *this* graph, an upper bound on a hand-written module's
    t["max_abs_diff_vs_ort"] = float(np.max(np.abs(out - ref))) if ref is not None else None
    t["torch"] = torch.__version__
    t["ops"] = run.n_ops
    return t


def _torch_program(model):
    import torch
    import torch.nn.functional as F
    from onnx import numpy_helper

    g = model.graph
    consts = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in g.initializer}
    dt = {1: torch.float32, 10: torch.float16, 11: torch.float64, 7: torch.int64, 6: torch.int32, 9: torch.bool}

    def attrs(n):
        from onnx import helper

        return {a.name: helper.get_attribute_value(a) for a in n.attribute}

    def ints(t):
        return [int(v) for v in t.tolist()]

    def div(a, b):
        return torch.div(a, b, rounding_mode="trunc") if not a.is_floating_point() else a / b

    def slice_(x, starts, ends, axes=None, steps=None):
        starts, ends = ints(starts), ints(ends)
        axes = ints(axes) if axes is not None else list(range(len(starts)))
        steps = ints(steps) if steps is not None else [1] * len(starts)
        idx = [slice(None)] * x.dim()
        for s, e, a, st in zip(starts, ends, axes, steps):
            if st != 1:
                raise NotImplementedError("Slice with step ≠ 1")
            n = x.shape[a]
            s = max(0, min(n, s + n if s < 0 else s))
            e = max(0, min(n, e + n if e < 0 else e))
            idx[a] = slice(s, e)
        return x[tuple(idx)]

    def gather(x, i, axis=0):
        axis = axis % x.dim()
        i = torch.where(i < 0, i + x.shape[axis], i)
        out = torch.index_select(x, axis, i.reshape(-1))
        return out.reshape(tuple(x.shape[:axis]) + tuple(i.shape) + tuple(x.shape[axis + 1:]))

    def reshape(x, shape, allowzero=0):
        s = ints(shape)
        if not allowzero:
            s = [x.shape[k] if v == 0 else v for k, v in enumerate(s)]
        return x.reshape(s)

    def unsqueeze(x, axes):
        r = x.dim() + len(axes)
        for a in sorted(v % r for v in ints(axes)):
            x = x.unsqueeze(a)
        return x

    def conv(x, w, b=None, pads=None, strides=None, dilations=None, group=1, **_):
        nd = w.dim() - 2
        pads = list(pads or [0] * (2 * nd))
        fn = {1: F.conv1d, 2: F.conv2d, 3: F.conv3d}[nd]
        if pads[:nd] != pads[nd:]:
            x = F.pad(x, [p for k in reversed(range(nd)) for p in (pads[k], pads[k + nd])])
            pads = [0] * (2 * nd)
        return fn(x, w, b, stride=strides or 1, padding=pads[:nd], dilation=dilations or 1, groups=group)

    def gemm(a, b, c=None, alpha=1.0, beta=1.0, transA=0, transB=0):
        y = alpha * ((a.t() if transA else a) @ (b.t() if transB else b))
        return y + beta * c if c is not None else y

    def resize(x, roi=None, scales=None, sizes=None, mode="nearest", coordinate_transformation_mode="half_pixel",
               nearest_mode="round_prefer_floor", **_):
        mode = mode.decode() if isinstance(mode, bytes) else mode
        ctm = coordinate_transformation_mode
        ctm = ctm.decode() if isinstance(ctm, bytes) else ctm
        if mode != "nearest" or ctm != "asymmetric":
            raise NotImplementedError(f"Resize mode={mode} ctm={ctm}")
        if sizes is not None and sizes.numel():
            return F.interpolate(x, size=ints(sizes)[2:], mode="nearest")
        return F.interpolate(x, scale_factor=[float(v) for v in scales.tolist()[2:]], mode="nearest")

    ops = {
        "Add": lambda a, b: a + b, "Sub": lambda a, b: a - b, "Mul": lambda a, b: a * b, "Div": div,
        "Sqrt": torch.sqrt, "Sigmoid": torch.sigmoid, "Sin": torch.sin, "Cos": torch.cos, "Exp": torch.exp,
        "Tanh": torch.tanh, "Neg": torch.neg, "Erf": torch.erf, "Pow": torch.pow, "Equal": torch.eq,
        "Where": torch.where, "MatMul": torch.matmul, "Identity": lambda x: x,
        "Shape": lambda x: torch.tensor(list(x.shape), dtype=torch.int64),
        "Concat": lambda *xs, axis: torch.cat(xs, axis),
        "Gather": gather, "Reshape": reshape, "Unsqueeze": unsqueeze, "Slice": slice_,
        "Transpose": lambda x, perm: x.permute(*perm),
        "Cast": lambda x, to: x.to(dt[to]),
        "Softmax": lambda x, axis=-1: torch.softmax(x, axis),
        "Expand": lambda x, s: torch.broadcast_to(x, torch.broadcast_shapes(tuple(x.shape), tuple(ints(s)))),
        "ConstantOfShape": lambda s, value=None: torch.full(
            ints(s), float(numpy_helper.to_array(value).reshape(-1)[0]) if value is not None else 0.0,
            dtype=dt[value.data_type] if value is not None else torch.float32),
        "Conv": conv, "Gemm": gemm, "Resize": resize,
        "InstanceNormalization": lambda x, s, b, epsilon=1e-5: F.instance_norm(x, weight=s, bias=b, eps=epsilon),
        "LayerNormalization": lambda x, s, b=None, axis=-1, epsilon=1e-5: F.layer_norm(
            x, tuple(x.shape[axis % x.dim():]), s, b, epsilon),
    }
    program = []
    for n in g.node:
        a = attrs(n)
        if n.op_type == "Constant":
            consts[n.output[0]] = torch.from_numpy(numpy_helper.to_array(a["value"]).copy())
            continue
        if n.op_type not in ops:
            raise NotImplementedError(f"op {n.op_type}")
        program.append((ops[n.op_type], list(n.input), list(n.output), a))
    outputs = [o.name for o in g.output]

    def run(feeds):
        env = dict(consts)
        env.update(feeds)
        for fn, ins, outs, a in program:
            args = [env[i] if i else None for i in ins]
            while args and args[-1] is None:
                args.pop()
            r = fn(*args, **a)
            env[outs[0]] = r
        return [env[o] for o in outputs]

    run.n_ops = len(program)
    return run


# --------------------------------------------------------------------------- report


def _rss_mb() -> float:
    """Peak resident set size of this process so far, MB (getrusage; NaN where unavailable)."""
    try:
        import resource
    except ImportError:  # not POSIX
        return float("nan")
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / 2**20


def _quality_key(task):
    return {"decompose": ("albedo_si_psnr", "albedo si-PSNR (dB)"), "render": ("psnr", "PSNR (dB)"),
            "relight": ("psnr", "PSNR (dB)")}[task]


def _fmt(v, nd=2):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "—"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def to_markdown(r: dict) -> str:
    L = ["# diffren bench", "", f"Bundle `{r['bundle']}`, split `{r['split']}` ({r['clips']} clips, "
         f"{r['frames'] or 'all'} frames), {r['threads']} threads, {r['machine']}.", ""]
    if r.get("label"):
        L += [f"**{r['label']}**", ""]
    L += [f"Protocol: {r['protocol']}", ""]
    for task in ("decompose", "render", "relight"):
        rows = [x for x in r["ladder"] if x["task"] == task]
        if not rows:
            continue
        L += [f"## {task}", ""]
        if task == "decompose":
            L += ["| precision[+VAE] | res | sampler | steps | NFE | s / clip | albedo PSNR | albedo si-PSNR | normal ° | "
                  "rough RMSE | metal RMSE |", "|---|---|---|---|---|---|---|---|---|---|---|"]
            for x in rows:
                L.append(f"| {x['precision']} | {x['resolution']} | {x['sampler']} | {x['steps']} | {x['nfe']} | "
                         f"{_fmt(x['seconds'], 3)} | {_fmt(x.get('albedo_psnr'))} | {_fmt(x.get('albedo_si_psnr'))} | "
                         f"{_fmt(x.get('normal_angular_deg'))} | {_fmt(x.get('roughness_rmse'), 3)} | "
                         f"{_fmt(x.get('metallic_rmse'), 3)} |")
        else:
            L += ["| precision[+VAE] | res | sampler | steps | NFE | s / clip | PSNR | SSIM | flicker |" +
                  (" target |" if task == "relight" else ""),
                  "|---|---|---|---|---|---|---|---|---|" + ("---|" if task == "relight" else "")]
            for x in rows:
                L.append(f"| {x['precision']} | {x['resolution']} | {x['sampler']} | {x['steps']} | {x['nfe']} | "
                         f"{_fmt(x['seconds'], 3)} | {_fmt(x.get('psnr'))} | {_fmt(x.get('ssim'), 3)} | "
                         f"{_fmt(x.get('flicker'), 4)} |" + (f" {x.get('target', '')} |" if task == "relight" else ""))
        L.append("")
    tg = r.get("targets")
    if tg and tg.get("races"):
        L += ["## Head to head (the ratios quoted in the README)", "",
              f"Each block runs its settings on the same clip interleaved, {tg['races'][0]['repeats']} rounds "
              f"(a slow moment of the machine hits every side alike); median seconds of the pipeline call (scoring "
              f"untimed), ratio of medians to the "
              f"block's first setting. VAE {tg['vae']}, G-buffers decoded {tg.get('gbuffer_decoder', 'per-buffer')} "
              f"unless named; stored graphs unless named.", ""]
        for race in tg["races"]:
            L += [f"**{race['name']}**", "", "| setting | median s | min s | × first | quality |", "|---|---|---|---|---|"]
            for x in race["settings"]:
                if "psnr" in x:
                    q = f"PSNR {_fmt(x['psnr'])} dB, SSIM {_fmt(x.get('ssim'), 3)}"
                else:
                    q = (f"albedo si-PSNR {_fmt(x.get('albedo_si_psnr'))} dB, normals {_fmt(x.get('normal_angular_deg'))}°, "
                         f"rough RMSE {_fmt(x.get('roughness_rmse'), 3)}")
                L.append(f"| {x['setting']} | {x['median_s']:.3f} | {x['min_s']:.3f} | {x['vs_first']:.3f} | {q} |")
            L.append("")
    if r.get("cold_start"):
        L += ["## Cold start", "",
              "First decompose (sampled, then det.) + render of the clip by a fresh bundle: session creation, "
              "onnxruntime graph optimisation / OpenVINO compilation for these shapes, first runs. Not in the rows "
              "above.", "", "| precision[+VAE] | engine | res | s |", "|---|---|---|---|"]
        for x in r["cold_start"]:
            L.append(f"| {x['precision']} | {x['engine']} | {x['resolution']} | {x['seconds']:.2f} |")
        L.append("")
    s = r.get("step")
    if s:
        L += ["## One denoiser step (forward_unet)", "",
              f"Inputs {', '.join(f'{k} {v}' for k, v in s['shapes'].items())}; {s['threads']} threads.", ""]
        if s.get("flops"):
            f = s["flops"]
            L += [f"Graph FLOPs (2 × MACs of Conv {f['macs']['Conv']:,}, MatMul {f['macs']['MatMul']:,}, Gemm "
                  f"{f['macs']['Gemm']:,}; shapes from {f['shape_method']}): **{f['gflop']:.4f} GFLOP**"
                  + (f" ({len(f['unresolved'])} ops with unresolved shapes not counted)" if f["unresolved"] else "")
                  + ".", ""]
        pk = r.get("gemm_peak") or {}
        if pk:
            L += [f"Measured fp32 GEMM peak ({pk['n']}³): numpy {_fmt(pk['numpy_gflops'], 1)} GFLOP/s, onnxruntime "
                  f"{_fmt(pk.get('ort_gflops'), 1)} GFLOP/s"
                  + (f"; bf16 GEMM peak (OpenVINO, bf16 hint, {pk.get('bf16_n')}³): {_fmt(pk['bf16_gflops'], 1)} GFLOP/s"
                     if pk.get("bf16_gflops") else "") + ".", ""]
        L += ["| engine | precision | median ms | min ms | GFLOP/s | % of GEMM peak | file MB | max abs Δ vs ORT fp32 |",
              "|---|---|---|---|---|---|---|---|"]

        def row(engine, prec, t, diff_key):
            gf = s["flops"]["gflop"] / t["median_s"] if s.get("flops") else None
            # each compute type against its own peak: bf16 compute against the bf16 GEMM peak
            peak = pk.get("bf16_gflops") if "bf16" in prec else pk.get("peak_gflops")
            pct = 100 * gf / peak if gf and peak else None
            mb = t.get("file_bytes", 0) / 1e6 if t.get("file_bytes") else None
            return (f"| {engine} | {prec} | {t['median_s'] * 1e3:.2f} | {t['min_s'] * 1e3:.2f} | {_fmt(gf, 1)} | "
                    f"{_fmt(pct, 1)} | {_fmt(mb, 2)} | {_fmt(t.get(diff_key), 6) if t.get(diff_key) is not None else '—'} |")

        for prec, t in s["ort"].items():
            L.append(row("onnxruntime", prec, t, "max_abs_diff_vs_fp32"))
        if s.get("true_fp16"):
            L.append(row("onnxruntime", "true fp16 compute (not offered)", s["true_fp16"], "max_abs_diff_vs_fp32"))
        if s.get("torch"):
            L.append(row(f"torch {s['torch']['torch']} eager (same graph, {s['torch']['ops']} ops)", "fp32", s["torch"],
                         "max_abs_diff_vs_ort"))
        for prec, t in (s.get("openvino") or {}).items():
            if prec == "version":
                continue
            if "error" in t:
                L.append(f"| OpenVINO {s['openvino']['version']} | {prec} | failed: {t['error'][:80]} | | | | | |")
            else:
                L.append(row(f"OpenVINO {s['openvino']['version']}", prec, t, "max_abs_diff_vs_ort_fp32"))
        L += ["", "Session tuning (fp32, same inputs):", "", "| option | median ms | min ms |", "|---|---|---|"]
        for k, t in s["session_tuning"].items():
            L.append(f"| {k} | {t['median_s'] * 1e3:.2f} | {t['min_s'] * 1e3:.2f} |" if "median_s" in t
                     else f"| {k} | error: {t.get('error', '')[:80]} | |")
        L.append("")
        for n in s["notes"]:
            L.append(f"* {n}")
        L.append("")
        if s.get("profile"):
            L += _profile_md(s["profile"], "forward_unet fp32, the inputs above")
    bb = r.get("buffer_batch")
    if bb and bb.get("rows"):
        L += ["## G-buffers sampled as one batch (decompose)", "",
              f"inverse_unet / inverse_unet_det on {bb['frames']} frames of {bb['latent'][0]}×{bb['latent'][1]} latents, "
              f"{bb['threads']} threads: one buffer per call (B = 1) against the five buffers in one call "
              f"(B = 5, `Renderer(buffer_batch=5)`, the default), timed interleaved.", "",
              "| graph | B | median ms / call | ms / buffer | speed-up per buffer | GFLOP / call | GFLOP/s | "
              "% of GEMM peak |", "|---|---|---|---|---|---|---|---|"]
        for x in bb["rows"]:
            L.append(f"| {x['graph']} | {x['B']} | {x['median_s'] * 1e3:.2f} | {x['ms_per_buffer']:.2f} | "
                     f"{_fmt(x.get('speedup_per_buffer'), 2)}× | {_fmt(x.get('gflop'), 3)} | {_fmt(x.get('gflops'), 1)} | "
                     f"{_fmt(x.get('pct_peak'), 1)} |")
        L.append("")
        if bb.get("profile"):
            L += _profile_md(bb["profile"], "inverse_unet fp32, B = 5")
    vg = r.get("vae_graphs")
    if vg:
        L += ["## VAE graphs", "", f"One call on {vg['frames']} frames of {vg['height']}×{vg['width']} "
              f"({vg['threads']} threads), median of {vg['repeats']} runs; GFLOP from the graph (2 × Conv/MatMul/Gemm MACs).",
              "", "| graph | median ms | GFLOP | GFLOP/s | % of GEMM peak | forward_unet steps of the same time |",
              "|---|---|---|---|---|---|"]
        for g, t in vg["graphs"].items():
            name = f"{g} (all 5 G-buffers)" if g == "gbuffer_decoder" else g
            L.append(f"| {name} | {t['median_s'] * 1e3:.1f} | {_fmt(t.get('gflop'), 2)} | {_fmt(t.get('gflops'), 1)} | "
                     f"{_fmt(t.get('pct_peak'), 1)} | {_fmt(t.get('unet_steps'), 1)} |")
        L.append("")
        if "gbuffer_decoder" in vg["graphs"]:
            L += ["decompose decodes its five G-buffers with five vae_decoder(_tiny) calls (per-buffer) or one "
                  "gbuffer_decoder call (joint, the default where the bundle has it and the VAE is not full).", ""]
    L += ["## Memory", "", "| after | peak RSS MB |", "|---|---|"]
    for k, v in r["peak_rss_mb"].items():
        L.append(f"| {k} | {v:.0f} |")
    if r["notes"]:
        L += ["", "## Notes", ""] + [f"* {n}" for n in r["notes"]]
    L += ["", f"Total bench time {r['seconds']:.1f} s. Plot: bench.png.", ""]
    return "\n".join(L)


def _profile_md(p: dict, what: str) -> list[str]:
    L = [f"Where the time goes ({what}; onnxruntime profiler, {p['runs']} runs, "
         f"{p['kernel_ms_per_run']:.1f} ms of kernels per run; GEMM-like ops "
         f"{100 * p['gemm_like_share']:.0f} %):", "", "| op | share of kernel time |", "|---|---|"]
    shown = list(p["share"].items())
    top = [kv for kv in shown if not kv[0].startswith("shape ops")][:10]
    rest = 1.0 - sum(v for _, v in top) - sum(v for k, v in shown if k.startswith("shape ops"))
    for op, v in top + [kv for kv in shown if kv[0].startswith("shape ops")]:
        L.append(f"| {op} | {100 * v:.1f} % |")
    L += [f"| other | {100 * max(rest, 0.0):.1f} % |", "",
          "The profiler times every node, so the many tiny shape ops carry its per-node overhead and their share "
          "is an upper bound: a session with every dimension fixed (session tuning, `override B,F,h,w`) folds them "
          "away and is not measurably faster.", ""]
    return L


_COLORS = {"fp32": (31, 119, 180), "fp16w": (44, 160, 44), "int8": (214, 39, 40), "classic": (90, 90, 90),
           "fp32+tiny-decoder": (148, 103, 189), "fp32+tiny": (227, 119, 194),
           "fp16w+tiny-decoder": (140, 86, 75), "fp16w+tiny": (188, 189, 34),
           "int8+tiny-decoder": (255, 127, 14), "int8+tiny": (23, 190, 207)}
#: Colours for series without one above (other engines' rows, e.g. "fp16w+tiny@openvino"), in order.
_EXTRA_COLORS = [(0, 0, 128), (128, 0, 128), (0, 128, 128), (128, 128, 0), (255, 0, 255), (0, 200, 0), (128, 64, 0),
                 (0, 0, 0)]


def _series_colors(ladder) -> dict:
    """precision label → RGB for every series of the ladder (fixed ones first, then the extras)."""
    out, extra = {}, iter(_EXTRA_COLORS * 4)
    for x in ladder:
        p = x["precision"]
        if p not in out:
            out[p] = _COLORS.get(p) or next(extra)
    return out


_MARKERS = {"euler": "o", "heun": "s", "dpmpp_2m": "^", "det": "D", "det+euler1": "D", "splitsum": "x", "ssrt": "+"}


def _annotated_series(ladder) -> set[str]:
    """The series whose points get text labels: the runtime's default (tiny VAE, as stored)
    if the bench ran it, else the first precision; plus the classic renderers."""
    have = [x["precision"] for x in ladder]
    for want in ("fp16w+tiny", "fp32+tiny", "fp16w", "fp32"):
        if want in have:
            return {want, "classic"}
    return {have[0], "classic"} if have else {"classic"}


def plot(r: dict, path: Path, backend: str = "auto") -> str:
    """Latency (log x) vs quality per task → PNG. Returns the backend used."""
    tasks = [t for t in ("decompose", "render", "relight") if any(x["task"] == t for x in r["ladder"])]
    if backend in ("auto", "matplotlib"):
        try:
            import matplotlib

            # colour-science puts a MagicMock in sys.modules["matplotlib"] when it is missing
            if not isinstance(getattr(matplotlib, "__version__", None), str):
                raise ImportError("matplotlib is a stand-in module")
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            if backend == "matplotlib":
                raise DiffrenError("diffren bench: --plot matplotlib: matplotlib is not installed") from None
        else:
            fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(5 * max(1, len(tasks)), 4), squeeze=False)
            for ax, task in zip(axes[0], tasks):
                key, label = _quality_key(task)
                colors = _series_colors(r["ladder"])
                lines: dict = {}  # one line per (precision, sampler, resolution) through its step counts
                for x in r["ladder"]:
                    if x["task"] == task and np.isfinite(x.get(key, np.nan)):
                        lines.setdefault((x["precision"], x["sampler"], x["resolution"]), []).append(x)
                for (prec, _, _), xs in lines.items():
                    if len(xs) > 1:
                        xs = sorted(xs, key=lambda x: x["steps"])
                        ax.plot([x["seconds"] for x in xs], [x[key] for x in xs], lw=0.6, alpha=0.5,
                                color=np.array(colors[prec]) / 255)
                named = _annotated_series(r["ladder"])
                for x in r["ladder"]:
                    if x["task"] != task or not np.isfinite(x.get(key, np.nan)):
                        continue
                    c = np.array(colors[x["precision"]]) / 255
                    ax.scatter(x["seconds"], x[key], color=c, marker=_MARKERS.get(x["sampler"], "o"))
                    if x["precision"] in named:  # labels on one series (and the classic rows) only: legible
                        ax.annotate(f"{x['sampler']}{x['steps'] or ''}", (x["seconds"], x[key]),
                                    fontsize=6, xytext=(3, 3), textcoords="offset points")
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(plt.NullFormatter())  # no overlapping minor tick labels
                ax.set_xlabel("seconds per clip (log); labels: " + " / ".join(sorted(named - {"classic"})))
                ax.set_ylabel(label)
                ax.set_title(task)
                ax.grid(alpha=0.3)
            handles = [plt.Line2D([], [], color=np.array(c) / 255, marker="o", ls="", label=p)
                       for p, c in _series_colors(r["ladder"]).items()]
            fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=8)
            fig.tight_layout(rect=(0, 0.06 * -(-len(handles) // 6), 1, 1))
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
            fig.savefig(tmp, dpi=110)
            plt.close(fig)
            os.replace(tmp, path)
            return "matplotlib"
    _plot_cv2(r, tasks, path)
    return "cv2"


def _plot_cv2(r, tasks, path: Path) -> None:
    import cv2

    from runtime.formats import atomic_write_bytes

    W, H, m = 420, 340, 50
    canvas = np.full((H, W * max(1, len(tasks)), 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for k, task in enumerate(tasks):
        key, label = _quality_key(task)
        pts = [x for x in r["ladder"] if x["task"] == task and np.isfinite(x.get(key, np.nan)) and x["seconds"] > 0]
        x0 = k * W
        cv2.rectangle(canvas, (x0 + m, 20), (x0 + W - 15, H - m), (0, 0, 0), 1)
        cv2.putText(canvas, task, (x0 + W // 2 - 30, 15), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, "seconds per clip (log)", (x0 + m + 60, H - 12), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, label, (x0 + 2, 32), font, 0.33, (0, 0, 0), 1, cv2.LINE_AA)
        if not pts:
            continue
        lx = np.log10([p["seconds"] for p in pts])
        ys = np.array([p[key] for p in pts])
        xlo, xhi = lx.min() - 0.1, lx.max() + 0.1
        ylo, yhi = ys.min() - 0.5, ys.max() + 0.5
        for t, v in ((xlo, 10 ** xlo), (xhi, 10 ** xhi)):
            px = int(x0 + m + (t - xlo) / (xhi - xlo) * (W - m - 15))
            cv2.putText(canvas, f"{v:.3g}", (px - 10, H - m + 14), font, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
        for v in (ylo, yhi):
            py = int(H - m - (v - ylo) / (yhi - ylo) * (H - m - 20))
            cv2.putText(canvas, f"{v:.1f}", (x0 + 8, py + 4), font, 0.3, (0, 0, 0), 1, cv2.LINE_AA)
        for p, xv, yv in zip(pts, lx, ys):
            px = int(x0 + m + (xv - xlo) / (xhi - xlo) * (W - m - 15))
            py = int(H - m - (yv - ylo) / (yhi - ylo) * (H - m - 20))
            rgb = _series_colors(r["ladder"])[p["precision"]]
            cv2.circle(canvas, (px, py), 4, rgb[::-1], -1, cv2.LINE_AA)
            cv2.putText(canvas, f"{p['sampler'][:5]}{p['steps'] or ''}", (px + 5, py - 4), font, 0.28, (60, 60, 60), 1,
                        cv2.LINE_AA)
    y = H - 28
    for i, (p, c) in enumerate(_series_colors(r["ladder"]).items()):
        cv2.circle(canvas, (10 + 80 * i, y), 4, c[::-1], -1)
        cv2.putText(canvas, p, (18 + 80 * i, y + 4), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", canvas)
    if not ok:
        raise DiffrenError(f"{path}: could not encode the plot")
    atomic_write_bytes(path, buf.tobytes())


# --------------------------------------------------------------------------- entry point


def run_bench(a) -> dict:
    from runtime.bundle import PRECISIONS, load_bundle
    from runtime.evaluate import PROTOCOL
    from runtime.formats import atomic_write_bytes

    t_start = time.perf_counter()
    out = Path(a.out)
    split = Path(a.split)
    if not split.is_dir():
        raise DiffrenError(f"diffren bench: {split}: not a directory")
    threads = a.threads or os.cpu_count() or 1
    base = load_bundle(a.bundle, threads=threads)
    bundle_dir = base.path
    have = ["fp32"] + [p for p in PRECISIONS[1:]
                       if any(p in (g.get("variants") or {}) for g in base.manifest["graphs"].values())]
    precisions = a.precisions or have
    bad = [p for p in precisions if p not in PRECISIONS]
    if bad:
        raise DiffrenError(f"diffren bench: unknown precision '{bad[0]}'; choose from {', '.join(PRECISIONS)}")
    from runtime.pipeline import VAE_CHOICES

    vaes = a.vaes or [v for v, gs in VAE_CHOICES.items() if all(base.has_graph(g) for g in gs)
                      and (not a.quick or v != "tiny-decoder")]
    bad = [v for v in vaes if v not in VAE_CHOICES]
    if bad:
        raise DiffrenError(f"diffren bench: unknown VAE '{bad[0]}'; choose from {', '.join(VAE_CHOICES)}")
    from runtime.openvino_engine import ENGINES

    engines, notes_pre = a.engines, []
    if engines is None:
        engines = ["onnxruntime"]
        if not a.no_openvino and not a.quick:
            try:
                import openvino

                engines.append("openvino")
                if "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
                    engines.append("openvino-bf16")
            except ImportError:
                notes_pre.append("ladder: OpenVINO not installed, onnxruntime rows only")
    bad = [e for e in engines if e not in ENGINES]
    if bad:
        raise DiffrenError(f"diffren bench: unknown engine '{bad[0]}'; choose from {', '.join(ENGINES)}")
    tasks = a.tasks or ["decompose", "render", "relight"]
    if any(t not in ("decompose", "render", "relight") for t in tasks):
        raise DiffrenError(f"diffren bench: --tasks takes decompose,render,relight, got {','.join(tasks)}")
    from runtime.edm import SAMPLERS

    samplers = a.samplers or (["euler"] if a.quick else ["euler", "heun", "dpmpp_2m"])
    if any(s not in SAMPLERS for s in samplers):
        raise DiffrenError(f"diffren bench: samplers are {', '.join(sorted(SAMPLERS))}")
    steps_list = a.steps or ([1, 2] if a.quick else [1, 4, 15])
    if any(n < 1 for n in steps_list):
        raise DiffrenError("diffren bench: steps must be ≥ 1")
    frames = a.frames or (2 if a.quick else None)
    max_clips = 1 if a.quick and a.max_clips is None else a.max_clips
    paths = _clips(split, max_clips)
    resolutions = a.resolutions or ([64] if a.quick else [None])
    repeats = a.repeats or (3 if a.quick else 10)

    rss, notes = {}, notes_pre
    cases = {}
    for res in resolutions:
        cs = _load_cases(paths, frames, res)
        cases[res or cs[0]["bufs"]["rgb"].shape[1]] = cs
    rss["loading clips"] = _rss_mb()
    summary, per_clip, ladder_notes, cold = run_ladder(bundle_dir, cases, tasks, samplers, steps_list, precisions, threads,
                                                 a.seed, classic=not a.no_classic, log=lambda *x: None, vaes=vaes,
                                                 engines=engines)
    notes += ladder_notes
    rss["ladder"] = _rss_mb()
    first_case = next(iter(cases.values()))[0]
    targets = bench_targets(bundle_dir, first_case, threads, 2 if a.quick else 5, engines, log=lambda *x: None)
    rss["targets"] = _rss_mb()
    first = next(iter(cases.values()))[0]
    feeds = record_step_feeds(bundle_dir, first, threads, a.seed)
    peak = gemm_peak(1024 if a.quick else 2048, threads, repeats=3 if a.quick else 5)
    rss["GEMM peak"] = _rss_mb()
    step = bench_step(bundle_dir, feeds, precisions, threads, repeats, not a.no_torch, not a.no_openvino,
                      log=lambda *x: None)
    rss["denoiser step (incl. torch / OpenVINO)"] = _rss_mb()
    vae_graphs = bench_vae_graphs(bundle_dir, first["bufs"]["rgb"], threads, repeats, peak.get("peak_gflops"))
    buffer_batch = bench_buffer_batch(bundle_dir, first["bufs"]["rgb"], threads, repeats, peak.get("peak_gflops"))
    try:
        step["profile"] = profile_ops(base.graph_file("forward_unet"), feeds, threads, runs=max(3, repeats // 2))
    except Exception as e:  # a profiler that cannot run here: the table is left out, said so
        notes.append(f"op profile skipped ({type(e).__name__}: {str(e)[:120]})")
    result = {
        "bundle": str(bundle_dir), "split": str(split), "clips": len(paths), "frames": frames, "threads": threads,
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.processor() or platform.system()}",
        "label": a.label, "protocol": PROTOCOL, "samplers": samplers, "steps": steps_list, "precisions": precisions,
        "vaes": vaes, "engines": engines,
        "resolutions": list(cases), "tasks": tasks, "ladder": summary, "per_clip": per_clip, "gemm_peak": peak,
        "step": step, "vae_graphs": vae_graphs, "buffer_batch": buffer_batch, "cold_start": cold, "targets": targets, "peak_rss_mb": rss, "notes": notes,
        "variant_errors": {g: {p: {k: v.get(k) for k in ("max_abs_err_vs_fp32", "rel_err_vs_fp32",
                                                          "rms_rel_err_vs_fp32")}
                               for p, v in (e.get("variants") or {}).items()}
                           for g, e in base.manifest["graphs"].items()},
    }
    out.mkdir(parents=True, exist_ok=True)
    result["plot_backend"] = plot(result, out / "bench.png", a.plot)
    result["seconds"] = time.perf_counter() - t_start
    atomic_write_bytes(out / "bench.json", json.dumps(result, indent=1, default=float).encode())
    atomic_write_bytes(out / "BENCH.md", to_markdown(result).encode())
    return result


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    r = run_bench(a)
    print(to_markdown(r))
    print(f"wrote {a.out}/BENCH.md, bench.json, bench.png ({r['seconds']:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
