"""Head-to-head races: settings timed interleaved on one clip (the ratios the README quotes)."""
from __future__ import annotations

import time

import numpy as np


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
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.eval.evaluate import gbuffer_scores, image_scores
    from diffren.runtime.io.formats import GBUFFERS
    from diffren.runtime.pipelines.renderer import Renderer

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
