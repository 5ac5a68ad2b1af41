"""The inverse estimators as `decompose` runs them, on synthetic splits: the campaign's metrics
(train/inverse_campaign.py ``score_shipped``: object-pixel normals, albedo si-PSNR, metallic and roughness
against their constants, depth, coverage, and relighting against the path-traced twins as `relight` runs).

    python experiments/estimator_compare.py --out results/inverse_estimators.md \
        --run latent:/work/data/v3_heldout:estimator=latent \
        --run pixel:/work/data/v3_heldout:estimator=pixel \
        --run latent:/work/data/eval:estimator=latent --run pixel:/work/data/eval:estimator=pixel

Each ``--run NAME:SPLIT[:key=value,…]`` decomposes every clip of SPLIT (det., the clip's cameras, the
default post-stages) with those DecomposeOptions and scores it; the JSON of each run goes beside the
Markdown; ``footage=1``: the clips as footage (8-bit frames, identity cameras; score_shipped ``footage``),
with ``poses=estimate`` the multi-view stages' poses estimated from the frames. The splits: v3 held-out ``diffren synth --out /work/data/v3_heldout --clips 24 --seed 910000
--kind v3 --relit``; v2 held-out ``diffren synth --out /work/data/eval --clips 16 --seed 900000 --kind mixed
--res 128 --frames 8 --spp 64 --relit``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

COLUMNS = (("normal_object_deg", "object normals °", "{:.1f}"), ("normal_all_deg", "all normals °", "{:.1f}"),
           ("albedo_si_psnr", "albedo si-PSNR dB", "{:.2f}"), ("metallic_rmse", "metallic (0)", "{:.3f}"),
           ("roughness_rmse", "roughness (mean)", "{:.3f}"), ("roughness_corr", "rough. corr", "{:.2f}"),
           ("depth_absrel_ss", "depth abs-rel", "{:.3f}"), ("coverage_error", "coverage error", "{:.3f}"),
           ("relight_psnr", "relight dB", "{:.2f}"))
BASELINE = {"metallic_rmse": "metallic_rmse_zero", "roughness_rmse": "roughness_rmse_mean"}


def score(split: Path, bundle: str | None, options: dict, threads: int = 1) -> dict:
    from diffren.train.inverse_campaign import ClipPool, _mark_floors, score_shipped

    opts = dict(options)
    estimator = opts.pop("estimator", "auto")
    footage = opts.pop("footage", "0") in ("1", "true", "yes")
    pool = ClipPool(Path("/tmp/diffren_estimator_compare") / f"cache_{split.name}")
    pool.refresh(split, 10 ** 6)
    return score_shipped(_mark_floors(split, pool), split, bundle=bundle, threads=threads, estimator=estimator,
                         footage=footage, **opts)


def _row(name: str, split: str, opts: str, sec: dict) -> str:
    cells = []
    for k, _, f in COLUMNS:
        v = f.format(sec.get(k, float("nan")))
        if k in BASELINE:
            v += f" ({sec.get(BASELINE[k], float('nan')):.3f})"
        cells.append(v)
    return f"| {split} | {name} | {opts or '–'} | " + " | ".join(cells) + " |"


def main(argv=None) -> int:
    from diffren.runtime.cpu import isa_summary

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", action="append", required=True, metavar="NAME:SPLIT[:key=value,...]")
    p.add_argument("--bundle", default=None)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    rows, floorless, out = [], [], {}
    for spec in a.run:
        name, split, *rest = spec.split(":")
        opts = dict(kv.split("=", 1) for kv in rest[0].split(",")) if rest and rest[0] else {}
        t0 = time.time()
        r = score(Path(split), a.bundle, opts)
        r["seconds"] = round(time.time() - t0, 1)
        out[spec] = dict(r, options=opts)  # the whole spec: two runs of one estimator on one split differ
        print(f"{name} {split} {opts}: {json.dumps(r['video'])}", flush=True)
        label = ",".join(f"{k}={v}" for k, v in opts.items() if k != "estimator")
        rows.append(_row(name, f"{Path(split).name} ({r['clips']})", label, r["video"]))
        if "floorless" in r:
            floorless.append(_row(name, Path(split).name, label, r["floorless"]))
    head = ("| split (clips) | estimator | options | " + " | ".join(c[1] for c in COLUMNS) + " |\n|---|---|---|"
            + "---|" * len(COLUMNS))
    md = [f"# The inverse estimators as decompose runs them ({time.strftime('%Y-%m-%d')})", "",
          f"`python experiments/estimator_compare.py --out {a.out} " + " ".join(f"--run {s}" for s in a.run)
          + (f" --bundle {a.bundle}" if a.bundle else "") + f"` — CPU {isa_summary()}, one thread. Det., the "
          "clip's cameras (the pixel network's multi-view hint and the level floor; footage=1: the frames through "
          "8 bits and the identity cameras, the camera stages off), the default post-stages; "
          "metallic and roughness RMSE with the constant that scores best in brackets (0, the clip's mean). "
          "Object normals leave out floor, walls, tables and backdrops.", "", head, *rows]
    if floorless:
        md += ["", "The clips without a floor:", "", head, *floorless]
    a.out.write_text("\n".join(md) + "\n")
    a.out.with_suffix(".json").write_text(json.dumps(out, indent=1))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
