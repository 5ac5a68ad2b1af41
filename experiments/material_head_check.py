"""Score trained material heads (train/material_head.py) against the estimate they correct, per split.

    python experiments/material_head_check.py --ckpt C=/work/mh_C --cache held-out=/work/mcache_eval \
        --cache tuning=/work/mcache_tune --cache "training (every 23rd)=/work/mcache_train3::23" \
        --out results/stage12/material_head.md

Each cache is a ``diffren train material-cache`` directory (``::K``: every K-th clip). Per buffer, the mean
over clips of the RMSE on covered pixels (Table 3's aggregation), of the networks' estimate and of each head;
albedo as its sRGB code, with the PSNR.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from diffren.train.checkpoint import load_checkpoint
from diffren.train.train_material_head import evaluate, load_clip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", action="append", required=True, help="NAME=DIR holding material_head.*")
    ap.add_argument("--cache", action="append", required=True, help="SPLIT=DIR[::K]")
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    heads = []
    for spec in a.ckpt:
        name, d = spec.split("=", 1)
        model, _, extra = load_checkpoint(d, "material_head")
        heads.append((name, model, extra))
    rows, record = [], {}
    for spec in a.cache:
        split, d = spec.split("=", 1)
        d, _, every = d.partition("::")
        files = sorted(Path(d).glob("clip_*.npz"))[::int(every or 1)]
        clips = [load_clip(f) for f in files]
        for name, model, extra in heads:
            r = evaluate(model, clips)
            record[f"{split}/{name}"] = r
            albedo = (f"{r['albedo_estimate_psnr']:.2f} → {r['albedo_head_psnr']:.2f}" if "albedo_head_psnr" in r
                      else "(not re-estimated)")
            rows.append(f"| {split} ({len(clips)}) | {name} ({extra.get('step')} steps) | {albedo} | "
                        f"{r['roughness_estimate_rmse']:.4f} → {r['roughness_head_rmse']:.4f} | "
                        f"{r['metallic_estimate_rmse']:.4f} → {r['metallic_head_rmse']:.4f} |")
    text = ("Material head against the estimate it corrects (`experiments/material_head_check.py`); per buffer the "
            "mean over clips of the RMSE on covered pixels, estimate → head.\n\n"
            "| split (clips) | head | albedo PSNR (sRGB) ↑ | roughness RMSE ↓ | metallic RMSE ↓ |\n|---|---|---|---|---|\n"
            + "\n".join(rows) + "\n")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    out.with_suffix(".json").write_text(json.dumps(record, indent=1))
    print(text)


if __name__ == "__main__":
    main()
