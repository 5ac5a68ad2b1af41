"""fp32 vs int8 on this CPU: quality and time of the default render and decompose on the sample clip.

    python experiments/int8_check.py [--bundle DIR] [--out results/int8.md] [--repeats 3]

Prints (and writes) one markdown table with the CPU's SIMD level (runtime/cpu.py), so every
figure says which ISA it came from. Times are medians of interleaved repeats of the pipeline
call (scoring untimed).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cli import SAMPLE_CLIP
from diffren.runtime.cpu import cpu_flags, isa_summary
from diffren.runtime.eval.evaluate import gbuffer_scores, image_scores
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.pipelines.renderer import Renderer


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--out", default="results/int8.md")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    clip = read_clip(SAMPLE_CLIP)
    rgb, alpha = clip.buffers["rgb"], clip.buffers["alpha"]
    gb = {b: clip.buffers[b] for b in GBUFFERS}
    rs = {p: Renderer(load_bundle(a.bundle, threads=a.threads, precision=p)) for p in ("fp32", "int8")}
    times = {(p, t): [] for p in rs for t in ("render", "decompose")}
    outs = {}
    for _ in range(a.repeats):  # interleaved rounds
        for p, r in rs.items():
            t0 = time.perf_counter()
            outs[(p, "render")] = r.render(dict(gb, alpha=alpha), clip.env, clip.cameras, clip.env_to_world, 4, "euler", 0)
            times[(p, "render")].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            outs[(p, "decompose")] = r.decompose(rgb, GBUFFERS, det=True, alpha=alpha)
            times[(p, "decompose")].append(time.perf_counter() - t0)
    rows = []
    for p in rs:
        ren = image_scores(outs[(p, "render")], rgb, alpha)
        dec = gbuffer_scores(outs[(p, "decompose")], gb, alpha)
        rows.append(f"| {p} | {ren['psnr']:.2f} dB | {np.median(times[(p, 'render')]):.3f} | "
                    f"{dec['normal_angular_deg']:.2f}° / {dec['albedo_psnr']:.2f} dB / {dec['roughness_rmse']:.3f} | "
                    f"{np.median(times[(p, 'decompose')]):.3f} |")
    vnni = "yes" if {"avx512_vnni", "avx_vnni", "amx_int8"} & set(cpu_flags()) else "no"
    md = "\n".join([
        f"CPU: {isa_summary()} (int8 dot-product instructions: {vnni}); {a.threads} threads; sample clip "
        f"(8 frames, 128²); medians of {a.repeats} interleaved rounds.", "",
        "| precision | render `fast` PSNR | s | decompose det. normals / albedo PSNR / roughness RMSE | s |",
        "|---|---|---|---|---|", *rows, ""])
    print(md)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(md)


if __name__ == "__main__":
    main()
