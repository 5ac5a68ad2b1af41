"""The radiance hints' GGX pyramid (runtime/shading/hints.py PYRAMID_ROUGHNESS, _PYRAMID_RES) against the
classic split-sum (runtime/shading/classic.py render_splitsum): tone-mapped PSNR against the path-traced
frames of the hints' composite without depth (visibility 1), per clip, for the shipped pyramid and the
layouts named here, from the true G-buffers. The pyramid levels of hints.py were chosen from its output.

    python experiments/pyramid_levels.py /work/data/lowsun /work/data/eval
"""
from __future__ import annotations

import argparse

import numpy as np

import diffren.runtime.shading.hints as hints
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import image_scores, list_clips
from diffren.runtime.geometry import camera_fovs, camera_matrices, env_rotations
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.shading.classic import render_splitsum

LAYOUTS = {
    "shipped": (hints.PYRAMID_ROUGHNESS, hints._PYRAMID_RES),
    "6 levels, 16-high sources": ((0.0, 0.2, 0.4, 0.6, 0.8, 1.0),
                                  ((64, 64), (32, 32), (16, 32), (16, 16), (16, 16), (16, 16))),
    "6 levels, 32-high sources": ((0.0, 0.2, 0.4, 0.6, 0.8, 1.0),
                                  ((64, 64), (32, 32), (16, 32), (16, 32), (16, 32), (16, 32))),
    "classic's 9 levels": ((0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0),
                           ((64, 64), (32, 32), (32, 32), (16, 32), (16, 32), (16, 32), (16, 32), (16, 32),
                            (16, 32))),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("splits", nargs="+")
    a = ap.parse_args()
    print(f"CPU {isa_summary()}")
    for split in a.splits:
        res: dict[str, list] = {k: [] for k in ("classic split-sum", *LAYOUTS)}
        for p in list_clips(split):
            c = read_clip(p)
            F = c.buffers["normal"].shape[0]
            gb = {b: c.buffers[b] for b in GBUFFERS}
            gt, alpha = c.buffers["rgb"], c.buffers["alpha"]
            res["classic split-sum"].append(
                image_scores(render_splitsum(gb, c.env, c.cameras, c.env_to_world, alpha), gt, alpha)["psnr"])
            no_depth = {k: v for k, v in gb.items() if k != "depth"}
            for name, (levels, sources) in LAYOUTS.items():
                hints.PYRAMID_ROUGHNESS, hints._PYRAMID_RES = levels, sources
                hints._CACHE.clear()
                h = hints.radiance_hints(no_depth, c.env, camera_matrices(c.cameras, F), camera_fovs(c.cameras, F),
                                         env_rotations(c.env_to_world, F), alpha)
                res[name].append(image_scores(h["composite"], gt, alpha)["psnr"])
            print(p.name, {k: round(v[-1], 2) for k, v in res.items()}, flush=True)
        print(f"\n{split}, {len(res['classic split-sum'])} clips\n\n| | mean PSNR dB | clips below classic |\n|---|---|---|")
        ref = np.asarray(res["classic split-sum"])
        for k, v in res.items():
            print(f"| {k} | {np.mean(v):.3f} | {int((np.asarray(v) < ref - 0.005).sum())} |")


if __name__ == "__main__":
    main()
