"""What a better forward UNet could still buy the shipped renderer (issue 11 item 1: the UNet reading
the radiance hints' latents), measured as an upper bound, and what such a condition costs in time.

**Quality.** For every clip of a split, rendered from its ground-truth G-buffers under its own env
map, the shipped guided decoder (the `fast` tier's hints) decodes four latents:

* ``sampled`` — the forward UNet's latent, Euler × the `fast` tier's steps (what ships);
* ``15 steps`` — the same UNet sampled Euler × 15;
* ``oracle`` — the VAE latent of the path-traced frame itself (at the normalised exposure the
  networks see): what a *perfect* forward UNet would output, whatever it were conditioned on;
* ``zero`` — no latent at all: what the decoder makes of the hints and G-buffers alone.

PSNR is the eval's Table 1 metric (tone-mapped sRGB(x/(1+x)), surface pixels). ``oracle − sampled``
bounds what any change to the forward UNet (item 1 included) can gain through this decoder.

**Time** (``--rounds N``, N > 0; run it on a quiet machine). Interleaved per clip: the classic
`preview`, `fast` as shipped (the hints run on a worker thread beside the encoders and the
denoiser) and `fast` with the hints computed *before* the denoiser, the order a UNet condition on
them needs (``Render.conditions`` holding a condition that reads the hints and feeds nothing: the
least such a condition costs, before its own encoder and the UNet's wider input). Medians of the
per-(clip, round) ratios to `preview`; issue 11 bounds `fast` at 2×.

    python experiments/forward_latent_oracle.py /work/data/eval [--max-clips 16] [--rounds 3] \
        [--out results/stage13/forward_latent_oracle.md]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.encodings import tonemap
from diffren.runtime.eval.evaluate import list_clips
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.shading.hints import preview_render
from diffren.runtime.eval.metrics import psnr
from diffren.runtime.pipelines.renderer import Renderer, quality_preset


class HintsFirst:
    """A forward condition that reads the radiance hints (so :class:`runtime.render.Render` computes
    them before the denoiser) and adds no feed: the scheduling cost of conditioning on them."""

    def feeds(self, guide, pads, size) -> dict:
        assert guide.get("guide") is not None  # the hints were computed first
        return {}


def quality(r: Renderer, clips, tier) -> dict[str, list[float]]:
    res: dict[str, list[float]] = {"sampled": [], "15 steps": [], "oracle": [], "zero": []}
    for c in clips:
        gb = {b: c.buffers[b] for b in (*GBUFFERS, "alpha")}
        lat, prep = r.sample_latent(gb, c.env, c.cameras, c.env_to_world, steps=tier.steps, sampler=tier.sampler,
                                    seed=0, hints=True, hint_quality=tier.hints)
        lat15, _ = r.sample_latent(gb, c.env, c.cameras, c.env_to_world, steps=15, sampler="euler", seed=0, hints=False)
        oracle, _ = r.forward.codec.encode_rgb(c.buffers["rgb"] * np.float32(prep.k))
        mask, truth = c.buffers["alpha"][..., 0] > 0.5, tonemap(c.buffers["rgb"])
        for name, L in (("sampled", lat), ("15 steps", lat15), ("oracle", oracle[0]), ("zero", np.zeros_like(lat))):
            y = r.forward.decoder.decode(L, prep.pads, prep.size, prep.guide_all) / np.float32(prep.k)
            res[name].append(psnr(tonemap(y), truth, mask))
        print({k: round(v[-1], 2) for k, v in res.items()}, flush=True)
    return res


def timing(r: Renderer, clips, tier, rounds: int) -> dict[str, list[float]]:
    ratios: dict[str, list[float]] = {"fast": [], "fast, hints first": []}
    secs: dict[str, list[float]] = {"preview": [], "fast": [], "fast, hints first": []}
    for rnd in range(rounds + 1):  # round 0 warms the sessions and caches, not counted
        for c in clips:
            gb = {b: c.buffers[b] for b in (*GBUFFERS, "alpha")}
            t0 = time.perf_counter()
            preview_render(gb, c.env, c.cameras, c.env_to_world, threads=r.bundle.threads)
            tp = time.perf_counter() - t0
            for name, conds in (("fast", []), ("fast, hints first", [HintsFirst()])):
                r.forward.conditions = conds
                t0 = time.perf_counter()
                r.render(gb, c.env, c.cameras, c.env_to_world, tier.steps, tier.sampler, 0, hint_quality=tier.hints)
                tt = time.perf_counter() - t0
                if rnd:
                    secs[name].append(tt)
                    ratios[name].append(tt / tp)
            r.forward.conditions = []
            if rnd:
                secs["preview"].append(tp)
    return {"secs": secs, "ratios": ratios}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("split")
    ap.add_argument("--bundle", default=None)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--rounds", type=int, default=0, help="timing rounds (0: quality only)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    bundle = load_bundle(a.bundle, threads=a.threads)
    r = Renderer(bundle)
    tier = quality_preset("fast")
    clips = [read_clip(p) for p in list_clips(a.split)[: a.max_clips or None]]
    lines = [f"Split `{a.split}`, {len(clips)} clips, rendered from their true G-buffers under their own env maps; "
             f"`fast` tier (Euler × {tier.steps}, hints {tier.hints.lights} × {tier.hints.steps}); CPU {isa_summary()}, "
             f"{bundle.threads} thread(s).", ""]
    q = quality(r, clips, tier)
    lines += ["The shipped guided decoder on four latents (PSNR, dB, tone-mapped, surface pixels; mean over clips):", "",
              "| latent decoded | PSNR ↑ | vs sampled |", "|---|---|---|"]
    base = float(np.mean(q["sampled"]))
    for name, v in q.items():
        lines.append(f"| {name} | {np.mean(v):.2f} | {np.mean(v) - base:+.2f} |")
    lines += ["", f"Clips where the oracle latent beats the sampled one by > 0.1 dB: "
              f"{sum(o - s > 0.1 for o, s in zip(q['oracle'], q['sampled']))} of {len(clips)}."]
    if a.rounds:
        t = timing(r, clips, tier, a.rounds)
        lines += ["", f"Time, {a.rounds} rounds after a warm-up round, interleaved per clip:", "",
                  "| path | s / clip (median) | × preview (median of per-clip ratios) |", "|---|---|---|",
                  f"| preview | {np.median(t['secs']['preview']):.3f} | 1 |"]
        for name, v in t["ratios"].items():
            lines.append(f"| {name} | {np.median(t['secs'][name]):.3f} | {np.median(v):.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
