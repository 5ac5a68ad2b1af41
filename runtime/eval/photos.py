"""Real photographs, looked at: decomposition and relighting of scikit-image's photos and of a pan.

    python -m diffren.runtime.eval.photos --out results/photos [--bundle B] [-- extra decompose/relight options]

* **photos** — scikit-image's astronaut, chelsea and coffee (the photographs diffren never trains on),
  each decomposed and relit with the CLI's defaults (``--env runtime/assets/envs/studio.exr --rotate 90``);
  one sheet per photo (input, albedo, normals, roughness, metallic, relit) and, per photo, the mean
  camera-space normal y over the covered pixels: a "floor everywhere" reads +0.6 … +0.8, a shape ≈ 0.
* **pan** — 12 frames of a crop window moving ``step`` px a frame across one photo, so every frame shows
  the same content shifted. After undoing the shift, over the overlap with ``border`` px left out:
  the relit frames' change (mean |frame k+1 − frame k| of the linear frames over their mean |value|)
  and the normals' change (mean angle between consecutive frames' normals). The input's own change is 0.
  Beside them: the albedo's, roughness's and metallic's change, and the relit frames' change with
  ``--no-metal`` (how much of it the metallic estimate's moving reflections make).

Writes ``photos.md`` / ``photos.json`` and the sheets to ``--out``. Needs scikit-image (the [train] extra).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

PHOTOS = ("astronaut", "chelsea", "coffee")
ENV = Path(__file__).resolve().parents[1] / "assets" / "envs" / "studio.exr"


def photo(name: str) -> np.ndarray:
    from skimage import data

    img = getattr(data, name)()
    return img[..., :3] if img.ndim == 3 else np.repeat(img[..., None], 3, -1)


def pan_frames(img: np.ndarray, frames: int = 12, step: int = 6, size: tuple[int, int] = (192, 256)) -> list:
    """Crops ``size`` (h, w) of ``img`` whose window moves ``step`` px to the right each frame."""
    h, w = size
    y0 = max(0, (img.shape[0] - h) // 2)
    x0 = max(0, (img.shape[1] - w - step * (frames - 1)) // 2)
    return [img[y0:y0 + h, x0 + step * k:x0 + step * k + w] for k in range(frames)]


def pan_change(a: np.ndarray, step: int, border: int = 8) -> float:
    """Relative frame-to-frame change of frames ``[F, H, W, C]`` of a pan after undoing the shift."""
    prev, nxt = a[:-1, border:-border, step + border:-border], a[1:, border:-border, border:-border - step]
    return float(np.mean(np.abs(nxt - prev)) / max(float(np.mean(np.abs(prev))), 1e-12))


def pan_normal_change_deg(n: np.ndarray, step: int, border: int = 8) -> float:
    prev, nxt = n[:-1, border:-border, step + border:-border], n[1:, border:-border, border:-border - step]
    dot = np.sum(prev * nxt, -1) / np.maximum(np.linalg.norm(prev, axis=-1) * np.linalg.norm(nxt, axis=-1), 1e-12)
    return float(np.degrees(np.arccos(np.clip(dot, -1.0, 1.0))).mean())


#: The pan's photograph and its step (px a frame).
PAN_PHOTO, PAN_STEP = "astronaut", 6
#: The estimated buffers whose frame-to-frame change the pan reports beside the normals'.
PAN_BUFFERS = ("albedo", "roughness", "metallic")


def write_pan(dst: Path, step: int = PAN_STEP) -> Path:
    """The pan's frames as a directory of PNGs ``dst`` (the footage ``relight`` and ``decompose`` read)."""
    import cv2

    dst.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(pan_frames(photo(PAN_PHOTO), step=step)):
        cv2.imwrite(str(dst / f"f_{k:02d}.png"), f[..., ::-1])
    return dst


def relight_pan(pan: Path, out: Path, common: list[str]) -> np.ndarray:
    """``diffren relight`` of the pan ``pan`` (:func:`write_pan`) under studio.exr turned 90° → the relit frames."""
    from diffren.runtime.io.formats import read_clip

    _run(["relight", str(pan), "--env", str(ENV), "--rotate", "90", "--out", str(out), "--preview", "none", *common])
    return read_clip(out).buffers["rgb"]


def _run(argv: list[str]) -> None:
    from diffren.runtime.cli import main

    rc = main(argv)
    if rc:
        raise SystemExit(f"diffren {' '.join(argv)}: exit {rc}")


def _linear(img8: np.ndarray) -> np.ndarray:
    """8-bit sRGB → linear, as the footage reader decodes it."""
    from diffren.runtime.encodings import srgb_decode

    return srgb_decode(img8.astype(np.float32) / 255.0)


def _sheet(rgb, gb, relit) -> np.ndarray:
    import cv2

    from diffren.runtime.encodings import srgb_encode, tonemap

    H, W = relit.shape[1:3]
    a = gb["alpha"][0] if "alpha" in gb else np.ones((H, W, 1), np.float32)
    tiles = [srgb_encode(cv2.resize(rgb[0], (W, H), interpolation=cv2.INTER_AREA)), srgb_encode(gb["albedo"][0]),
             0.5 + 0.5 * gb["normal"][0],
             np.repeat(gb["roughness"][0], 3, -1), np.repeat(gb["metallic"][0], 3, -1), tonemap(relit[0])]
    tiles = [np.clip(cv2.resize(t, (W, H)) if t.shape[:2] != (H, W) else t, 0, 1) for t in tiles]
    tiles = [t * (a if i in (1, 2, 3, 4) and a.shape[:2] == (H, W) else 1.0) for i, t in enumerate(tiles)]
    sheet = (np.concatenate(tiles, 1) * 255).astype(np.uint8)
    if H > 192:  # pictures to look at, not to measure: 192 px tiles
        sheet = cv2.resize(sheet, (sheet.shape[1] * 192 // H, 192), interpolation=cv2.INTER_AREA)
    return sheet


def measure(out: Path, extra: list[str], bundle: str | None = None) -> dict:
    import cv2

    from diffren.runtime.io.formats import read_clip

    out.mkdir(parents=True, exist_ok=True)
    common = (["--bundle", bundle] if bundle else []) + extra
    import time

    res: dict = {"env": "studio.exr --rotate 90", "options": extra, "bundle": bundle or "the shipped bundle",
                 "date": time.strftime("%Y-%m-%d"), "photos": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in PHOTOS:
            src = tmp / f"{name}.png"
            cv2.imwrite(str(src), photo(name)[..., ::-1])
            _run(["relight", str(src), "--env", str(ENV), "--rotate", "90", "--out", str(tmp / f"{name}_relit"),
                  "--preview", "none", *common])
            _run(["decompose", str(src), "--out", str(tmp / f"{name}_gb"), "--preview", "none", *common])
            gb = read_clip(tmp / f"{name}_gb").buffers
            relit = read_clip(tmp / f"{name}_relit").buffers["rgb"]
            rgb = _linear(photo(name))[None]
            cov = gb["alpha"][..., 0] > 0.5 if "alpha" in gb else np.ones(gb["normal"].shape[:3], bool)
            n = gb["normal"] / np.maximum(np.linalg.norm(gb["normal"], axis=-1, keepdims=True), 1e-9)
            res["photos"][name] = {"mean_normal_y": float(n[..., 1][cov].mean()),
                                   "up_fraction": float((n[..., 1][cov] > 0.5).mean())}
            cv2.imwrite(str(out / f"{name}.jpg"), _sheet(rgb, gb, relit)[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        step = PAN_STEP
        pan = write_pan(tmp / "pan", step)
        relit = relight_pan(pan, tmp / "pan_relit", common)
        # the same pan relit as if nothing in it were metal: how much of the relit frames' change the metallic
        # estimate's reflections make (a moving reflection is kept by the relit frames' filter)
        relit_no_metal = relight_pan(pan, tmp / "pan_relit_no_metal", [*common, "--no-metal"])
        _run(["decompose", str(pan), "--out", str(tmp / "pan_gb"), "--preview", "none", *common])
        pan_gb = read_clip(tmp / "pan_gb").buffers
        frames = np.stack([_linear(f) for f in pan_frames(photo(PAN_PHOTO), step=step)])
        res["pan"] = {"photo": PAN_PHOTO, "frames": len(relit), "step_px": step,
                      "relit_change": pan_change(relit, step),
                      "normal_change_deg": pan_normal_change_deg(pan_gb["normal"], step),
                      "input_change": pan_change(frames, step),
                      "relit_change_no_metal": pan_change(relit_no_metal, step),
                      "buffer_change": {k: pan_change(pan_gb[k], step) for k in PAN_BUFFERS},
                      "metallic_mean": float(pan_gb["metallic"].mean())}
    (out / "photos.json").write_text(json.dumps(res, indent=1))
    (out / "photos.md").write_text(_markdown(res))
    return res


def _markdown(res: dict) -> str:
    lines = ["# Real photographs", "", "`python -m diffren.runtime.eval.photos --out results/photos"
             + (" -- " + " ".join(res["options"]) if res["options"] else "") + f"` (runtime/eval/photos.py), {res['date']}, "
             f"{res['bundle']}. Sheets: input, albedo, normals, roughness, metallic, relit under studio.exr turned 90°.",
             "",
             "| photo | mean camera-space normal y | pixels facing up (n_y > 0.5) |", "|---|---|---|"]
    for k, v in res["photos"].items():
        lines.append(f"| {k} | {v['mean_normal_y']:+.2f} | {100 * v['up_fraction']:.0f} % |")
    p = res["pan"]
    lines += ["", f"Pan across {p['photo']}: {p['frames']} frames, the window moving {p['step_px']} px a frame; after "
              f"undoing the shift the relit frames change by **{100 * p['relit_change']:.1f} %** frame to frame (the "
              f"input: {100 * p['input_change']:.1f} %) and the normals by **{p['normal_change_deg']:.2f}°**."]
    if "buffer_change" in p:
        lines[-1] += (" The estimate's other buffers: " + ", ".join(f"{k} {100 * v:.2f} %" for k, v in
                                                               p["buffer_change"].items())
                      + f" (mean metallic {p['metallic_mean']:.2f}); relit with `--no-metal` the frames change by "
                      f"{100 * p['relit_change_no_metal']:.1f} %.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(prog="python -m diffren.runtime.eval.photos", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--bundle", default=None)
    a = p.parse_args(argv)
    res = measure(Path(a.out), extra, a.bundle)
    print(_markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
