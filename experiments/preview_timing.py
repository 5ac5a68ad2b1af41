"""Wall time of `--quality preview` against the preview of an earlier revision, interleaved (issue 29:
the preview within 1.5x of its time before the visibility hint was rebuilt).

Loads ``runtime/shading/hints.py`` as it was at ``--base`` (default 2133ad8, the last revision with the
12-sample shared-set visibility) as a module of its own beside the installed one; every other module is
today's. For every clip of a split and every round, renders the clip's ground-truth G-buffers with
both, one right after the other (the order alternating by round), so that load on the machine hits
both alike. Reports the median seconds per clip of each and the median of the per-(clip, round)
ratios.

    python experiments/preview_timing.py /work/data/eval [--base REV] [--threads 2] [--rounds 3] [--out FILE]
"""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import list_clips
from diffren.runtime.geometry import camera_fovs, camera_matrices, env_rotations
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.shading import hints as new_hints

REPO = Path(__file__).resolve().parents[1]


def load_hints_at(rev: str):
    """``runtime/shading/hints.py`` at ``rev`` as a fresh module (its imports resolve to today's package)."""
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:runtime/shading/hints.py"], check=True,
                         capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / f"hints_{rev}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(f"diffren_hints_{rev}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def composite(mod, c, threads: int) -> np.ndarray:
    gb = {b: c.buffers[b] for b in (*GBUFFERS, "alpha") if c.buffers.get(b) is not None}
    F = gb["normal"].shape[0]
    h = mod.radiance_hints(gb, c.env, camera_matrices(c.cameras, F), camera_fovs(c.cameras, F),
                           env_rotations(c.env_to_world, F), gb.get("alpha"), threads=threads)
    return h["composite"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("split")
    ap.add_argument("--base", default="2133ad8")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    old = load_hints_at(a.base)
    clips = [read_clip(p) for p in list_clips(a.split)[: a.max_clips or None]]
    secs = {"base": [], "now": []}
    ratios = []
    for rnd in range(a.rounds + 1):  # round 0 warms the env-map caches and the LUTs, not counted
        for c in clips:
            t = {}
            for name in (("base", "now") if rnd % 2 else ("now", "base")):
                t0 = time.perf_counter()
                composite(old if name == "base" else new_hints, c, a.threads)
                t[name] = time.perf_counter() - t0
            if rnd:
                for k in t:
                    secs[k].append(t[k])
                ratios.append(t["now"] / t["base"])
    F, H, W = clips[0].buffers["normal"].shape[:3]
    lines = [
        f"# `--quality preview`: time against revision {a.base}", "",
        f"`python experiments/preview_timing.py {a.split} --base {a.base} --threads {a.threads} --rounds {a.rounds}`"
        f" ({date.today().isoformat()}; {len(clips)} clips of {F} frames at {H}x{W}; CPU: {isa_summary()}).", "",
        "| preview | median s / clip | ratio to the base (median of per-clip ratios) |", "|---|---|---|",
        f"| {a.base} (12 shared light samples) | {np.median(secs['base']):.3f} | 1.00 |",
        f"| now (two strata, per-pixel sets, denoise) | {np.median(secs['now']):.3f} | {np.median(ratios):.2f}x |", "",
    ]
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
