"""BENCH.md: the result dict as Markdown tables."""
from __future__ import annotations

import numpy as np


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
