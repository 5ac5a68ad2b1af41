"""Per-graph tables: each VAE graph against one denoiser step, and the inverse denoiser with
one G-buffer per call vs the five as one batch."""
from __future__ import annotations

import time

import numpy as np

from .feeds import record_step_feeds
from .macs import count_macs
from .op_profile import profile_ops
from .timing import _time_calls


def bench_vae_graphs(bundle_dir, rgb: np.ndarray, threads: int, repeats: int, peak_gflops=None) -> dict:
    """Median time and FLOPs of one call of each VAE graph (full and tiny) on the clip's frames,
    as the pipeline feeds them (one batch of ``Renderer.batch`` frames, padded size)."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.encodings import rgb_encode
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.runtime.diffusion.windows import pad_frames

    bundle = load_bundle(bundle_dir, threads=threads)
    r = Renderer(bundle)
    x, _ = pad_frames(rgb_encode(rgb[: r.batch]), bundle.pad_multiple)
    img = np.ascontiguousarray(x.transpose(0, 3, 1, 2), np.float32)
    lat = np.asarray(bundle.run("vae_encoder", {"image": img})["latent"], np.float32)
    unet = None
    out = {"frames": int(img.shape[0]), "height": int(img.shape[2]), "width": int(img.shape[3]), "threads": threads,
           "repeats": max(1, repeats), "graphs": {}}
    from diffren.runtime.encodings import pack_gbuffer_latents
    from diffren.runtime.io.formats import GBUFFERS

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


def bench_buffer_batch(bundle_dir, rgb: np.ndarray, threads: int, repeats: int, peak_gflops=None) -> dict:
    """The inverse denoiser as decompose runs it: one buffer per call (B = 1) against all five
    G-buffers in one call (B = 5, the pipeline's default ``buffer_batch``): ms per buffer
    evaluation, GFLOP/s and % of the GEMM peak, for the sampled and the det. graph."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.io.formats import GBUFFERS

    rec = record_step_feeds(bundle_dir, {"bufs": {"rgb": rgb}, "env": None, "cams": None, "e2w": None},
                            threads, 0, decompose=True)
    bundle = load_bundle(bundle_dir, threads=threads)
    n = len(GBUFFERS)
    rng = np.random.default_rng(0)
    out = {"frames": int(rec["x"].shape[1]), "latent": list(rec["x"].shape[-2:]), "threads": threads, "rows": []}
    for graph in ("inverse_unet", "inverse_unet_det"):
        if not bundle.has_graph(graph):
            continue
        cond = rec["cond"]  # the RGB latent, as the sampled model reads it
        if graph == "inverse_unet_det" and bundle.det_pixel_channels:  # + the frames (runtime/guided.py)
            from diffren.runtime.pipelines.renderer import Renderer

            dec = Renderer(bundle).decomposer
            rgb_n = np.asarray(rgb, np.float32) * np.float32(dec.exposure_factor(rgb))
            cond = dec.condition(cond, rgb_n, det=True)
        feeds = {}
        for B in (1, n):
            feeds[B] = {"x": rng.standard_normal((B,) + rec["x"].shape[1:]).astype(np.float32),
                        "c_noise": np.full((B,), rec["c_noise"][0], np.float32),
                        "cond": np.repeat(cond, B, axis=0), "domain": np.arange(B, dtype=np.int64)}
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
