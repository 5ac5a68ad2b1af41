"""What the albedo gain from the clip's own light (runtime/albedo_gain.py, ``--albedo-gain env``) does to the
default decomposition's albedo.

For every clip of a split: the det. decomposition with the clip's coverage and cameras (as
``diffren eval`` runs it), with ``albedo_gain="none"`` and ``"env"``, scored by Table 3's albedo metrics
(runtime/evaluate.py ``gbuffer_scores``: PSNR and si-PSNR of the sRGB code on surface pixels, the
grey-albedo chroma), with the fitted per-channel gains.

    python experiments/albedo_gain_check.py SPLIT [--max-clips N] [--one-gain] [--out results/stage13/albedo_gain_tune.md]

``--one-gain``: one gain for the three channels (``AlbedoGain(per_channel=False)``) instead of the default's
gain per channel. ``--picture PNG [--picture-clip DIR]``: a sheet of one clip (default: the split's first)
— input, true albedo, the estimate, with a gain per channel, with one gain — every second frame.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from diffren.runtime.stages.albedo_gain import AlbedoGain
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import gbuffer_scores, list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.pipelines.renderer import Renderer

KEYS = ("albedo_psnr", "albedo_si_psnr", "albedo_grey_chroma")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("split")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--one-gain", action="store_true")
    ap.add_argument("--picture", default=None)
    ap.add_argument("--picture-clip", default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    r = Renderer(load_bundle(a.bundle))
    stage = AlbedoGain(per_channel=not a.one_gain)
    rows = []
    for d in list_clips(a.split)[: a.max_clips or None]:
        c = read_clip(d)
        alpha = c.buffers["alpha"]
        gt = {b: c.buffers[b] for b in GBUFFERS}
        row = {"clip": d.name, "kind": str((c.meta.get("synth") or {}).get("kind", "?"))}
        est = r.decompose(c.buffers["rgb"], GBUFFERS, det=True, alpha=alpha, cameras=c.cameras)
        gained, row["gains"] = stage(est, c.buffers["rgb"], c.env, c.cameras, c.env_to_world, threads=r.bundle.threads)
        for mode, b in (("none", est), ("env", gained)):  # the gain is decompose's last stage
            s = gbuffer_scores(b, gt, alpha)
            row.update({f"{mode}_{k}": s.get(k, float("nan")) for k in KEYS})
        rows.append(row)
        print(row, flush=True)
    fmt = lambda g: "—" if g is None else f"{g:.2f}"  # noqa: E731
    lines = [f"Split `{a.split}`, {len(rows)} clips; det. decomposition with the clip's coverage and cameras, then "
             f"AlbedoGain(per_channel={not a.one_gain}); CPU "
             f"{isa_summary()}. Albedo as Table 3 scores it (sRGB code, surface pixels).", "",
             "| clip | kind | PSNR: as estimated | with the gain | si-PSNR: as estimated | with the gain | grey chroma: "
             "as estimated | with the gain | gains R / G / B |", "|---|---|---|---|---|---|---|---|---|"]
    for x in rows:
        lines.append(f"| {x['clip']} | {x['kind']} | " + " | ".join(
            f"{x[f'{m}_{k}']:.2f}" if k != "albedo_grey_chroma" else f"{x[f'{m}_{k}']:.3f}"
            for k in KEYS for m in ("none", "env")) + " | " + " / ".join(fmt(g) for g in x["gains"]) + " |")
    mean = {f"{m}_{k}": float(np.nanmean([x[f"{m}_{k}"] for x in rows])) for k in KEYS for m in ("none", "env")}
    lines.append("| **mean** | | " + " | ".join(
        f"**{mean[f'{m}_{k}']:.2f}**" if k != "albedo_grey_chroma" else f"**{mean[f'{m}_{k}']:.3f}**"
        for k in KEYS for m in ("none", "env")) + " | |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.picture:
        from diffren.runtime.outputs.preview import contact_sheet, write_png

        c = read_clip(a.picture_clip or list_clips(a.split)[0])
        est = r.decompose(c.buffers["rgb"], GBUFFERS, det=True, alpha=c.buffers["alpha"], cameras=c.cameras)
        sl = slice(0, None, 2)
        rows = [("input", "rgb", c.buffers["rgb"][sl]), ("albedo: truth", "albedo", c.buffers["albedo"][sl]),
                ("estimate", "albedo", est["albedo"][sl])]
        for name, pc in (("gain per channel", True), ("one gain", False)):
            out, g = AlbedoGain(per_channel=pc)(est, c.buffers["rgb"], c.env, c.cameras, c.env_to_world)
            rows.append((f"{name} ({' / '.join(fmt(x) for x in g)})", "albedo", out["albedo"][sl]))
        write_png(a.picture, contact_sheet(rows))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
