"""A candidate bundle against the shipped one, clip by clip: for each run the two estimator_compare JSON files
share (the same split and options), the mean per-clip difference of each figure and its standard error, and
whether the candidate is better or worse by more than two standard errors (else: not told apart by these clips).

    python experiments/paired_compare.py --base SHIPPED.json --candidate CANDIDATE.json --out FILE.md

Both files come from ``python experiments/estimator_compare.py ... --out X.md`` (X.json beside it), which keeps
each run's figures clip by clip (train/inverse_campaign.py score_shipped, SHIP_KEYS).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

#: Figure → (its label, whether higher is better).
FIGURES = {"normal_object_deg": ("object normals °", False), "normal_all_deg": ("all normals °", False),
           "albedo_si_psnr": ("albedo si-PSNR dB", True), "relight_psnr": ("relight dB", True),
           "metallic_rmse": ("metallic RMSE", False), "roughness_rmse": ("roughness RMSE", False),
           "depth_absrel_ss": ("depth abs-rel", False)}
#: Differences beyond this many standard errors count as told apart.
Z = 2.0


def paired(base: dict, cand: dict, key: str) -> tuple[float, float, int]:
    """(mean of candidate − base over the clips both scored, its standard error, the number of clips)."""
    b, c = base["per_clip"], cand["per_clip"]
    if b["names"] != c["names"]:
        raise SystemExit("the two runs scored different clips")
    d = np.asarray(c[key], np.float64) - np.asarray(b[key], np.float64)
    d = d[np.isfinite(d)]
    se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
    return float(d.mean()) if d.size else float("nan"), se, int(d.size)


def verdict(mean: float, se: float, higher_better: bool) -> str:
    if not np.isfinite(se) or abs(mean) <= Z * se:
        return "–"
    return "better" if (mean > 0) == higher_better else "worse"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--base", type=Path, required=True)
    p.add_argument("--candidate", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    base, cand = json.loads(a.base.read_text()), json.loads(a.candidate.read_text())
    runs = [s for s in cand if s in base and "per_clip" in base[s] and "per_clip" in cand[s]]
    if not runs:
        raise SystemExit(f"{a.base} and {a.candidate} share no run with per-clip figures")
    lines = [f"# A candidate against a base, clip by clip ({time.strftime('%Y-%m-%d')})", "",
             f"`python experiments/paired_compare.py --base {a.base} --candidate {a.candidate} --out {a.out}`. Each "
             f"cell: the candidate's mean per-clip difference (candidate − base) ± its standard error; "
             f"better / worse: by more than {Z:g} standard errors; –: these clips do not tell the two apart.", "",
             "| run | clips | " + " | ".join(lab for lab, _ in FIGURES.values()) + " |",
             "|---|---|" + "---|" * len(FIGURES)]
    for s in runs:
        cells, n = [], 0
        for k, (_, hb) in FIGURES.items():
            if k not in base[s]["per_clip"] or k not in cand[s]["per_clip"]:
                cells.append("n/a")
                continue
            m, se, n = paired(base[s], cand[s], k)
            cells.append(f"{m:+.3f} ± {se:.3f} {verdict(m, se, hb)}")
        lines.append(f"| {s} | {n} | " + " | ".join(cells) + " |")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
