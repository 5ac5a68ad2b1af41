"""The forward decoder fine-tuned on the v3 generator's scenes, interpolated with the shipped one it started from
(train/wise_ft.py, WiSE-FT): for each α, the trainer's held-out PSNR on guided caches of a v3 split and of a v2
split (train/train_guided_decoder.py ``evaluate``: the deployed path's latents and hints, tone-mapped), and how
much the relit frames of the photographs' pan change from frame to frame (runtime/eval/photos.py: 12 crops of
the astronaut moving 6 px a frame, `diffren relight` with the bundle's default estimator; the issue's bound 3 %).
α = 0 is the base decoder, α = 1 the fine-tune.

    python experiments/wise_ft_sweep.py --base /work/fwd/ckpt0 --tuned /work/fwd/ckpt_gd2 \
        --eval-cache v3=/work/fwd/gce_v3tune --eval-cache v2=/work/fwd/gce_v2eval --alphas 0,0.5,0.75,0.9,1 \
        --work /work/wise --out results/forward_wise_ft.md
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


NAME = "guided_decoder"


def pan_relit_change(bundle: Path, threads: int = 1) -> float:
    """The photographs' pan relit as runtime/eval/photos.py relights it; its frame-to-frame change."""
    from diffren.runtime.eval.photos import PAN_STEP, pan_change, relight_pan, write_pan

    with tempfile.TemporaryDirectory() as tmp:
        relit = relight_pan(write_pan(Path(tmp) / "pan"), Path(tmp) / "relit",
                            ["--bundle", str(bundle), "--threads", str(threads)])
        return pan_change(relit, PAN_STEP)


def main(argv=None) -> int:
    import torch

    from diffren.export.add_graph import add_graph
    from diffren.runtime.cpu import isa_summary
    from diffren.train.checkpoint import load_checkpoint
    from diffren.train.train_guided_decoder import evaluate
    from diffren.train.wise_ft import wise_ft

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", type=Path, required=True)
    ap.add_argument("--tuned", type=Path, required=True)
    ap.add_argument("--eval-cache", action="append", required=True, metavar="LABEL=CACHE")
    ap.add_argument("--alphas", default="0,0.5,0.75,0.9,1")
    ap.add_argument("--bundle", type=Path, default=None, help="the bundle the decoders are put into (default: shipped)")
    ap.add_argument("--work", type=Path, required=True, help="where the interpolated checkpoints and bundles go")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    from diffren.runtime.models.bundle import DEFAULT_BUNDLE

    bundle = a.bundle or DEFAULT_BUNDLE
    caches = [c.split("=", 1) for c in a.eval_cache]
    rows = []
    for alpha in [float(x) for x in a.alphas.split(",")]:
        ck = a.work / f"ckpt_a{alpha:g}"
        wise_ft(a.base, a.tuned, NAME, alpha, ck)
        model, _, _ = load_checkpoint(ck, NAME)
        psnr = {label: evaluate(model, sorted(Path(c).glob("clip_*.npz")))["guided"] for label, c in caches}
        b = a.work / f"bundle_a{alpha:g}"
        add_graph(bundle, ck, NAME, b, log=lambda *x: None)
        rows.append({"alpha": alpha, "psnr": psnr, "pan_relit_change": pan_relit_change(b)})
        print(json.dumps(rows[-1]), flush=True)
    labels = [label for label, _ in caches]
    lines = [f"# The v3 fine-tune of the forward decoder interpolated with its base ({time.strftime('%Y-%m-%d')})", "",
             f"`python experiments/wise_ft_sweep.py --base {a.base} --tuned {a.tuned} "
             + " ".join(f"--eval-cache {c}" for c in a.eval_cache) + f" --alphas {a.alphas} --work {a.work} --out {a.out}`"
             f" — CPU {isa_summary()}, one thread. θ(α) = (1 − α) θ_base + α θ_tuned (train/wise_ft.py). PSNR: the "
             "trainer's held-out report on each guided cache (the deployed path's latents, tone-mapped); pan: the "
             "relative frame-to-frame change of the photographs' relit pan (runtime/eval/photos.py; bound 3 %).", "",
             "| α | " + " | ".join(f"{label} PSNR dB" for label in labels) + " | pan relit change |",
             "|---|" + "---|" * (len(labels) + 1)]
    for r in rows:
        lines.append(f"| {r['alpha']:g} | " + " | ".join(f"{r['psnr'][label]:.2f}" for label in labels)
                     + f" | {100 * r['pan_relit_change']:.2f} % |")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text("\n".join(lines) + "\n")
    a.out.with_suffix(".json").write_text(json.dumps({"rows": rows, "date": time.strftime("%Y-%m-%d"),
                                                      "cpu": isa_summary()}, indent=1))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
