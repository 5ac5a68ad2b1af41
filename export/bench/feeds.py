"""The inputs the pipeline really feeds a denoiser graph, recorded from one pipeline call."""
from __future__ import annotations

import numpy as np


def record_step_feeds(bundle_dir, case, threads, seed, decompose: bool = False) -> dict:
    """The forward_unet inputs the pipeline feeds at one step (recorded from a 1-step render);
    with ``decompose``, the inverse_unet inputs of a 1-step decomposition of one buffer."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.io.formats import GBUFFERS
    from diffren.runtime.pipelines.renderer import Renderer

    bundle = load_bundle(bundle_dir, threads=threads)
    rec = {}
    orig = bundle.run

    want = "inverse_unet" if decompose else "forward_unet"

    def run(name, feeds):
        if name == want and not rec:
            rec.update({k: np.array(v, copy=True) for k, v in feeds.items()})
        return orig(name, feeds)

    bundle.run = run
    b = case["bufs"]
    if decompose:
        Renderer(bundle).decompose(b["rgb"], ["albedo"], 1, "euler", seed)
        return rec
    Renderer(bundle).render(dict({k: b[k] for k in GBUFFERS if k in b}, alpha=b["alpha"]), case["env"], case["cams"],
                            case["e2w"], steps=1, seed=seed)
    return rec
