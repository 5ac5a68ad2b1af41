"""What the level-floor stage (runtime/ground.py) does to the default decomposition's normals.

For every clip of a split: the det. decomposition with the clip's coverage and cameras, with
``level_floor="off"``, with the floor turned but its pixels' own directions kept
(``LevelFloor(flatten=False)``, the stage before 2026-12-20) and as shipped (turned, then flattened to one plane),
the static-scene stage off in all three, so that only this stage differs. Scored against the
truth: mean angular error over covered pixels (Table 3's metric), over the true floor
(experiments/normal_error_regions.py's region) and over the rest (objects), and the frames it turned.

    python experiments/level_floor_check.py SPLIT [SPLIT …] [--bundle DIR] [--max-turn 25] [--out results/stage7/level_floor.md]
        [--picture results/stage7/level_floor.png]   # the clip with the largest gain: input, truth, estimate, levelled
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from normal_error_regions import regions
from diffren.runtime.eval import metrics
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.cpu import isa_summary
from diffren.runtime.eval.evaluate import list_clips
from diffren.runtime.io.formats import read_clip
from diffren.runtime.stages.ground import LevelFloor
from diffren.runtime.pipelines.renderer import Renderer


def check(r: Renderer, split, keep: dict | None = None) -> list[dict]:
    """Per-clip scores; ``keep`` (if given) receives the sheet rows of the clip with the largest gain."""
    rows = []
    for d in list_clips(split):
        c = read_clip(d, load_env=False)
        a = c.buffers["alpha"]
        cov = a[..., 0] > 0.5
        gt = c.buffers["normal"] / np.maximum(np.linalg.norm(c.buffers["normal"], axis=-1, keepdims=True), 1e-8)
        _, floor, _ = regions(gt, cov)
        row = {"clip": d.name, "kind": str((c.meta.get("synth") or {}).get("kind", "?"))}
        est = {}
        shipped = r.decomposer.level
        for mode, flatten in (("off", True), ("turned", False), ("auto", True)):
            r.decomposer.level = replace(shipped, flatten=flatten)
            n = est[mode] = r.decompose(c.buffers["rgb"], ("normal",), det=True, alpha=a, cameras=c.cameras,
                                        static_scene="off", level_floor="off" if mode == "off" else "auto")["normal"]
            row[f"{mode}_all"] = metrics.angular_error_deg(n, gt, cov)
            row[f"{mode}_floor"] = metrics.angular_error_deg(n, gt, floor) if floor.any() else float("nan")
            row[f"{mode}_rest"] = metrics.angular_error_deg(n, gt, cov & ~floor) if (cov & ~floor).any() else float("nan")
        r.decomposer.level = shipped
        gain = row["off_all"] - row["auto_all"]
        if keep is not None and gain > keep.get("gain", -np.inf):
            keep.update(gain=gain, rows=[(f"{d.name}: input", "rgb", c.buffers["rgb"]),
                                         ("normal: truth", "normal", c.buffers["normal"]),
                                         (f"as estimated ({row['off_all']:.1f} deg)", "normal", est["off"]),
                                         (f"turned ({row['turned_all']:.1f} deg)", "normal", est["turned"]),
                                         (f"levelled ({row['auto_all']:.1f} deg)", "normal", est["auto"])])
        turns = [t for t in (r.decomposer.floor_turns or []) if t is not None]
        row["n_turned"], row["frames"] = len(turns), c.frames
        row["mean_turn"] = float(np.mean(turns)) if turns else 0.0
        rows.append(row)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("splits", nargs="+")
    p.add_argument("--bundle", default=None)
    p.add_argument("--max-turn", type=float, default=LevelFloor.max_turn_deg)
    p.add_argument("--out", default=None)
    p.add_argument("--picture", default=None)
    a = p.parse_args()
    best: dict = {}
    r = Renderer(load_bundle(a.bundle))
    r.decomposer.level = LevelFloor(max_turn_deg=a.max_turn)
    lines = [f"Det. decomposition with the clip's coverage and cameras, static-scene stage off; LevelFloor(max_turn_deg="
             f"{a.max_turn:g}); CPU {isa_summary()}. Mean angular error of the normals (°) over covered pixels (all), "
             "the true floor and the rest.", ""]
    for split in a.splits:
        rows = check(r, split, best if split == a.splits[-1] else None)
        cols = [f"{mode}_{part}" for mode in ("off", "turned", "auto") for part in ("all", "floor", "rest")]
        lines += [f"Split `{split}`, {len(rows)} clips:", "",
                  "| clip | kind | as estimated: all | floor | rest | turned, own directions: all | floor | rest "
                  "| levelled (shipped, one plane): all | floor | rest | frames turned | mean turn |",
                  "|---|---|" + "---|" * 11]
        for x in rows:
            lines.append(f"| {x['clip']} | {x['kind']} | " + " | ".join(f"{x[k]:.2f}" for k in cols)
                         + f" | {x['n_turned']}/{x['frames']} | {x['mean_turn']:.1f}° |")
        m = {k: float(np.nanmean([x[k] for x in rows])) for k in cols}
        lines += ["| **mean** | | " + " | ".join(f"**{m[k]:.2f}**" for k in cols) + " | | |", ""]
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(text)
    if a.picture and best:
        from diffren.runtime.outputs.preview import contact_sheet, write_png

        write_png(a.picture, contact_sheet(best["rows"]))


if __name__ == "__main__":
    main()
