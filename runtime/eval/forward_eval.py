"""``diffren eval SPLIT --out DIR --forward-ladder``: the forward renderer's speed/accuracy ladder.

On a held-out split (clips with R,G,B, every G-buffer and an env map; ``clip_X.relit``
twins optional), from the *ground-truth* G-buffers, per clip kind (objects / scenes as the
generator recorded it):

* the classic baselines of the paper's Table 1 (runtime/classic.py split-sum and SSRT),
* ``preview`` — the zero-step tier, the radiance hints' classic composite (runtime/hints.py),
* the neural tiers ``fast`` / ``balanced`` / ``best`` (runtime/pipeline.py QUALITY_PRESETS)
  with each frame decoder the bundle has (guided: runtime/guided.py; vae),
* relighting: the same G-buffers under the relit twin's env map, against its path-traced frames,
* exposure: render(k·E)/k against render(E) (tone-mapped PSNR against the ground truth, and
  the largest change of it over k), for k from 1e-4 to 1e4,

each with its wall-clock seconds per clip (hints, encodings and decoding included), measured
in this run on this machine. Metrics follow runtime/evaluate.py's protocol.
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

from diffren.runtime.shading.classic import render_splitsum, render_ssrt
from diffren.runtime.eval.evaluate import PROTOCOL, image_scores, list_clips
from diffren.runtime.io.formats import GBUFFERS, atomic_write_bytes, read_clip
from diffren.runtime.shading.hints import preview_render

EXPOSURES = (1e-4, 1e-2, 1e2, 1e4)


def _timed(fn, *a, **k):
    t = time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t


def forward_ladder(split, make_renderer, out_dir=None, max_clips: int | None = None, seed: int = 0,
                   tiers=("fast", "balanced", "best"), progress: bool = True) -> dict:
    """``make_renderer(frame_decoder)`` → a Renderer (None where that decoder is unavailable)."""
    from tqdm import tqdm

    from diffren.runtime.cpu import isa_summary
    from diffren.runtime.pipelines.renderer import QUALITY_PRESETS

    clips = list_clips(split)[: max_clips or None]
    fast = QUALITY_PRESETS["fast"]  # the tier of the relighting and exposure rows
    renderers = {d: make_renderer(d) for d in ("guided", "vae")}
    renderers = {d: r for d, r in renderers.items() if r is not None}
    # the classic preview marches its shadows on as many threads as the networks run on
    threads = next((r.bundle.threads for r in renderers.values()), 1)
    rows: dict[str, dict[str, list]] = {}
    secs: dict[str, list] = {}
    relit: dict[str, list] = {}
    exposure = []
    grids = []

    def add(name, kind, scores, dt):
        rows.setdefault(name, {}).setdefault(kind, []).append(scores)
        rows[name].setdefault("all", []).append(scores)
        secs.setdefault(name, []).append(dt)

    for ci, path in enumerate(tqdm(clips, desc="forward ladder", disable=not progress)):
        clip = read_clip(path)
        clip.require("rgb", "alpha", *GBUFFERS)
        kind = str((clip.meta.get("synth") or {}).get("kind", "unknown"))
        gt, alpha = clip.buffers["rgb"], clip.buffers["alpha"]
        gb = {b: clip.buffers[b] for b in GBUFFERS}
        gba = dict(gb, alpha=alpha)
        outs = {}
        for name, fn in (("SplitSum", lambda: render_splitsum(gb, clip.env, clip.cameras, clip.env_to_world, alpha)),
                         ("SSRT", lambda: render_ssrt(gb, clip.env, clip.cameras, clip.env_to_world, alpha)),
                         ("preview", lambda: preview_render(gba, clip.env, clip.cameras, clip.env_to_world, threads=threads))):
            out, dt = _timed(fn)
            add(name, kind, image_scores(out, gt, alpha), dt)
            outs[name] = out
        for dec, r in renderers.items():
            for tier in tiers:
                t = QUALITY_PRESETS[tier]
                out, dt = _timed(r.render, gba, clip.env, clip.cameras, clip.env_to_world, t.steps, t.sampler, seed,
                                 hint_quality=t.hints)
                add(f"{tier} ({dec})", kind, image_scores(out, gt, alpha), dt)
                outs[f"{tier} ({dec})"] = out
        twin = path.with_name(path.name + ".relit")
        if twin.is_dir():
            _relit_rows(read_clip(twin), gb, gba, alpha, renderers, fast, seed, threads, relit)
        if ci < 2 and renderers:
            exposure += _exposure_rows(path.name, clip, gba, gt, alpha, renderers, outs, fast, seed)
        if len(grids) < 4:
            grids.append((path.name, kind, gt, outs))

    result = {
        "split": str(split), "clips": len(clips), "protocol": PROTOCOL, "seed": seed,
        "machine": {"cpu": isa_summary(), "python": platform.python_version(), "threads": threads},
        "ladder": {name: {kind: {**_mean(v), "clips": len(v)} for kind, v in by_kind.items()}
                   for name, by_kind in rows.items()},
        "seconds_per_clip": {name: float(np.median(v)) for name, v in secs.items()},
        "relighting_gt_buffers": {k: {**_mean(v), "clips": len(v)} for k, v in relit.items()},
        "exposure": exposure,
        "exposure_max_change_db": (float(max(abs(e["psnr_k"] - e["psnr_1"]) for e in exposure)) if exposure else None),
    }
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out_dir / "forward_ladder.json", json.dumps(result, indent=1).encode())
        atomic_write_bytes(out_dir / "forward_ladder.md", to_markdown(result).encode())
        _grids(out_dir, grids)
    return result


def _mean(v):
    keys = v[0].keys()
    return {k: float(np.nanmean([x[k] for x in v])) for k in keys}


def _relit_rows(t, gb, gba, alpha, renderers, fast, seed: int, threads: int, relit: dict) -> None:
    """The ground-truth G-buffers under the relit twin ``t``'s env map, against its frames (into ``relit``)."""
    ta = t.buffers["alpha"]
    relit.setdefault("SSRT", []).append(image_scores(
        render_ssrt(gb, t.env, t.cameras, t.env_to_world, alpha), t.buffers["rgb"], ta))
    relit.setdefault("preview", []).append(image_scores(
        preview_render(gba, t.env, t.cameras, t.env_to_world, threads=threads), t.buffers["rgb"], ta))
    for dec, r in renderers.items():
        out = r.render(gba, t.env, t.cameras, t.env_to_world, fast.steps, fast.sampler, seed,
                       hint_quality=fast.hints)
        relit.setdefault(f"fast ({dec})", []).append(image_scores(out, t.buffers["rgb"], ta))


def _exposure_rows(name: str, clip, gba, gt, alpha, renderers, outs, fast, seed: int) -> list:
    """render(k·E)/k against render(E) for every k of :data:`EXPOSURES` (tone-mapped PSNR against the truth)."""
    dec = "guided" if "guided" in renderers else "vae"
    r = renderers[dec]
    base = image_scores(outs[f"fast ({dec})"], gt, alpha)["psnr"]
    rows = []
    for k in EXPOSURES:
        out = r.render(gba, clip.env * np.float32(k), clip.cameras, clip.env_to_world, fast.steps,
                       fast.sampler, seed, hint_quality=fast.hints)
        rows.append({"clip": name, "k": k, "decoder": dec, "psnr_k": image_scores(out / np.float32(k), gt, alpha)["psnr"],
                     "psnr_1": base})
    return rows


def to_markdown(r: dict) -> str:
    kinds = sorted({k for v in r["ladder"].values() for k in v if k != "all"})
    lines = [f"Split `{r['split']}`, {r['clips']} clips (from ground-truth G-buffers), seed {r['seed']}; "
             f"CPU {r['machine']['cpu']}, {r['machine'].get('threads', '?')} thread(s). Protocol: {r['protocol']}.", "",
             "| method | " + " | ".join(f"{k} PSNR ↑" for k in kinds) + " | all PSNR ↑ | all SSIM ↑ | s / clip |",
             "|---|" + "---|" * (len(kinds) + 3)]
    for name, v in r["ladder"].items():
        cells = [f"{v[k]['psnr']:.2f} ({v[k]['clips']})" if k in v else "—" for k in kinds]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {v['all']['psnr']:.2f} | {v['all']['ssim']:.3f} | "
                     f"{r['seconds_per_clip'][name]:.2f} |")
    if r["relighting_gt_buffers"]:
        lines += ["", "Relighting from ground-truth G-buffers under the relit twin's env map:", "",
                  "| method | PSNR ↑ | SSIM ↑ | clips |", "|---|---|---|---|"]
        for name, v in r["relighting_gt_buffers"].items():
            lines.append(f"| {name} | {v['psnr']:.2f} | {v['ssim']:.3f} | {v['clips']} |")
    if r["exposure"]:
        lines += ["", f"Exposure (fast tier): PSNR of render(k·E)/k against the ground truth; largest change from "
                      f"k = 1 over k ∈ {{{', '.join(f'{k:g}' for k in EXPOSURES)}}}: "
                      f"{r['exposure_max_change_db']:.4f} dB.", ""]
    return "\n".join(lines) + "\n"


def _grids(out_dir: Path, grids) -> None:
    import cv2

    from diffren.runtime.encodings import tonemap

    for name, kind, gt, outs in grids:
        strips = []
        for label, frames in [("ground truth", gt)] + [(k, v) for k, v in outs.items()
                                                        if k in ("SSRT", "preview") or k.startswith("fast")]:
            n = min(4, gt.shape[0])
            strip = np.concatenate([(np.clip(tonemap(frames[f]), 0, 1) * 255).astype(np.uint8) for f in range(n)], 1)
            strip = np.ascontiguousarray(strip[..., ::-1])
            cv2.putText(strip, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            strips.append(strip)
        ok, buf = cv2.imencode(".png", np.concatenate(strips, 0))
        if ok:
            atomic_write_bytes(out_dir / f"forward_{name}_{kind}.png", buf.tobytes())
