"""Peak memory of one relight (decompose + render) in a fresh process:
``python _memprobe.py BUNDLE F H W WINDOW STEPS [VAE]`` (WINDOW 0: the manifest's; VAE: full,
tiny, tiny-decoder, default the renderer's).

Prints one JSON line: peak RSS (``VmHWM`` of /proc/self/status: ``ru_maxrss`` would not do,
Linux carries it over from the parent across fork + exec), RSS after the sessions were made (the
baseline: interpreter, numpy, onnxruntime, graphs), tracemalloc's peak of Python/numpy
allocations during the run, and the seconds it took. Used by tests/test_runtime_windows.py.
"""
import json
import resource
import sys
import time
import tracemalloc

import numpy as np


def rss_now() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()


def peak_rss() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def main(bundle, frames, height, width, window, steps, vae=None):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    b = load_bundle(bundle, threads=1)
    r = Renderer(b, window=window or None, vae=vae)
    for g in (r.vae_encoder_graph, r.vae_decoder_graph, "inverse_unet", "env_encoder", "forward_unet"):
        b.session(g)
    rng = np.random.default_rng(0)
    rgb = (rng.random((frames, height, width, 3)) * 2).astype(np.float32)
    env = (rng.random((16, 32, 3)) * 3).astype(np.float32)
    from diffren.runtime.encodings import tonemap

    tonemap(np.ones((1, 1, 3), np.float32))  # imports colour-science (~70 MB of Python objects) before measuring
    base = rss_now()
    tracemalloc.start()
    t0 = time.perf_counter()
    relit, _ = r.relight(rgb, env, None, None, steps=steps, seed=0)
    dt = time.perf_counter() - t0
    _, py_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert np.all(np.isfinite(relit))
    peak = peak_rss()
    print(json.dumps({"frames": frames, "window": r.window, "overlap": r.overlap, "vae": r.vae, "peak_rss": peak,
                      "base_rss": base, "py_peak": py_peak, "seconds": dt,
                      "unet_runs": b.stats["inverse_unet"].items + b.stats["forward_unet"].items}))


if __name__ == "__main__":
    main(sys.argv[1], *map(int, sys.argv[2:7]), *(sys.argv[7:8]))
