"""``diffren bench`` command line: the argument parser, :func:`run_bench` (every section in
order, the result dict, BENCH.md / bench.json / bench.png) and :func:`main`."""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from diffren.runtime.errors import DiffrenError

from .cases import _clips, _load_cases
from .feeds import record_step_feeds
from .graphs import bench_buffer_batch, bench_vae_graphs
from .ladder import run_ladder
from .op_profile import profile_ops
from .peak import gemm_peak
from .plots import plot
from .races import bench_targets
from .report import to_markdown
from .step import bench_step
from .timing import _rss_mb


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


def run_bench(a) -> dict:
    from diffren.runtime.models.bundle import PRECISIONS, load_bundle
    from diffren.runtime.eval.evaluate import PROTOCOL
    from diffren.runtime.io.formats import atomic_write_bytes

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
    from diffren.runtime.models.codec import VAE_CHOICES

    vaes = a.vaes or [v for v, gs in VAE_CHOICES.items() if all(base.has_graph(g) for g in gs)
                      and (not a.quick or v != "tiny-decoder")]
    bad = [v for v in vaes if v not in VAE_CHOICES]
    if bad:
        raise DiffrenError(f"diffren bench: unknown VAE '{bad[0]}'; choose from {', '.join(VAE_CHOICES)}")
    from diffren.runtime.models.openvino_engine import ENGINES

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
    from diffren.runtime.diffusion.edm import SAMPLERS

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
