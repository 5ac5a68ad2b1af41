"""``diffren synth stats DIR``: statistics of a synth dataset, written to JSON.

Per buffer a histogram over covered pixels (values divided by the coverage A, i.e. the
surface values; ``rgb`` as log10 luminance over all pixels; ``normal`` per camera-space
component; ``depth`` as log10 Z), the coverage fraction (surface vs environment) and the
*object* coverage fraction (surface pixels whose reconstructed world point lies above the
floor, y > ``OBJECT_EPS``), per-clip env map HDR range (peak luminance, max / median),
counts of scene kinds, env kinds, camera paths, shape types, material classes, and the
clips' scene seeds (for split checks: ``--disjoint-from OTHER`` fails if two datasets share
a seed). Works on datasets of any synth version (it reads only the clip format).
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from diffren.runtime.errors import DiffrenError

_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)
#: A surface pixel whose world y exceeds this (scene units) is an object, not the floor.
OBJECT_EPS = 0.01

HIST_RANGES = {  # buffer → (lo, hi, bins) of the histogram (values outside are clipped in)
    "rgb_log10_luminance": (-4.0, 4.0, 32),
    "alpha": (0.0, 1.0, 20),
    "albedo": (0.0, 1.0, 20),
    "normal": (-1.0, 1.0, 20),
    "depth_log10": (-1.0, 2.0, 30),
    "roughness": (0.0, 1.0, 20),
    "metallic": (0.0, 1.0, 20),
    "env_log10_luminance": (-5.0, 6.0, 44),
}


def clip_dirs(root: Path, include_relit: bool = False) -> list[Path]:
    out = []
    for d in sorted(Path(root).iterdir()):
        if d.is_dir() and (d / "clip.json").is_file() and (include_relit or not d.name.endswith(".relit")):
            out.append(d)
    return out


def world_points(depth: np.ndarray, alpha: np.ndarray, cam_to_world: np.ndarray, fov_y_deg: float) -> np.ndarray:
    """World positions ``[H, W, 3]`` of the surface seen at every pixel centre (from view-space
    Z = depth / A and the OpenGL camera; meaningless where A = 0)."""
    H, W = depth.shape[:2]
    Z = depth[..., 0] / np.maximum(alpha[..., 0], 1e-6)
    t = np.tan(np.deg2rad(fov_y_deg) / 2)
    x = ((np.arange(W) + 0.5) / W * 2 - 1) * t * (W / H)
    y = (1 - (np.arange(H) + 0.5) / H * 2) * t
    p = np.stack([x[None, :] * Z, y[:, None] * Z, -Z], -1)
    C = np.asarray(cam_to_world, float)
    return p @ C[:3, :3].T + C[:3, 3]


def object_mask(clip, f: int) -> np.ndarray:
    """Pixels of frame ``f`` showing an object (a surface point above the floor y = 0).

    The depth is a box-filtered pixel mean, not the depth at the pixel centre, so the
    reconstructed floor height is off by up to about a pixel's footprint at that depth: the
    threshold grows with it (OBJECT_EPS + 1.5 × Z × pixel angle)."""
    A = clip.buffers["alpha"][f]
    cam = clip.cameras[f]
    p = world_points(clip.buffers["depth"][f], A, cam.cam_to_world, cam.fov_y_deg)
    Z = clip.buffers["depth"][f][..., 0] / np.maximum(A[..., 0], 1e-6)
    pix = 2.0 * np.tan(np.deg2rad(cam.fov_y_deg) / 2) / A.shape[0]
    return (A[..., 0] > 0.5) & (p[..., 1] > OBJECT_EPS + 1.5 * Z * pix)


class _Hist:
    def __init__(self, lo, hi, bins):
        self.edges = np.linspace(lo, hi, bins + 1)
        self.counts = np.zeros(bins, np.int64)
        self.n, self.sum, self.min, self.max = 0, 0.0, np.inf, -np.inf

    def add(self, v: np.ndarray) -> None:
        v = np.asarray(v, np.float64).ravel()
        v = v[np.isfinite(v)]
        if v.size == 0:
            return
        self.counts += np.histogram(np.clip(v, self.edges[0], self.edges[-1]), self.edges)[0]
        self.n += v.size
        self.sum += float(v.sum())
        self.min, self.max = min(self.min, float(v.min())), max(self.max, float(v.max()))

    def to_json(self) -> dict:
        return {"edges": [round(float(e), 6) for e in self.edges], "counts": self.counts.tolist(), "n": int(self.n),
                "mean": self.sum / self.n if self.n else None,
                "min": self.min if self.n else None, "max": self.max if self.n else None}


def _summary(v) -> dict:
    v = np.asarray(v, np.float64)
    if v.size == 0:
        return {"n": 0}
    p = np.percentile(v, [0, 5, 50, 95, 100])
    return {"n": int(v.size), "mean": float(v.mean()), "min": float(p[0]), "p5": float(p[1]), "median": float(p[2]),
            "p95": float(p[3]), "max": float(p[4])}


def dataset_stats(root: str | Path, max_clips: int | None = None, include_relit: bool = False) -> dict:
    from diffren.runtime.io.formats import read_clip

    root = Path(root)
    if not root.is_dir():
        raise DiffrenError(f"{root}: not a directory")
    dirs = clip_dirs(root, include_relit)
    if not dirs:
        raise DiffrenError(f"{root}: holds no clip directories (clip_*/clip.json)")
    if max_clips:
        dirs = dirs[: int(max_clips)]
    hist = {k: _Hist(*v) for k, v in HIST_RANGES.items()}
    hist_normal = {c: _Hist(*HIST_RANGES["normal"]) for c in "xyz"}
    per = {k: [] for k in ("coverage", "object_coverage", "env_peak", "env_max_to_median", "env_median", "rgb_peak",
                           "rgb_mean", "normal_unit_error")}
    counts = {k: Counter() for k in ("kind", "env_kind", "camera_path", "shape", "material", "version")}
    seeds, bad = [], []
    for d in dirs:
        try:
            clip = read_clip(d)
        except Exception as e:  # a broken clip is reported, not fatal
            bad.append(f"{d.name}: {e}")
            continue
        s = clip.meta.get("synth", {})
        seeds.append(s.get("seed"))
        counts["version"][str(s.get("version"))] += 1
        counts["kind"][str(s.get("kind"))] += 1
        counts["env_kind"][str(s.get("env", {}).get("kind"))] += 1
        counts["camera_path"][str(s.get("camera_path", "static" if s.get("kind") == "objects" else "orbit+dolly"))] += 1
        for sh in s.get("shapes", [])[1:]:
            counts["shape"][sh.get("mesh_kind") or sh.get("type")] += 1
            counts["material"][sh.get("material", {}).get("class", "unrecorded")] += 1
        b = clip.buffers
        A = b["alpha"][..., 0] if "alpha" in b else None
        if "rgb" in b:
            lum = b["rgb"] @ _LUMA
            hist["rgb_log10_luminance"].add(np.log10(np.maximum(lum, 1e-6)))
            per["rgb_peak"].append(float(lum.max()))
            per["rgb_mean"].append(float(lum.mean()))
        if A is not None:
            hist["alpha"].add(A)
            cov = A > 0.999
            per["coverage"].append(float(A.mean()))
            Ad = A[..., None]
            for name in ("albedo", "roughness", "metallic"):
                if name in b:
                    hist[name].add((b[name] / np.maximum(Ad, 1e-6))[cov])
            if "normal" in b:
                n = b["normal"][cov]
                for k, c in enumerate("xyz"):
                    hist_normal[c].add(n[:, k])
                if n.size:
                    per["normal_unit_error"].append(float(np.abs(np.linalg.norm(n, axis=-1) - 1).max()))
            if "depth" in b:
                hist["depth_log10"].add(np.log10(np.maximum((b["depth"][..., 0] / np.maximum(A, 1e-6))[cov], 1e-6)))
                oc = float(np.mean([object_mask(clip, f).mean() for f in range(clip.frames)]))
                per["object_coverage"].append(oc)
                per.setdefault(f"object_coverage_{s.get('kind')}", []).append(oc)
        if clip.env is not None:
            el = clip.env @ _LUMA
            hist["env_log10_luminance"].add(np.log10(np.maximum(el, 1e-8)))
            med = float(np.median(el))
            per["env_peak"].append(float(el.max()))
            per["env_median"].append(med)
            per["env_max_to_median"].append(float(el.max() / max(med, 1e-12)))
    seeds_known = [x for x in seeds if x is not None]
    out = {
        "format": "diffren-synth-stats/1",
        "dir": str(root),
        "clips": len(dirs) - len(bad),
        "unreadable": bad,
        "counts": {k: dict(sorted(v.items())) for k, v in counts.items()},
        "per_clip": {k: _summary(v) for k, v in per.items()},
        "histograms": {**{k: h.to_json() for k, h in hist.items()},
                       **{f"normal_{c}": h.to_json() for c, h in hist_normal.items()}},
        "seeds": seeds_known,
        "duplicate_seeds": len(seeds_known) - len(set(seeds_known)),
        "env_hdr": {"peak_max": max(per["env_peak"], default=None),
                    "max_to_median_ge_1e5": int(np.sum(np.array(per["env_max_to_median"]) >= 1e5)),
                    "near_black": int(np.sum(np.array(per["env_median"]) < 1e-2))},
    }
    return out


def summary_lines(st: dict) -> list[str]:
    pc = st["per_clip"]

    def fmt(key, f="{:.3g}"):
        s = pc.get(key, {})
        if not s.get("n"):
            return f"{key}: -"
        return f"{key}: " + " ".join(f"{k} " + f.format(s[k]) for k in ("min", "median", "mean", "max"))

    lines = [f"{st['dir']}: {st['clips']} clips, {len(st['unreadable'])} unreadable, "
             f"{st['duplicate_seeds']} duplicate seeds"]
    for k, v in st["counts"].items():
        lines.append(f"  {k}: " + ", ".join(f"{a} {b}" for a, b in v.items()))
    for key in ("coverage", "object_coverage", "object_coverage_objects", "object_coverage_scenes", "rgb_mean", "rgb_peak", "env_peak", "env_max_to_median", "env_median",
                "normal_unit_error"):
        lines.append("  " + fmt(key))
    e = st["env_hdr"]
    lines.append(f"  env maps with max/median >= 1e5: {e['max_to_median_ge_1e5']}, near-black (median < 0.01): "
                 f"{e['near_black']}")
    return lines


def main(argv: list[str]) -> int:
    import argparse

    class P(argparse.ArgumentParser):
        def error(self, message):
            raise DiffrenError(f"diffren synth stats: {message}")

    p = P(prog="diffren synth stats", description="statistics of a synth dataset (JSON)")
    p.add_argument("dir")
    p.add_argument("--out", default=None, help="JSON path (default DIR/stats.json)")
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--relit", action="store_true", help="include the .relit twins")
    p.add_argument("--disjoint-from", default=None, metavar="OTHER",
                   help="fail if a scene seed of DIR is also in the dataset OTHER (held-out split check)")
    a = p.parse_args(argv)
    st = dataset_stats(a.dir, a.max_clips, a.relit)
    if a.disjoint_from:
        other = {json.loads((d / "clip.json").read_text()).get("synth", {}).get("seed")
                 for d in clip_dirs(Path(a.disjoint_from), include_relit=True)}
        shared = sorted(set(st["seeds"]) & (other - {None}))
        st["shared_seeds_with"] = {"dir": a.disjoint_from, "count": len(shared)}
    out = Path(a.out) if a.out else Path(a.dir) / "stats.json"
    from diffren.runtime.io.formats import atomic_write_bytes

    atomic_write_bytes(out, (json.dumps(st, indent=1) + "\n").encode())
    for line in summary_lines(st):
        print(line)
    if a.disjoint_from:
        print(f"  scene seeds shared with {a.disjoint_from}: {st['shared_seeds_with']['count']}")
        if st["shared_seeds_with"]["count"]:
            raise DiffrenError(f"{a.dir} and {a.disjoint_from} share {len(shared)} scene seeds: not a held-out split")
    print(f"wrote {out}")
    return 0
