"""The default decomposition's time against an earlier commit's, measured in one run, interleaved.

    git archive 5682fc2 | tar -x -C /tmp/old && mkdir -p /tmp/oldpkg && ln -sfn /tmp/old /tmp/oldpkg/diffren
    python experiments/decompose_timing.py --old /tmp/oldpkg --old-name 5682fc2 --threads 2 --rounds 3 \
        --out results/decompose_timing.md [--new-args "--temporal flow"]

Each round runs ``diffren decompose CLIP --out TMP --preview none --threads N`` once with the earlier tree
(``PYTHONPATH=OLD``, its own shipped bundle) and once with this checkout, as a user runs it (start-up and
bundle load included: wall seconds of the process); the table gives the median of the rounds and the
ratio. The clip: the shipped sample clip (8 frames, 128², moving camera).
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from diffren.runtime.cpu import isa_summary

HERE = Path(__file__).resolve().parents[1]
CLIP = HERE / "runtime" / "assets" / "sample_clip"


def run_once(pythonpath: str | None, args: list[str], threads: int) -> float:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "diffren.runtime.cli", "decompose", str(CLIP), "--out", f"{tmp}/out",
               "--preview", "none", "--threads", str(threads), *args]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tmp)
        dt = time.perf_counter() - t0
        if r.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr[-2000:]}")
    return dt


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--old", required=True, help="PYTHONPATH holding the earlier tree as the package diffren")
    p.add_argument("--old-name", default="old")
    p.add_argument("--new-args", default="", help="extra decompose arguments for this checkout")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    new_args = shlex.split(a.new_args)
    old_t, new_t = [], []
    for k in range(a.rounds):
        old_t.append(run_once(a.old, [], a.threads))
        new_t.append(run_once(None, new_args, a.threads))
        print(f"round {k + 1}: {a.old_name} {old_t[-1]:.2f} s, this checkout {new_t[-1]:.2f} s", flush=True)
    mo, mn = float(np.median(old_t)), float(np.median(new_t))
    lines = [f"# The default decomposition's time ({time.strftime('%Y-%m-%d')})", "",
             f"`python experiments/decompose_timing.py --old {a.old} --old-name {a.old_name} --threads {a.threads} "
             f"--rounds {a.rounds} --out {a.out}" + (f" --new-args {shlex.quote(a.new_args)}" if a.new_args else "")
             + f"`: `diffren decompose` of the sample clip (8 frames, 128²) as a process, start-up and bundle load "
             f"included, {a.threads} threads, interleaved; CPU: {isa_summary()}.", "",
             "| tree | arguments | median s | rounds (s) |", "|---|---|---|---|",
             f"| {a.old_name} | (defaults) | {mo:.2f} | {', '.join(f'{t:.2f}' for t in old_t)} |",
             f"| this checkout | {a.new_args or '(defaults)'} | {mn:.2f} | {', '.join(f'{t:.2f}' for t in new_t)} |",
             "", f"Ratio: **{mn / mo:.2f}×**."]
    a.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
