"""Where the pixel network's estimated coverage should count as covered: the coverage error (the share of
pixels whose covered / uncovered call differs from the truth) at each threshold, on tuning splits.

    python experiments/coverage_threshold.py /work/data/v3_tune /work/data/tune_v2 --bundle B \
        --out results/coverage_threshold.md [--set]

``--set`` writes the threshold of lowest mean error into B's manifest (the ``pixel_inverse`` entry's
``coverage_threshold``, which decompose reads: runtime/models/pixel_estimator.py coverage_threshold).

The splits: ``diffren synth --out /work/data/v3_tune --clips 40 --seed 710000 --kind v3 --relit`` and
``diffren synth --out /work/data/tune_v2 --clips 24 --seed 700000 --kind mixed --res 128 --frames 8 --spp 64``.
The network runs as decompose runs it (exposure-normalised frames, the clip's fields of view, no hint).
"""
from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def split_errors(split: Path, renderer, max_clips: int) -> np.ndarray:
    """[clips, thresholds + 1]: the coverage error at each threshold, and the uncovered share (the error
    of calling every pixel covered)."""
    from diffren.runtime.geometry import camera_fovs
    from diffren.runtime.io.formats import read_clip
    from diffren.runtime.models.pixel_estimator import PixelInverseEstimator

    est = PixelInverseEstimator(renderer.bundle)
    rows = []
    clips = sorted(p for p in split.iterdir() if p.is_dir() and not p.name.endswith(".relit"))[:max_clips]
    for d in clips:
        c = read_clip(d)
        rgb = c.buffers["rgb"]
        k = renderer.decomposer.exposure_factor(rgb)
        a = est(rgb * np.float32(k), camera_fovs(c.cameras, len(rgb)))["alpha"][..., 0]
        gt = c.buffers["alpha"][..., 0] > 0.5
        rows.append([float(np.mean((a > t) != gt)) for t in THRESHOLDS] + [float(1.0 - gt.mean())])
    return np.array(rows)


def main(argv=None) -> int:
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("splits", nargs="+", type=Path)
    p.add_argument("--bundle", default=None)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--max-clips", type=int, default=40)
    p.add_argument("--set", action="store_true",
                   help="write the threshold of lowest mean error into the bundle's manifest (needs --bundle)")
    a = p.parse_args(argv)
    if a.set and not a.bundle:
        p.error("--set writes into a bundle's manifest: name it with --bundle (the shipped one is set by the "
                "recipe that ships it)")
    r = Renderer(load_bundle(a.bundle, threads=1))
    res = {s.name: split_errors(s, r, a.max_clips) for s in a.splits}
    means = np.stack([e.mean(0) for e in res.values()])
    lines = [f"# The pixel network's coverage threshold ({time.strftime('%Y-%m-%d')})", "",
             f"`python experiments/coverage_threshold.py {' '.join(map(str, a.splits))}"
             + (f" --bundle {a.bundle}" if a.bundle else "") + f" --out {a.out}` ({platform.machine()}, the "
             "shipped bundle unless named). Coverage error: the share of pixels called covered where "
             "the truth is not, or the reverse; the last column is calling every pixel covered.", "",
             "| split | clips | " + " | ".join(f"> {t:g}" for t in THRESHOLDS) + " | all covered |",
             "|---|---|" + "---|" * (len(THRESHOLDS) + 1)]
    for (name, e), m in zip(res.items(), means):
        lines.append(f"| {name} | {len(e)} | " + " | ".join(f"{v:.3f}" for v in m) + " |")
    mm = means.mean(0)
    lines.append("| mean of the splits | | " + " | ".join(f"{v:.3f}" for v in mm) + " |")
    best = THRESHOLDS[int(np.argmin(mm[:-1]))]
    lines += ["", f"Lowest mean error at {best:g}."]
    if a.set:
        import json

        from diffren.runtime.models.pixel_estimator import PIXEL_INVERSE_GRAPH

        mpath = Path(a.bundle) / "manifest.json"
        m = json.loads(mpath.read_text())
        m["graphs"][PIXEL_INVERSE_GRAPH]["coverage_threshold"] = float(best)
        mpath.write_text(json.dumps(m, indent=1))
        lines[-1] += f" Written into {mpath} (graphs.pixel_inverse.coverage_threshold)."
    a.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
