"""The classic preview and its visibility hint, measured: ``--quality preview`` (split-sum × the
visibility hint of runtime/shading/visibility.py) against split-sum without visibility, from a
synthetic split's true G-buffers, against its path-traced frames.

    python -m diffren.runtime.eval.visibility_eval SPLIT [SPLIT …] --out results/visibility.md

Per clip: tone-mapped PSNR of split-sum (runtime/shading/classic.py), of the preview's own split-sum
with the visibility hint set to 1 (its specular from the hints' GGX pyramid: the two split-sums differ
by a few tenths of a dB on glossy clips, which is not visibility's doing) and of the preview, over
surface pixels (runtime/eval/evaluate.py's protocol), the seconds each took (measured in this run, interleaved), and the visibility hint's
**specks** — covered pixels whose visibility is below 0.3 of their 5×5 median (isolated dark pixels: a
surface shadowing itself). Means by clip kind (objects / scenes / the version-3 layouts) and a
picture per split (path-traced | split-sum | preview | visibility, each clip's middle frame).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np


def specks(vis: np.ndarray, cover: np.ndarray) -> int:
    """Covered pixels of ``vis`` [F, H, W] below 0.3 of the median of their covered 5×5 neighbours."""
    n = 0
    for f in range(vis.shape[0]):
        padded = np.pad(np.where(cover[f], vis[f], np.nan), 2, mode="edge")
        win = np.lib.stride_tricks.sliding_window_view(padded, (5, 5))
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                med = np.nanmedian(win, axis=(-2, -1))
        n += int(np.sum(cover[f] & (vis[f] < 0.3 * np.nan_to_num(med, nan=0.0))))
    return n


def clip_row(path: Path, threads: int) -> tuple[dict, np.ndarray]:
    from diffren.runtime.encodings import srgb_encode, tonemap
    from diffren.runtime.eval.evaluate import image_scores
    from diffren.runtime.geometry import camera_fovs, camera_matrices, env_rotations
    from diffren.runtime.io.formats import GBUFFERS, read_clip
    from diffren.runtime.shading import hints
    from diffren.runtime.shading.classic import render_splitsum

    clip = read_clip(path)
    clip.require("rgb", "alpha", *GBUFFERS)
    s = clip.meta.get("synth", {})
    gb = {b: clip.buffers[b] for b in GBUFFERS}
    a, gt = clip.buffers["alpha"], clip.buffers["rgb"]
    F = a.shape[0]
    hints._CACHE.clear()  # each clip pays for its env map's preparation, as a user's run does
    t = time.perf_counter()
    ss = render_splitsum(gb, clip.env, clip.cameras, clip.env_to_world, a)
    t_ss = time.perf_counter() - t
    t = time.perf_counter()
    h = hints.radiance_hints(gb, clip.env, camera_matrices(clip.cameras, F), camera_fovs(clip.cameras, F),
                             env_rotations(clip.env_to_world, F), a, threads=threads)
    t_pv = time.perf_counter() - t
    unshadowed = hints.radiance_hints({k: v for k, v in gb.items() if k != "depth"}, clip.env,  # visibility 1
                                      camera_matrices(clip.cameras, F), camera_fovs(clip.cameras, F),
                                      env_rotations(clip.env_to_world, F), a)["composite"]
    cover = (a[..., 0] > 0.5) & (gb["depth"][..., 0] > 0)
    env = s.get("env", {})
    row = {"clip": path.name, "kind": str(s.get("layout") or s.get("kind", "unknown")), "env": env.get("kind"),
           "sun_elevation_deg": (float(np.degrees(np.arcsin(np.clip(env["sun_dir"][1], -1, 1))))
                                 if "sun_dir" in env else None),
           "splitsum_psnr": image_scores(ss, gt, a)["psnr"], "preview_psnr": image_scores(h["composite"], gt, a)["psnr"],
           "unshadowed_psnr": image_scores(unshadowed, gt, a)["psnr"],
           "splitsum_s": t_ss, "preview_s": t_pv, "specks": specks(h["visibility"][..., 0], cover),
           "covered": int(cover.sum())}
    f = F // 2
    tm = lambda x: (np.clip(srgb_encode(np.clip(tonemap(x), 0, 1)), 0, 1) * 255).astype(np.uint8)  # noqa: E731
    vis = np.repeat((np.clip(h["visibility"][f], 0, 1) * 255).astype(np.uint8), 3, -1)
    return row, np.concatenate([tm(gt[f]), tm(ss[f]), tm(h["composite"][f]), vis], 1)


def _mean(rows, key):
    v = [r[key] for r in rows if r.get(key) is not None and np.isfinite(r[key])]
    return float(np.mean(v)) if v else float("nan")


def to_markdown(report: dict) -> str:
    from diffren.runtime.shading.hints import DEFAULT_HINT_QUALITY as q

    lines = [f"# The preview's visibility hint ({report['date']})", "",
             f"`{report['command']}` — {report['machine']}. Preview: split-sum × the visibility hint "
             f"({q.lights} rays × {q.steps} steps, runtime/shading/visibility.py); tone-mapped PSNR over surface "
             "pixels against the path-traced frames, from the true G-buffers; specks: covered pixels whose "
             "visibility is below 0.3 of their 5×5 median.", ""]
    for split, rows in report["splits"].items():
        lines += [f"## {split} ({len(rows)} clips)", "",
                  "| kind | clips | split-sum dB | preview dB | preview − split-sum (worst clip) | clips below split-sum "
                  "| specks / clip | split-sum s | preview s |", "|---|---|---|---|---|---|---|---|---|"]
        kinds = sorted({r["kind"] for r in rows})
        for kind in kinds + ["all"]:
            rs = [r for r in rows if kind == "all" or r["kind"] == kind]
            d = [r["preview_psnr"] - r["splitsum_psnr"] for r in rs]
            lines.append(f"| {kind} | {len(rs)} | {_mean(rs, 'splitsum_psnr'):.2f} | {_mean(rs, 'preview_psnr'):.2f} | "
                         f"{np.mean(d):+.2f} ({min(d):+.2f}) | {sum(x < 0 for x in d)} | {_mean(rs, 'specks'):.1f} | "
                         f"{_mean(rs, 'splitsum_s'):.2f} | {_mean(rs, 'preview_s'):.2f} |")
        lines += ["", "| clip | kind | env | sun elevation | split-sum dB | preview's split-sum, visibility 1 dB | preview dB "
                  "| specks |", "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            sun = f"{r['sun_elevation_deg']:.0f}°" if r["sun_elevation_deg"] is not None else "–"
            lines.append(f"| {r['clip']} | {r['kind']} | {r['env']} | {sun} | {r['splitsum_psnr']:.2f} | "
                         f"{r.get('unshadowed_psnr', float('nan')):.2f} | {r['preview_psnr']:.2f} | {r['specks']} |")
        if report.get("pictures", {}).get(split):
            lines += ["", f"![{split}]({report['pictures'][split]}) path-traced | split-sum | preview | visibility", ""]
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    from tqdm import tqdm

    from diffren.runtime.cpu import isa_summary
    from diffren.runtime.eval.evaluate import list_clips
    from diffren.runtime.io.formats import atomic_write_bytes

    ap = argparse.ArgumentParser(prog="python -m diffren.runtime.eval.visibility_eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("splits", nargs="+", help="synthetic splits (clips with R,G,B, every G-buffer and an env map)")
    ap.add_argument("--out", required=True, help="markdown report (a .json and one .png per split beside it)")
    ap.add_argument("--max-clips", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2, help="threads of the shadow march")
    ap.add_argument("--pictures", type=int, default=6, help="clips in each split's picture")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {"date": time.strftime("%Y-%m-%d"), "command": "python -m diffren.runtime.eval.visibility_eval "
              + " ".join(sys.argv[1:] if argv is None else argv),
              "machine": f"{platform.processor() or platform.machine()}, {isa_summary()}, {a.threads} thread(s)",
              "splits": {}, "pictures": {}}
    import cv2

    for split in a.splits:
        name = Path(split).name
        rows, pics = [], []
        for p in tqdm(list_clips(split)[: a.max_clips or None], desc=f"visibility {name}"):
            row, pic = clip_row(Path(p), a.threads)
            rows.append(row)
            if len(pics) < a.pictures:
                pics.append(pic)
        report["splits"][name] = rows
        if pics:
            png = out.with_name(f"{out.stem}_{name}.png")
            img = np.concatenate(pics, 0)
            cv2.imwrite(str(png), cv2.resize(img, (img.shape[1] * 2, img.shape[0] * 2), interpolation=cv2.INTER_NEAREST)[..., ::-1])
            report["pictures"][name] = png.name
    atomic_write_bytes(out.with_suffix(".json"), (json.dumps(report, indent=1) + "\n").encode())
    atomic_write_bytes(out, to_markdown(report).encode())
    print(to_markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
