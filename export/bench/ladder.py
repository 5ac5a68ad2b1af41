"""The speed/accuracy ladder: every precision × VAE × engine × resolution × sampler × steps
(plus det. and the classic renderers) on every clip, and its mean over clips."""
from __future__ import annotations

import time

import numpy as np

from diffren.runtime.errors import DiffrenError

from .timing import _timed


def run_ladder(bundle_dir, cases, tasks, samplers, steps_list, precisions, threads, seed, classic=True, log=print,
               vaes=("full",), engines=("onnxruntime",)):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.shading.classic import render_splitsum, render_ssrt
    from diffren.runtime.diffusion.edm import NFE_PER_STEP
    from diffren.runtime.eval.evaluate import gbuffer_scores, image_scores
    from diffren.runtime.io.formats import GBUFFERS
    from diffren.runtime.pipelines.renderer import Renderer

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
