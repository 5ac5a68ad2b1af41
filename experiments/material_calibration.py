"""Can a calibration rescue the full-resolution network's roughness and metallic? The campaign's promoted EMA
weights (torch) on a tuning split and a held-out split, covered pixels: a reliability table of the metallic
probability (the truth's mean per band of the prediction); Platt scaling sigmoid(a·logit + b) of the metallic
and an affine map of the roughness logit, each fitted on the tuning split (grid search for the Table 3
aggregation: the mean over clips of the per-clip RMSE) and applied to the held-out split; against 0, the
tuning split's mean, and (roughness) the clip's own true mean. A calibration that goes to a constant says the
prediction carries no usable information under that metric.

    python experiments/material_calibration.py --state /work/campaign/inverse --tune /work/data/v3_tune \
        --heldout /work/data/v3_heldout --cache /work/mcal_cache --out results/material_calibration.md
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch


def predictions(net, split: Path, cache: Path) -> list[dict]:
    from diffren.runtime.pixel_inverse import OUT, network_inputs
    from diffren.train.inverse_campaign import ClipPool, targets

    pool = ClipPool(cache)
    pool.refresh(split, 10 ** 6)
    out = []
    for c in pool.clips:
        t = targets(c)
        x = torch.from_numpy(network_inputs(c["rgb"].astype(np.float32), c["fovs"]))
        with torch.no_grad():
            raw = net(x, x.shape[0]).numpy()
        cov = t["cov"]
        out.append({"mlogit": raw[:, OUT["metallic"].start][cov], "rlogit": raw[:, OUT["roughness"].start][cov],
                    "m": t["metallic"][..., 0][cov], "r": t["roughness"][..., 0][cov]})
    return out


def sig(x):
    return 1.0 / (1.0 + np.exp(-x))


def rmse(clips, fn, key) -> float:
    return float(np.mean([np.sqrt(np.mean((fn(c) - c[key]) ** 2)) for c in clips]))


def grid_fit(clips, key, logit, a_grid, b_grid):
    best = None
    for a in a_grid:
        for b in b_grid:
            v = rmse(clips, lambda c: sig(a * c[logit] + b), key)
            if best is None or v < best[0]:
                best = (v, float(a), float(b))
    return best


def main() -> None:
    from diffren.runtime.cpu import isa_summary
    from diffren.train.inverse_campaign import state_network

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--state", type=Path, required=True, help="the campaign's state directory (best/ is scored)")
    ap.add_argument("--tune", type=Path, required=True)
    ap.add_argument("--heldout", type=Path, required=True)
    ap.add_argument("--cache", type=Path, required=True, help="where the splits' clips are cached (train/inverse_campaign.py)")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    net, best = state_network(a.state, "best")
    step = best["step"]
    T = predictions(net, a.tune, a.cache / a.tune.name)
    Hd = predictions(net, a.heldout, a.cache / a.heldout.name)
    lines = [f"# Calibrating the network's roughness and metallic (step {step}, EMA), {time.strftime('%Y-%m-%d')}", "",
             f"`python experiments/material_calibration.py --state {a.state} --tune {a.tune} --heldout {a.heldout} "
             f"--cache {a.cache} --out {a.out}` (CPU {isa_summary()}). Covered pixels; RMSE is the mean over clips of the per-clip RMSE; "
             f"fits on {a.tune.name} ({len(T)} clips), applied to {a.heldout.name} ({len(Hd)} clips).", "",
             "Metallic reliability: the truth's mean per band of the predicted probability.", "",
             "| split | p < 0.05 | 0.05–0.2 | 0.2–0.5 | 0.5–0.8 | ≥ 0.8 |", "|---|---|---|---|---|---|"]
    bands = ((0, .05), (.05, .2), (.2, .5), (.5, .8), (.8, 1.01))
    for name, cl in ((a.tune.name, T), (a.heldout.name, Hd)):
        p = np.concatenate([sig(c["mlogit"]) for c in cl])
        m = np.concatenate([c["m"] for c in cl])
        cells = [f"{m[(p >= lo) & (p < hi)].mean():.3f} ({100 * ((p >= lo) & (p < hi)).mean():.0f} %)"
                 if ((p >= lo) & (p < hi)).any() else "–" for lo, hi in bands]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    pm = grid_fit(T, "m", "mlogit", np.linspace(0, 2, 41), np.linspace(-8, 2, 101))
    pr = grid_fit(T, "r", "rlogit", np.linspace(0, 2, 41), np.linspace(-3, 3, 61))
    gm = float(np.mean(np.concatenate([c["m"] for c in T])))
    gr = float(np.mean(np.concatenate([c["r"] for c in T])))
    lines += ["", f"Platt scaling fitted on {a.tune.name}: metallic a = {pm[1]:.2f}, b = {pm[2]:.2f}; roughness "
                  f"a = {pr[1]:.2f}, b = {pr[2]:.2f}.", "",
              "| split | metallic: network | calibrated | 0 | tuning mean | roughness: network | calibrated | "
              "tuning mean | clip's true mean |", "|---|---|---|---|---|---|---|---|---|"]
    for name, cl in ((a.tune.name, T), (a.heldout.name, Hd)):
        lines.append(
            f"| {name} | {rmse(cl, lambda c: sig(c['mlogit']), 'm'):.4f} | "
            f"{rmse(cl, lambda c: sig(pm[1] * c['mlogit'] + pm[2]), 'm'):.4f} | {rmse(cl, lambda c: 0 * c['m'], 'm'):.4f} | "
            f"{rmse(cl, lambda c: 0 * c['m'] + gm, 'm'):.4f} | {rmse(cl, lambda c: sig(c['rlogit']), 'r'):.4f} | "
            f"{rmse(cl, lambda c: sig(pr[1] * c['rlogit'] + pr[2]), 'r'):.4f} | {rmse(cl, lambda c: 0 * c['r'] + gr, 'r'):.4f} | "
            f"{rmse(cl, lambda c: 0 * c['r'] + c['r'].mean(), 'r'):.4f} |")
    text = "\n".join(lines) + "\n"
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
