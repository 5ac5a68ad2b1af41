"""``python -m diffren.synth.bench``: synth throughput against spp and resolution.

Renders the same few scenes (``--scenes``, half 'objects', half 'scenes', ``--frames``
frames each) at every (resolution, spp) of the grid with every pass the dataset uses
(beauty path tracing + the two G-buffer passes at aov_spp = min(spp, 16); the fastest of
``--repeat`` runs), and prints and
writes (``--out``, default synth/BENCH.md) a Markdown table of seconds per frame and
8-frame clips per hour, with the machine, thread count and load average it ran under —
timings on a shared machine are upper bounds.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

DEFAULT_OUT = Path(__file__).with_name("BENCH.md")


def bench(res_list=(64, 128), spp_list=(8, 32, 64), scenes: int = 2, frames: int = 2, threads: int | None = None,
          seed: int = 12345, clip_frames: int = 8, repeat: int = 2) -> list[dict]:
    from .cli import clip_seed
    from .render import mitsuba, render_clip
    from .scene import make_scene

    mitsuba(threads)
    descs = [make_scene(clip_seed(seed, k), "objects" if k % 2 == 0 else "scenes", frames=frames, env_height=128)
             for k in range(scenes)]
    t0 = time.perf_counter()
    for d in descs:  # JIT warm-up (Dr.Jit compiles each new kernel once per process), not timed
        for res in res_list:
            render_clip(d, res=res, spp=1, aov_spp=1, threads=threads)
    warmup = time.perf_counter() - t0
    rows = []
    for res in res_list:
        for spp in spp_list:
            dt = float("inf")
            for _ in range(max(1, repeat)):  # the fastest repeat: least disturbed by other jobs
                t0 = time.perf_counter()
                for d in descs:
                    render_clip(d, res=res, spp=spp, threads=threads)
                dt = min(dt, time.perf_counter() - t0)
            spf = dt / (len(descs) * frames)
            rows.append({"res": res, "spp": spp, "aov_spp": min(spp, 16), "s_per_frame": spf,
                         "clips_per_hour": 3600.0 / (spf * clip_frames), "warmup_s": warmup})
    return rows


def table(rows: list[dict], clip_frames: int = 8) -> str:
    lines = ["| res | spp | aov spp | s / frame | clips / hour (%d frames) |" % clip_frames,
             "|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['res']} | {r['spp']} | {r['aov_spp']} | {r['s_per_frame']:.3f} | {r['clips_per_hour']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m diffren.synth.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--res", type=int, nargs="+", default=[64, 128])
    p.add_argument("--spp", type=int, nargs="+", default=[8, 32, 64])
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--frames", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="render threads (0 = all cores)")
    p.add_argument("--repeat", type=int, default=2, help="time each cell this many times, keep the fastest")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="Markdown file to write ('' = none)")
    a = p.parse_args(argv)
    from .render import mitsuba
    from .scene import SYNTH_VERSION

    threads = a.threads or None
    load0 = os.getloadavg()
    rows = bench(a.res, a.spp, a.scenes, a.frames, threads, repeat=a.repeat)
    load1 = os.getloadavg()
    mi = mitsuba()
    head = (f"synth v{SYNTH_VERSION} throughput — Mitsuba {mi.__version__} `{mi.variant()}`, "
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, render threads "
            f"{a.threads or 'all'}, {a.scenes} scenes × {a.frames} frames per cell (fastest of {a.repeat}), "
            f"load average {load0[0]:.1f} → {load1[0]:.1f} (other jobs running: times are upper bounds)")
    text = (f"{head}\n\n{table(rows)}\n\nSteady state after a JIT warm-up of {rows[0]['warmup_s']:.1f} s "
            f"(kernels compile once per process; a dataset run pays it once).\n")
    print(text)
    if a.out:
        Path(a.out).write_text(f"# synth benchmark\n\n`python -m diffren.synth.bench`, {time.strftime('%Y-%m-%d')}\n\n{text}")
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
