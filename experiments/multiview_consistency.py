"""The multi-view depth stage's cross-frame consistency check (runtime/stages/multiview.py
``geometric_consistency``): how many other frames must confirm a pixel's point, and within what relative
depth, against the fraction of pixels that keep a confident hint and their depth error — the trade the
default (``MultiViewConfig.consistent_views`` / ``consistency_rel``) was chosen from, on a tuning split.

Per configuration, over the split's moving-camera clips with the clip's cameras: the covered pixels with a
confident hint (confidence ≥ ½) and their depth abs-rel after the best scale and shift per frame, and metric
(as runtime/eval/multiview_eval.py scores them; means over the clips that keep a hint), and the time.

    python experiments/multiview_consistency.py /work/data/v3_tune --out results/multiview_consistency.md
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

GRID = [(0, 0.0)] + [(v, r) for v in (1, 2, 3, 4, 5) for r in (0.01, 0.02, 0.03)]


def main() -> None:
    from diffren.runtime.cpu import isa_summary
    from diffren.runtime.eval.multiview_eval import known_scores, moving_camera, true_depth
    from diffren.runtime.io.formats import read_clip
    from diffren.runtime.stages.multiview import MultiViewConfig, MultiViewDepth

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("split")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    clips = [c for c in (read_clip(d) for d in sorted(Path(a.split).glob("clip_?????"))) if moving_camera(c)]
    default = MultiViewConfig()
    lines = [f"# Cross-frame consistency of the multi-view depth ({len(clips)} moving-camera clips of "
             f"{Path(a.split).name}), {time.strftime('%Y-%m-%d')}", "",
             f"`python experiments/multiview_consistency.py {a.split} --out {a.out}` (CPU {isa_summary()}; one "
             "thread). A pixel's fused depth is kept as confident where at least *views* other frames' own fused "
             "depth agrees with its point within *rel* (the confidence is scaled by the count over *views*); "
             "views 0: no check. Abs-rel over the covered pixels with a confident hint, means over the clips "
             "that keep one.", "",
             "| views | rel | pixels with a hint | abs-rel, per-frame scale + shift | abs-rel, metric | s per clip |",
             "|---|---|---|---|---|---|"]
    for views, rel in GRID:
        stage = MultiViewDepth(MultiViewConfig(consistent_views=views, consistency_rel=rel or 0.03))
        rows, t0 = [], time.perf_counter()
        for c in clips:
            h, _ = stage(c.buffers["rgb"], c.cameras)
            if h is None:
                continue
            k = known_scores(h, *true_depth(c))
            rows.append((k["hinted"], k["known_ss"], k["known_metric"]))
        r = np.array(rows, np.float64)
        mark = " (default)" if (views, rel or 0.03) == (default.consistent_views, default.consistency_rel) or \
            (views == 0 and default.consistent_views == 0) else ""
        lines.append(f"| {views}{mark} | {rel if views else '–'} | {100 * np.nanmean(r[:, 0]):.1f} % | "
                     f"{np.nanmean(r[:, 1]):.4f} | {np.nanmean(r[:, 2]):.4f} | {(time.perf_counter() - t0) / len(clips):.2f} |")
        print(lines[-1], flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
