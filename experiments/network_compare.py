"""Campaign networks on one split, clip by clip: each state's EMA weights (``DIR/last``, or ``DIR/best`` with
``@best``) scored as the campaign scores its tuning split (train/inverse_campaign.py ``evaluate``: no
post-stages, relighting against the path-traced twins), written as JSON that experiments/paired_compare.py
compares (the split is the run's name, the clips the same for every network).

    python experiments/network_compare.py --split /work/data/v3_heldout72 --net main=/work/campaign/inverse \
        --net zoom=/work/branch3 --out /tmp/nets      # → /tmp/nets/main.json, /tmp/nets/zoom.json
    python experiments/paired_compare.py --base /tmp/nets/main.json --candidate /tmp/nets/zoom.json --out F.md

Each ``--net NAME=DIR[@best]`` is scored in turn; run one process per network to use more cores.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--split", type=Path, required=True, help="clip directory with .relit twins")
    p.add_argument("--net", action="append", required=True, metavar="NAME=DIR[@best]")
    p.add_argument("--out", type=Path, required=True, help="directory for NAME.json")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cache", type=Path, default=Path("/tmp/diffren_network_compare"))
    a = p.parse_args(argv)
    import torch

    from diffren.train.inverse_campaign import ClipPool, RelightScorer, _mark_floors, evaluate, state_network

    torch.set_num_threads(a.threads)
    pool = ClipPool(a.cache / f"cache_{a.split.name}")
    pool.refresh(a.split, 10 ** 6)
    clips = _mark_floors(a.split, pool)
    relight = RelightScorer(a.split, threads=a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    for spec in a.net:
        name, _, where = spec.partition("=")
        d, _, which = where.partition("@")
        t0 = time.time()
        net, st = state_network(Path(d), which or "last")
        step = int(st["step"])
        with torch.no_grad():
            res = evaluate(net, clips, relight=relight)
        res.update(step=step, state=d, weights=which or "last", seconds=round(time.time() - t0, 1),
                   date=time.strftime("%Y-%m-%d %H:%M"))
        (a.out / f"{name}.json").write_text(json.dumps({a.split.name: res}, indent=1))
        v = res["video"]
        print(f"{name} (step {step}): normals obj {v['normal_object_deg']:.2f}°, albedo si {v['albedo_si_psnr']:.2f} dB, "
              f"relight {v.get('relight_psnr', float('nan')):.2f} dB, metal {v['metallic_rmse']:.3f}, "
              f"rough {v['roughness_rmse']:.3f} ({res['seconds']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
