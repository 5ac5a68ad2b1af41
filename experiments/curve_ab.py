"""Two campaign lines that share their start (a branch and the main line it was copied from), step by step:
their tuning rows at the steps both scored from ``--from`` on, as a table, and both learning curves in one
picture (train/curve_plot.py).

    python experiments/curve_ab.py --base "main line=/work/campaign/inverse/curve.jsonl" \
        --candidate "zoom 0.5=/work/branch3/curve.jsonl" --from 62000 --out results/inverse_campaign/zoom_ab.md

The rows are the campaign's own (the EMA weights on the tuning split); a held-out comparison of the two
lines' last weights is experiments/network_compare.py with experiments/paired_compare.py.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

#: (the row's section, figure, column title, format): "video" is every tuning clip, "floorless" those without a floor
COLUMNS = (("video", "normal_object_deg", "normals obj °", "{:.2f}"), ("video", "normal_all_deg", "normals all °", "{:.2f}"),
           ("floorless", "normal_object_deg", "floorless obj °", "{:.2f}"),
           ("video", "albedo_si_psnr", "albedo si dB", "{:.2f}"), ("video", "relight_psnr", "relight dB", "{:.2f}"),
           ("video", "metallic_rmse", "metal", "{:.3f}"), ("video", "roughness_rmse", "rough", "{:.3f}"))


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _named(spec: str) -> tuple[str, Path]:
    name, sep, path = spec.partition("=")
    if not sep:
        raise SystemExit(f"{spec!r}: expected NAME=CURVE.jsonl")
    return name, Path(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--base", required=True, metavar="NAME=CURVE.jsonl")
    p.add_argument("--candidate", required=True, metavar="NAME=CURVE.jsonl")
    p.add_argument("--from", dest="start", type=int, required=True, help="the first step of the table and picture")
    p.add_argument("--out", type=Path, required=True, help="Markdown file; the picture goes beside it (.png)")
    a = p.parse_args(argv)
    from diffren.train.curve_plot import PANELS, plot_curve

    (bn, bp), (cn, cp) = _named(a.base), _named(a.candidate)
    base = {r["step"]: r for r in _rows(bp) if r["step"] >= a.start}
    cand = {r["step"]: r for r in _rows(cp) if r["step"] >= a.start}
    steps = sorted(set(base) & set(cand))
    if not steps:
        raise SystemExit(f"{bp} and {cp} share no scored step from {a.start} on")
    lines = [f"# {cn} against {bn}, step by step ({time.strftime('%Y-%m-%d')})", "",
             f"`python experiments/curve_ab.py --base \"{a.base}\" --candidate \"{a.candidate}\" --from {a.start} "
             f"--out {a.out}`: the two lines' rows on the tuning split (EMA weights), at the steps both scored.", "",
             f"![both curves]({a.out.with_suffix('.png').name})", "",
             "| step | line | core-h | " + " | ".join(c for _, _, c, _ in COLUMNS) + " | promoted |",
             "|---|---|---|" + "---|" * len(COLUMNS) + "---|"]
    for s in steps:
        for name, r in ((bn, base[s]), (cn, cand[s])):
            cells = [f.format(r.get(sec, {}).get(k, float("nan"))) for sec, k, _, f in COLUMNS]
            lines.append(f"| {s} | {name} | {r['core_hours']:.2f} | " + " | ".join(cells) +
                         f" | {'yes' if r.get('promoted') else ''} |")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    plot_curve({bn: [base[s] for s in sorted(base)], cn: [cand[s] for s in sorted(cand)]}, a.out.with_suffix(".png"),
               title=f"{cn} against {bn}: tuning split, EMA weights", min_hours=min(base[s]["core_hours"] for s in steps),
               panels=PANELS[:1] + (("normal_all_deg", "all-pixel normals (deg)", True),) + PANELS[1:])
    a.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
