"""Which working resolution a clip directory larger than the models' training size should be decomposed at
(``--work-res``; runtime/cli.py ``_work_short_side``): each clip of a split run through ``diffren decompose``
as given (``native``) and at the bundle's training size (the frames resized down, the buffers brought back
up by the default joint bilateral upsampling), scored against the clip's own ground truth with Table 3's
protocol (runtime/evaluate.py ``gbuffer_scores``), and timed.

    python experiments/work_res_check.py SPLIT [SPLIT …] [--bundle DIR] [--max-clips N] [--out results/stage14/work_res.md]
        [--relight]   # also `diffren relight CLIP --env TWIN/env.exr` against each clip's relit twin (Table 2's protocol)

Splits at other resolutions come from the same seeds as the held-out split, e.g.
``diffren synth --out /work/data/eval256 --clips 12 --seed 900000 --kind mixed --res 256 --frames 8 --spp 64``.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from diffren.runtime import cli
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import gbuffer_scores, image_scores, list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip

KEYS = (("albedo_psnr", "albedo PSNR", "{:.2f}"), ("albedo_si_psnr", "si-PSNR", "{:.2f}"),
        ("normal_angular_deg", "normals °", "{:.2f}"), ("roughness_rmse", "roughness", "{:.3f}"),
        ("metallic_rmse", "metallic", "{:.3f}"), ("depth_si_rmse", "depth si-RMSE", "{:.3f}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("splits", nargs="+")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--relight", action="store_true")
    a = ap.parse_args()
    bundle = load_bundle(a.bundle)
    train = int(min(bundle.manifest.get("train_resolution") or (128, 128)))
    extra = ["--bundle", str(bundle.path)]
    lines = [f"`diffren decompose CLIP --work-res native|{train}` (det., the clip's coverage and cameras from clip.json), "
             f"scored against the clip's ground truth; CPU {isa_summary()}; s / clip: median wall time of the command.", "",
             "| split (clips, size) | work-res | " + " | ".join(k[1] for k in KEYS) + " | s / clip |"
             + (" relit PSNR / SSIM |" if a.relight else ""),
             "|---|---|" + "---|" * (len(KEYS) + 1 + int(a.relight))]
    with tempfile.TemporaryDirectory() as tmp:
        for split in a.splits:
            clips = list_clips(split)[: a.max_clips or None]
            size = None
            for wr in ("native", str(train)):
                scores, secs, relit = [], [], []
                for d in clips:
                    c = read_clip(d, load_env=False)
                    size = f"{c.width}×{c.height}"
                    out = Path(tmp) / f"{Path(split).name}_{wr}_{d.name}"
                    t0 = time.perf_counter()
                    rc = cli.main(["decompose", str(d), "--out", str(out), "--work-res", wr, "--preview", "none", *extra])
                    secs.append(time.perf_counter() - t0)
                    if rc != 0:
                        raise SystemExit(f"decompose {d} --work-res {wr} failed ({rc})")
                    e = read_clip(out, load_env=False)
                    gt = {b: c.buffers[b] for b in GBUFFERS}
                    s = gbuffer_scores({b: e.buffers[b] for b in GBUFFERS}, gt, c.buffers["alpha"])
                    scores.append([s[k[0]] for k in KEYS])
                    twin = d.with_name(d.name + ".relit")
                    if a.relight and twin.is_dir():
                        ro = Path(tmp) / f"{Path(split).name}_{wr}_{d.name}_relit"
                        if cli.main(["relight", str(d), "--env", str(twin / "env.exr"), "--out", str(ro), "--work-res", wr,
                                     "--preview", "none", *extra]) != 0:
                            raise SystemExit(f"relight {d} --work-res {wr} failed")
                        t = read_clip(twin, load_env=False)
                        sc = image_scores(read_clip(ro, load_env=False).buffers["rgb"], t.buffers["rgb"], t.buffers["alpha"])
                        relit.append([sc["psnr"], sc["ssim"]])
                    print(d.name, wr, [round(x, 3) for x in scores[-1]], relit[-1:] , flush=True)
                m = np.nanmean(scores, 0)
                lines.append(f"| `{split}` ({len(clips)}, {size}) | {wr} | "
                             + " | ".join(k[2].format(x) for k, x in zip(KEYS, m)) + f" | {np.median(secs):.2f} |"
                             + (" {:.2f} / {:.3f} |".format(*np.mean(relit, 0)) if relit else (" — |" if a.relight else "")))
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
