"""``diffren synth preview DIR --out sheet.png``: a contact sheet of a few clips.

One row per clip: RGB of the first and last frame (tone-mapped with
``runtime.encodings.tonemap``), then the first frame's alpha, albedo (sRGB-encoded for
display), normal (n·0.5 + 0.5 of the unit normal), depth (near = bright, per-tile range),
roughness, metallic, the object mask that ``stats`` uses (objects white, floor grey), and
the env map (tone-mapped, rotated to frame 0). Header row: column names; the left of each
row: clip name, kind, env kind.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from diffren.runtime.errors import DiffrenError

COLUMNS = ("rgb f0", "rgb last", "alpha", "albedo", "normal", "depth", "rough", "metal", "objects", "env")


def _u8(img: np.ndarray) -> np.ndarray:
    img = np.clip(np.nan_to_num(np.asarray(img, np.float32)), 0.0, 1.0)
    if img.ndim == 2:
        img = img[..., None]
    if img.shape[-1] == 1:
        img = np.repeat(img, 3, -1)
    return (img * 255.0 + 0.5).astype(np.uint8)


def clip_tiles(clip, tile: int) -> list[np.ndarray]:
    """The row of display tiles (uint8 RGB ``[tile, tile, 3]``) of one clip."""
    import cv2

    from diffren.runtime.encodings import resample_env, srgb_encode, tonemap

    from .stats import object_mask

    b = clip.buffers
    F = clip.frames
    A = b["alpha"][0] if "alpha" in b else np.ones(b["rgb"].shape[1:3] + (1,), np.float32)
    Ad = np.maximum(A, 1e-6)
    blank = np.zeros(A.shape[:2] + (3,), np.float32)
    tiles = [tonemap(b["rgb"][0]) if "rgb" in b else blank, tonemap(b["rgb"][F - 1]) if "rgb" in b else blank, A]
    tiles.append(srgb_encode(b["albedo"][0] / Ad) * (A > 0) if "albedo" in b else blank)
    if "normal" in b:
        n = b["normal"][0]
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
        tiles.append(np.where(A > 0, n * 0.5 + 0.5, 0.0))
    else:
        tiles.append(blank)
    if "depth" in b:
        Z = b["depth"][0][..., 0] / Ad[..., 0]
        cov = A[..., 0] > 0.5
        if cov.any():
            lo, hi = np.percentile(Z[cov], [1, 99])
            tiles.append(np.where(cov, 1.0 - 0.85 * np.clip((Z - lo) / max(hi - lo, 1e-6), 0, 1), 0.0))
        else:
            tiles.append(blank)
    else:
        tiles.append(blank)
    for name in ("roughness", "metallic"):
        tiles.append(b[name][0] / Ad * (A > 0) if name in b else blank)
    if "depth" in b and "alpha" in b:
        m = object_mask(clip, 0)
        tiles.append(np.where(m, 1.0, np.where(A[..., 0] > 0.5, 0.3, 0.0)))
    else:
        tiles.append(blank)
    if clip.env is not None:
        env = resample_env(clip.env, tile // 2, tile, clip.env_rotation(0))
        pad = np.zeros((tile, tile, 3), np.float32)
        pad[tile // 4: tile // 4 + tile // 2] = tonemap(env)
        tiles.append(pad)
    else:
        tiles.append(blank)
    out = []
    for t in tiles:
        t = _u8(t)
        out.append(cv2.resize(t, (tile, tile), interpolation=cv2.INTER_NEAREST if t.shape[0] < tile else cv2.INTER_AREA))
    return out


def contact_sheet(root: str | Path, out: str | Path, clips: int = 6, tile: int = 128, names: list[str] | None = None) -> Path:
    import cv2

    from diffren.runtime.io.formats import read_clip

    from .stats import clip_dirs

    root = Path(root)
    if not root.is_dir():
        raise DiffrenError(f"{root}: not a directory")
    dirs = [root / n for n in names] if names else clip_dirs(root)
    if not dirs:
        raise DiffrenError(f"{root}: holds no clip directories (clip_*/clip.json)")
    if not names and len(dirs) > clips:  # spread over the dataset
        dirs = [dirs[int(i)] for i in np.linspace(0, len(dirs) - 1, clips).round()]
    label_w, head_h, gap = 150, 22, 2
    rows = []
    font = cv2.FONT_HERSHEY_SIMPLEX
    for d in dirs:
        clip = read_clip(d)
        tiles = clip_tiles(clip, tile)
        s = clip.meta.get("synth", {})
        lab = np.full((tile, label_w, 3), 32, np.uint8)
        text = [d.name, str(s.get("kind", "?")), f"env {s.get('env', {}).get('kind', '?')}",
                str(s.get("camera_path", "")), f"v{s.get('version', '?')}"]
        for k, line in enumerate(text):
            cv2.putText(lab, line[:22], (4, 18 + 18 * k), font, 0.42, (230, 230, 230), 1, cv2.LINE_AA)
        row = [lab]
        for t in tiles:
            row += [np.full((tile, gap, 3), 0, np.uint8), t]
        rows.append(np.concatenate(row, 1))
    width = rows[0].shape[1]
    head = np.full((head_h, width, 3), 32, np.uint8)
    for k, name in enumerate(COLUMNS):
        cv2.putText(head, name, (label_w + gap + k * (tile + gap) + 4, 15), font, 0.45, (230, 230, 230), 1, cv2.LINE_AA)
    sheet = np.concatenate([head] + sum(([r, np.zeros((gap, width, 3), np.uint8)] for r in rows), []), 0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), np.ascontiguousarray(sheet[..., ::-1])):
        raise DiffrenError(f"{out}: could not write the image")
    return out


def main(argv: list[str]) -> int:
    import argparse

    class P(argparse.ArgumentParser):
        def error(self, message):
            raise DiffrenError(f"diffren synth preview: {message}")

    p = P(prog="diffren synth preview", description="contact sheet of RGB and every buffer for a few clips")
    p.add_argument("dir")
    p.add_argument("--out", required=True, help="PNG path")
    p.add_argument("--clips", type=int, default=6, help="number of clips (spread over the dataset)")
    p.add_argument("--tile", type=int, default=128, help="tile size in pixels")
    p.add_argument("--names", nargs="*", default=None, help="these clip directories instead")
    a = p.parse_args(argv)
    if a.clips < 1 or a.tile < 16:
        raise DiffrenError("--clips must be >= 1 and --tile >= 16")
    out = contact_sheet(a.dir, a.out, a.clips, a.tile, a.names)
    print(f"wrote {out}")
    return 0
