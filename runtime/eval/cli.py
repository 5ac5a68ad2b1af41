"""`diffren eval SPLIT --out DIR`: the paper's tables on a held-out split (runtime/evaluate.py)."""
from __future__ import annotations

import argparse
import json
import sys

from diffren.runtime.errors import DiffrenError
from diffren.runtime.models.openvino_engine import ENGINES


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise DiffrenError(f"diffren eval: {message}")


def main(argv: list[str]) -> int:
    p = _Parser(prog="diffren eval", description="Tables 1–3 of the paper (forward, relighting, inverse) on a split")
    p.add_argument("split", help="directory of eval clips (synth --relit writes the relighting targets)")
    p.add_argument("--out", required=True, help="directory for eval.json, eval.md and image grids")
    p.add_argument("--bundle", default=None, help="model bundle (default: the shipped one)")
    p.add_argument("--baselines-only", action="store_true", help="only split-sum and SSRT (no model)")
    p.add_argument("--steps", type=int, default=15)
    p.add_argument("--sampler", default="euler")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--no-image-variant", action="store_true", help="skip the per-frame (image) variants")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--engine", choices=list(ENGINES), default="onnxruntime",
                   help="what runs the graphs (default onnxruntime; OpenVINO needs the openvino package)")
    p.add_argument("--vae", default=None,
                   help="full, tiny-decoder or tiny (runtime/pipeline.py VAE_CHOICES; default: tiny when the bundle has it)")
    p.add_argument("--gbuffer-decoder", default=None, choices=["joint", "per-buffer", "guided"],
                   help="G-buffer decoding (runtime/decoders.py GBUFFER_DECODERS; default: guided, else joint, when "
                        "the bundle has it)")
    p.add_argument("--frame-decoder", default=None, choices=["guided", "vae"],
                   help="render's frame decoder (runtime/guided.py; default: guided when the bundle has it)")
    p.add_argument("--forward-ladder", action="store_true",
                   help="instead of Tables 1-3: the forward renderer's speed/accuracy ladder (runtime/forward_eval.py): "
                        "classic baselines, preview and every quality tier with each frame decoder, relighting, exposure")
    a = p.parse_args(argv)
    if a.forward_ladder:
        from diffren.runtime.models.bundle import load_bundle
        from diffren.runtime.eval.forward_eval import forward_ladder, to_markdown as ladder_md
        from diffren.runtime.models.frame_decoders import GUIDED_GRAPH
        from diffren.runtime.pipelines.renderer import Renderer

        bundle = load_bundle(a.bundle, threads=a.threads, engine=a.engine)

        def make(dec):
            if dec == "guided" and not bundle.has_graph(GUIDED_GRAPH):
                return None
            return Renderer(bundle, vae=a.vae, frame_decoder=dec)

        r = forward_ladder(a.split, make, a.out, a.max_clips, a.seed, progress=sys.stderr.isatty())
        print(ladder_md(r))
        print(f"wrote {a.out}/forward_ladder.json, forward_ladder.md and grids")
        return 0
    renderer = None
    if not a.baselines_only:
        from diffren.runtime.models.bundle import load_bundle
        from diffren.runtime.pipelines.renderer import Renderer

        renderer = Renderer(load_bundle(a.bundle, threads=a.threads, engine=a.engine), vae=a.vae,
                            gbuffer_decoder=a.gbuffer_decoder, frame_decoder=a.frame_decoder)
    from diffren.runtime.eval.evaluate import evaluate_split, to_markdown

    r = evaluate_split(a.split, renderer, a.out, steps=a.steps, sampler=a.sampler, seed=a.seed,
                       max_clips=a.max_clips, image_variant=not a.no_image_variant,
                       progress=sys.stderr.isatty())
    print(to_markdown(r))
    print(f"wrote {a.out}/eval.json, eval.md and grids; seconds: {json.dumps({k: round(v, 2) for k, v in r['seconds_total'].items()})}")
    return 0
