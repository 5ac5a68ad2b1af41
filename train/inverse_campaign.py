"""The inverse renderer's training campaign: resumable, on one core, for as long as it pays.

    diffren train inverse-campaign --state DIR --data DIR --tune DIR [--hours H] [--threads 1]

One process does everything, so that the campaign's compute is one core's:

1. **data** — the training clips are ``diffren synth --kind v3`` clips of one dataset seed, rendered
   deterministically (clip k's scene is a function of the seed and k); every ``render_every`` steps
   the campaign renders ``render_clips`` more (a subprocess, one thread) and caches each clip once
   as float16 arrays (``DIR/cache``), so the data grows while it trains and is cheap to rebuild; a second,
   pre-rendered directory (``extra_data``, e.g. the earlier generator's ``--kind mixed`` clips: floors seen
   from above, the env map behind) gives ``extra_share`` of the training windows (``DIR/cache_extra``);
2. **training** — :class:`train.pixel_inverse.PixelInverseNet` on whole 128² frames, windows of
   ``window`` frames of ``clips`` clips, each clip through what footage does to frames (exposure,
   white balance, the LDR path: clipping, the sRGB OETF, noise, 8-bit quantisation, JPEG, blur,
   decoded as the footage reader decodes), a field of view sometimes replaced by the 40° footage
   assumes, horizontal mirroring; the input convention is runtime/pixel_inverse.py's;
3. **figures** — at fixed step counts (:data:`EVAL_STEPS`, then every ``eval_every``) the EMA weights
   are scored on the tuning split (:func:`evaluate`) and a row is appended to the learning curve
   (``DIR/curve.jsonl``, and ``results/inverse_campaign/curve.md`` via ``--curve-md``);
4. **promotion** — the EMA weights become ``DIR/best`` only when object-pixel normals improve and
   neither the relighting PSNR (:class:`RelightScorer`, the runtime's default relighting against the
   path-traced twins) nor the albedo si-PSNR drops;
5. **state** — ``DIR/last`` (weights, EMA, optimiser, step, core-seconds, RNG) every checkpoint and on
   SIGTERM/SIGINT; :func:`export_resume` writes the committed resume point (EMA weights + JSON).

The learning rate stays constant after its warm-up, so the campaign can go on for as long as it pays; a
**decay branch** (``decay_steps``, warmup–stable–decay) starts from a copy of the state, lets the rate fall
linearly to 0 over that many steps, scores the EMA weights at its end and stops: a candidate to ship, while
the main line trains on at the constant rate.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.encodings import srgb_decode, srgb_encode
from diffren.runtime.errors import DiffrenError
from diffren.runtime.pixel_inverse import EXPOSURE_REFERENCE, network_inputs

from .campaign_cli import EVAL_STEPS
from .checkpoint import _config_from_dict
from .pixel_inverse import PixelInverseConfig, PixelInverseNet, activate
from .precision import autocast, choose_precision

ASSUMED_FOV = 40.0
#: Share of the training windows with a geometry hint that get it (the rest: zeros, confidence 0).
HINT_P = 0.5
CACHE_FORMAT = "diffren-campaign-cache/1"
#: The cached hints' version: 4 since runtime/stages/multiview.py checks each pixel's point against the other
#: frames' depth (geometric_consistency); 3 since it meters the clip's exposure itself and computes denser DIS
#: flows (DEPTH_DIS); those of version 1 came from the frames as rendered, where dark clips had almost none.
#: Older ones are recomputed.
HINT_VERSION = 4
#: The metallic classification's weight in the total loss (``--metallic-weight``).
METALLIC_WEIGHT = 0.5


@dataclass
class CampaignArgs:
    state: str
    data: str
    tune: str
    data_seed: int = 3000
    kind: str = "v3"
    clips: int = 2
    window: int = 4
    lr: float = 4e-4
    warmup: int = 200
    ema: float = 0.999
    threads: int = 1
    hours: float = 1.0
    max_steps: int = 10 ** 9
    render_every: int = 250
    render_clips: int = 16
    max_train_clips: int = 6000
    pool_memory_gb: float = 8.0
    zoom_p: float = 0.0
    ckpt_every: int = 250
    eval_every: int = 2000
    eval_clips: int = 40
    seed: int = 0
    spp: int = 16
    aov_spp: int = 8
    curve_md: str | None = None
    no_render: bool = False
    eval_at: tuple[int, ...] = EVAL_STEPS
    relight: bool = True
    resume_from: str | None = None
    extra_data: str | None = None
    extra_share: float = 0.5
    precision: str = "auto"
    object_normal_weight: float = 0.0
    metallic_weight: float = METALLIC_WEIGHT
    decay_steps: int = 0
    min_clips: int = 0


# --------------------------------------------------------------------------- data


def cache_clip(clip_dir: Path, cache_dir: Path) -> Path:
    """A clip's buffers as one float16 ``.npz`` (rgb, targets, coverage, object mask, fields of view)."""
    from diffren.runtime.io.formats import read_clip
    from diffren.synth.layouts import clip_planes, object_mask

    out = cache_dir / f"{clip_dir.name}.npz"
    if out.is_file():
        return out
    c = read_clip(clip_dir)
    b = c.buffers
    planes = clip_planes(c.meta) or []
    obj = object_mask(b["depth"], b["alpha"], c.cameras, planes)
    fovs = np.array([cam.fov_y_deg for cam in c.cameras], np.float32)
    s = c.meta.get("synth", {})
    tmp = cache_dir / f".{clip_dir.name}.tmp.npz"
    np.savez(tmp, rgb=np.clip(b["rgb"], 0, 65504).astype(np.float16), albedo=b["albedo"].astype(np.float16),
             normal=b["normal"].astype(np.float16), depth=b["depth"].astype(np.float32),
             roughness=b["roughness"].astype(np.float16), metallic=b["metallic"].astype(np.float16),
             alpha=b["alpha"].astype(np.float16), object=obj, fovs=fovs,
             layout=np.array(s.get("layout", s.get("kind", "?"))))
    os.replace(tmp, out)
    return out


def load_cached(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def clip_hint(c: dict, cameras) -> dict:
    """The geometry hint of a cached clip, computed by the runtime stage itself
    (runtime/stages/multiview.py) from its frames and cameras: ``hint_depth`` / ``hint_confidence``
    ``[F, H, W]`` float16, or none where the stage gives no hint (static camera, pure rotation)."""
    from diffren.runtime.stages.multiview import MultiViewDepth

    hint, _ = MultiViewDepth()(c["rgb"].astype(np.float32), cameras)
    if hint is None:
        return {"hint_version": np.array(HINT_VERSION)}
    d, conf = hint.network_hint()
    return {"hint_version": np.array(HINT_VERSION), "hint_depth": d.astype(np.float16),
            "hint_confidence": conf.astype(np.float16)}


def with_hint(path: Path, clip_dir: Path) -> dict:
    """A cached clip with its geometry hint (computed once per :data:`HINT_VERSION` and written back into
    the cache)."""
    c = load_cached(path)
    if int(c.get("hint_version", 1)) != HINT_VERSION:
        from diffren.runtime.io.formats import read_clip

        for k in ("hint_checked", "hint_version", "hint_depth", "hint_confidence"):
            c.pop(k, None)
        cams = read_clip(clip_dir, buffers=("alpha",), load_env=False).cameras
        c.update(clip_hint(c, cams))
        tmp = path.with_name(f".{path.stem}.tmp.npz")
        np.savez(tmp, **c)
        os.replace(tmp, path)
    return c


def targets(c: dict) -> dict[str, np.ndarray]:
    """Unpremultiplied targets ``[F, H, W, C]`` and the coverage / object masks ``[F, H, W]``."""
    a = c["alpha"].astype(np.float32)
    inv = np.where(a > 1e-3, 1.0 / np.maximum(a, 1e-3), 0.0)
    n = c["normal"].astype(np.float32)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
    return {
        "albedo": np.clip(c["albedo"].astype(np.float32) * inv, 0, 1),
        "normal": n,
        "depth": np.maximum(c["depth"].astype(np.float32) * inv, 1e-4),
        "roughness": np.clip(c["roughness"].astype(np.float32) * inv, 0, 1),
        "metallic": np.clip(c["metallic"].astype(np.float32) * inv, 0, 1),
        "cov": a[..., 0] > 0.5,
        "object": c["object"].astype(bool),
    }


class ClipPool:
    """The cached training clips: held in memory up to ``memory_gb`` of arrays, and beyond that read from
    their cached ``.npz`` each time one is drawn (:meth:`get`; ~12 ms a clip, the OS's page cache keeping
    what fits), so that the data can grow past the machine's memory."""

    def __init__(self, cache_dir: Path, memory_gb: float = float("inf")):
        self.cache_dir = cache_dir
        self.memory_bytes = memory_gb * 2 ** 30
        self.held_bytes = 0
        self.clips: list[dict | Path] = []  # a clip's arrays, or the path they are read from when drawn
        self.names: set[str] = set()

    def __len__(self) -> int:
        return len(self.clips)

    def get(self, i: int) -> dict:
        c = self.clips[i]
        return c if isinstance(c, dict) else dict(load_cached(c), name=c.stem)

    def _add(self, path: Path, clip_dir: Path) -> None:
        c = with_hint(path, clip_dir)
        size = sum(v.nbytes for v in c.values() if isinstance(v, np.ndarray))
        if self.held_bytes + size <= self.memory_bytes:
            self.clips.append(dict(c, name=clip_dir.name))
            self.held_bytes += size
        else:
            self.clips.append(path)

    def refresh(self, data_dir: Path, limit: int) -> int:
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        new = 0
        for d in sorted(data_dir.glob("clip_?????")):
            if len(self.clips) >= limit:
                break
            if d.name in self.names or not (d / "clip.json").is_file():
                continue
            try:
                self._add(cache_clip(d, self.cache_dir), d)
            except Exception as e:  # a clip being written by a renderer: next time
                print(f"[campaign] skipping {d.name} for now: {e}", flush=True)
                continue
            self.names.add(d.name)
            new += 1
        return new


def _jpeg(img8: np.ndarray, q: int) -> np.ndarray:
    import cv2

    ok, buf = cv2.imencode(".jpg", img8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(q)])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1] if ok else img8


def footage_transform(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a camera and a codec do to linear frames ``[F, H, W, 3]``: exposure, white balance and, in
    60 % of the clips, the LDR path (clip at 1, sRGB OETF, noise, 8 bits, JPEG, blur), decoded as
    runtime/footage.py decodes 8-bit sRGB. The result is linear again (the network normalises exposure)."""
    import cv2

    x = rgb.astype(np.float32)
    med = float(np.median(x.mean(-1)[x.mean(-1) > 0])) if np.any(x > 0) else 1.0
    x = x * np.float32(2.0 ** rng.uniform(-1.5, 1.5) * 0.18 / max(med, 1e-6))  # a metered exposure, ±1.5 EV
    if rng.random() < 0.5:
        x = x * np.exp(rng.normal(0.0, 0.08, 3)).astype(np.float32)
    if rng.random() < 0.4:  # HDR input (EXR footage, synthetic clips): mild sensor noise only
        sigma = rng.uniform(0.0, 0.01)
        return np.maximum(x + sigma * np.sqrt(np.maximum(x, 0)) * rng.standard_normal(x.shape).astype(np.float32), 0)
    y = srgb_encode(np.clip(x, 0.0, 1.0))
    y = y + rng.uniform(0.0, 0.02) * rng.standard_normal(y.shape).astype(np.float32)
    y8 = np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)
    if rng.random() < 0.35:
        q = int(rng.integers(35, 95))
        y8 = np.stack([_jpeg(f, q) for f in y8])
    if rng.random() < 0.15:
        s = rng.uniform(0.4, 1.0)
        y8 = np.stack([cv2.GaussianBlur(f, (0, 0), s) for f in y8])
    return srgb_decode(y8.astype(np.float32) / 255.0)


#: What :func:`zoom` resamples with bilinear weights (premultiplied buffers: their average is the covered
#: surface's); the masks and the hint (valid or not per pixel) are taken from the nearest pixel.
ZOOM_LINEAR = ("rgb", "albedo", "normal", "depth", "roughness", "metallic", "alpha")


def zoom(sub: dict, scale: float) -> dict:
    """A window's frames and buffers seen through a longer lens: the central ``scale`` of each frame,
    resampled to the frame's size (an affine map about the centre, so the samples at the crop's border
    come from the pixels beyond it), and the fields of view narrowed to match (tan(fov'/2) = scale ·
    tan(fov/2)), so the camera rays stay exact. Camera-space normals and depth do not change."""
    import cv2

    F, H, W = sub["rgb"].shape[:3]
    # output pixel centre x ↦ the source's: (x + ½)·scale + (W − W·scale)/2 − ½, likewise in y
    m = np.array([[scale, 0.0, 0.5 * scale + 0.5 * W * (1 - scale) - 0.5],
                  [0.0, scale, 0.5 * scale + 0.5 * H * (1 - scale) - 0.5]], np.float64)
    out = dict(sub)
    for k, v in sub.items():
        if not (isinstance(v, np.ndarray) and v.ndim >= 3 and v.shape[:3] == (F, H, W)):
            continue
        flags = (cv2.INTER_LINEAR if k in ZOOM_LINEAR else cv2.INTER_NEAREST) | cv2.WARP_INVERSE_MAP
        src = v.astype(np.float32)
        res = np.stack([cv2.warpAffine(np.ascontiguousarray(fr), m, (W, H), flags=flags,
                                       borderMode=cv2.BORDER_REPLICATE) for fr in src])
        out[k] = res.reshape(v.shape).astype(v.dtype)
    tan = np.tan(np.radians(np.asarray(sub["fovs"], np.float64)) / 2) * scale
    out["fovs"] = np.degrees(2 * np.arctan(tan)).astype(np.float32)
    return out


def make_batch(pool: ClipPool, rng: np.random.Generator, clips: int, window: int, extra: ClipPool | None = None,
               extra_share: float = 0.0, zoom_p: float = 0.0, zoom_min: float = 0.55) -> tuple[torch.Tensor, dict]:
    """``clips`` windows of ``window`` frames, each from a clip of ``pool`` (or, with probability
    ``extra_share``, of ``extra``), through the footage transform; inputs and targets. With probability
    ``zoom_p`` a window is seen through a longer lens (:func:`zoom`, a central crop of a uniform share in
    [``zoom_min``, 1) of its size)."""
    xs, ts = [], {k: [] for k in ("albedo", "normal", "depth", "roughness", "metallic", "cov", "object")}
    for _ in range(clips):
        src = extra if extra is not None and len(extra) and rng.random() < extra_share else pool
        c = src.get(int(rng.integers(len(src))))
        F = c["rgb"].shape[0]
        w = min(window, F)
        f0 = int(rng.integers(0, F - w + 1))
        sl = slice(f0, f0 + w)
        sub = {k: (v[sl] if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == F else v) for k, v in c.items()}
        if zoom_p > 0 and rng.random() < zoom_p:
            sub = zoom(sub, float(rng.uniform(zoom_min, 1.0)))
        t = targets(sub)
        rgb = footage_transform(sub["rgb"].astype(np.float32), rng)
        fovs = sub["fovs"] if rng.random() > 0.3 else np.full(w, ASSUMED_FOV, np.float32)
        hint = None  # the geometry hint in half of the windows that have one: the network works without
        if "hint_depth" in sub and rng.random() < HINT_P:
            hint = [sub["hint_depth"].astype(np.float32), sub["hint_confidence"].astype(np.float32)]
        if rng.random() < 0.5:  # mirror: x flips, and with it the normals' x
            rgb = rgb[:, :, ::-1]
            t = {k: v[:, :, ::-1] for k, v in t.items()}
            t["normal"] = t["normal"] * np.array([-1.0, 1.0, 1.0], np.float32)
            hint = None if hint is None else [h[:, :, ::-1] for h in hint]
        hd, hc = (None, None) if hint is None else (np.ascontiguousarray(hint[0]), np.ascontiguousarray(hint[1]))
        xs.append(network_inputs(np.ascontiguousarray(rgb), fovs, hd, hc, reference=EXPOSURE_REFERENCE))
        for k in ts:
            ts[k].append(np.ascontiguousarray(t[k]))
    x = torch.from_numpy(np.concatenate(xs))
    tt = {k: torch.from_numpy(np.concatenate(v)) for k, v in ts.items()}
    for k in ("albedo", "normal", "depth", "roughness", "metallic"):
        tt[k] = tt[k].permute(0, 3, 1, 2).float()
    tt["cov"], tt["object"] = tt["cov"].float()[:, None], tt["object"].float()[:, None]
    return x, tt


# --------------------------------------------------------------------------- losses


def _srgb_t(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-8) ** (1 / 2.4) - 0.055)


def _mean(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    return (v * m).sum() / (m.sum() * v.shape[1] / m.shape[1]).clamp_min(1.0)


def losses(raw: torch.Tensor, t: dict, object_normal_weight: float = 0.0,
           metallic_weight: float = METALLIC_WEIGHT) -> dict[str, torch.Tensor]:
    """Per-buffer losses on covered pixels: the normals' angle (object pixels weighted
    1 + ``object_normal_weight`` against floor, walls and backdrops, the weights' mean over the covered
    pixels kept at 1, so only where the loss looks moves), albedo L1 in sRGB plus its per-channel
    scale-invariant L1, log depth after each frame's shift, roughness L1 plus its per-frame
    mean-removed L1 (which a constant cannot minimise), metallic as a per-pixel classification (BCE, weighted
    ``metallic_weight`` in the total);
    coverage (surface or background) as a classification over all pixels."""
    o = activate(raw)
    cov = t["cov"]
    cos = (o["normal"] * t["normal"]).sum(1, keepdim=True).clamp(-0.9999, 0.9999)
    w = cov * (1.0 + object_normal_weight * t["object"])  # with weight 0: cov, the plain mean
    l_n = (torch.acos(cos) * w).sum() / w.sum().clamp_min(1.0)
    ta = _srgb_t(t["albedo"])
    p = o["albedo"]
    s = ((p * ta * cov).sum((2, 3), keepdim=True) / (p * p * cov).sum((2, 3), keepdim=True).clamp_min(1e-6)).detach()
    l_a = _mean((p - ta).abs(), cov) + _mean((s * p - ta).abs(), cov)
    n = cov.sum((2, 3), keepdim=True).clamp_min(1.0)
    d, td = o["depth"], torch.log(t["depth"])
    dd = d - (d * cov).sum((2, 3), keepdim=True) / n
    tdd = td - (td * cov).sum((2, 3), keepdim=True) / n
    l_d = _mean((dd - tdd).abs(), cov)
    r, tr = o["roughness"], t["roughness"]
    rc = r - (r * cov).sum((2, 3), keepdim=True) / n
    trc = tr - (tr * cov).sum((2, 3), keepdim=True) / n
    l_r = _mean((r - tr).abs(), cov) + 0.5 * _mean((rc - trc).abs(), cov)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(o["metallic_logit"], t["metallic"], reduction="none")
    l_m = _mean(bce, cov)
    l_c = torch.nn.functional.binary_cross_entropy_with_logits(o["coverage_logit"], cov)
    total = l_n + l_a + 0.5 * l_d + l_r + metallic_weight * l_m + 0.2 * l_c
    return {"total": total, "normal": l_n, "albedo": l_a, "depth": l_d, "roughness": l_r, "metallic": l_m,
            "coverage": l_c}


# --------------------------------------------------------------------------- evaluation


def _angle_deg(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((p * t).sum(-1), -1.0, 1.0)))


def _absrel_scale_shift(p: np.ndarray, t: np.ndarray, m: np.ndarray) -> float:
    """Depth abs-rel after the per-frame least-squares scale and shift (over masked pixels)."""
    errs = []
    for f in range(len(p)):
        mm = m[f]
        if mm.sum() < 16:
            continue
        x, y = p[f][mm].astype(np.float64), t[f][mm].astype(np.float64)
        A = np.stack([x, np.ones_like(x)], 1)
        (a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
        errs.append(float(np.mean(np.abs(a * x + b - y) / np.maximum(y, 1e-6))))
    return float(np.mean(errs)) if errs else float("nan")


@torch.no_grad()
def predict(net: PixelInverseNet, rgb: np.ndarray, fovs: np.ndarray, window: int | None = None,
            hint: tuple | None = None) -> dict:
    """Buffers of one clip (runtime/pixel_inverse.py decode_outputs); ``window`` 1: frame by frame;
    ``hint``: (hint_depth, hint_confidence) of runtime/stages/multiview.py."""
    from diffren.runtime.pixel_inverse import decode_outputs

    hd, hc = (None, None) if hint is None else (hint[0].astype(np.float32), hint[1].astype(np.float32))
    x = torch.from_numpy(network_inputs(rgb, fovs, hd, hc))
    F = x.shape[0]
    w = F if window is None else window
    raw = torch.cat([net(x[i:i + w], min(w, F - i)) for i in range(0, F, w)])
    return decode_outputs(raw.numpy())


def clip_metrics(pred: dict, t: dict) -> dict:
    cov, obj = t["cov"], t["object"] & t["cov"]
    ang = _angle_deg(pred["normal"], t["normal"])
    pa, ta = srgb_encode(pred["albedo"]), srgb_encode(t["albedo"])
    from diffren.runtime.eval.metrics import psnr, si_psnr

    tr, tm = t["roughness"][..., 0][cov], t["metallic"][..., 0][cov]
    pr, pm = pred["roughness"][..., 0][cov], pred["metallic"][..., 0][cov]
    corr = float(np.corrcoef(pr, tr)[0, 1]) if tr.std() > 1e-6 and pr.std() > 1e-6 else float("nan")
    return {
        "normal_all_deg": float(ang[cov].mean()),
        "normal_object_deg": float(ang[obj].mean()) if obj.any() else float("nan"),
        "albedo_si_psnr": si_psnr(pa, ta, cov),
        "albedo_psnr": psnr(pa, ta, cov),  # sees colour casts, which the per-channel scale of si-PSNR forgives
        "metallic_rmse": float(np.sqrt(np.mean((pm - tm) ** 2))),
        "metallic_rmse_zero": float(np.sqrt(np.mean(tm ** 2))),
        "roughness_rmse": float(np.sqrt(np.mean((pr - tr) ** 2))),
        "roughness_rmse_mean": float(np.sqrt(np.mean((tr.mean() - tr) ** 2))),
        "roughness_corr": corr,
        "depth_absrel_ss": _absrel_scale_shift(pred["depth"][..., 0], t["depth"][..., 0], cov),
        "coverage_error": float(np.mean((pred["alpha"][..., 0] > 0.5) != cov)),
    }


class RelightScorer:
    """Relighting PSNR of estimated buffers against the path-traced relit twin (``clip_X.relit``), as the
    runtime relights by default: the albedo's gain fitted under the clip's own light
    (runtime/stages/albedo_gain.py), then the shipped forward renderer at the ``fast`` tier under the
    twin's light; PSNR of the tone-mapped frames over the twin's surface pixels (runtime/eval)."""

    def __init__(self, split: Path, bundle=None, threads: int = 1):
        from diffren.runtime.models.bundle import load_bundle
        from diffren.runtime.pipelines.renderer import QUALITY_PRESETS, Renderer
        from diffren.runtime.stages.albedo_gain import AlbedoGain

        self.split, self.threads = Path(split), threads
        b = load_bundle(bundle, threads=threads)
        self.renderer = Renderer(b)
        #: which forward renderer scores (its graphs' hashes): relight figures of another one do not compare
        self.renderer_id = renderer_id(b.manifest, forward_graphs(self.renderer))
        self.tier = QUALITY_PRESETS["fast"]
        self.gain = AlbedoGain()
        self._clips: dict = {}

    def _pair(self, name: str):
        from diffren.runtime.io.formats import read_clip

        if name not in self._clips:
            relit = self.split / f"{name}.relit"
            self._clips[name] = (read_clip(self.split / name), read_clip(relit)) if relit.is_dir() else None
        return self._clips[name]

    def __call__(self, name: str, pred: dict) -> float | None:
        from diffren.runtime.eval.evaluate import image_scores
        from diffren.runtime.models.pixel_estimator import premultiplied

        pair = self._pair(name)
        if pair is None:
            return None
        src, tgt = pair
        gb = premultiplied(pred)
        gb, _ = self.gain(gb, src.buffers["rgb"], src.env, src.cameras, src.env_to_world, threads=self.threads)
        out = self.renderer.render(gb, tgt.env, tgt.cameras, tgt.env_to_world, steps=self.tier.steps,
                                   sampler=self.tier.sampler, hint_quality=self.tier.hints)
        return float(image_scores(out, tgt.buffers["rgb"], tgt.buffers["alpha"])["psnr"])


def forward_graphs(renderer) -> tuple[str, ...]:
    """The bundle graphs a Renderer's forward path runs (runtime/pipelines/render.py): the G-buffers' VAE
    encoder, the env encoder, the forward UNet and the frame decoder it decodes with."""
    from diffren.runtime.models.frame_decoders import GUIDED_GRAPH
    from diffren.runtime.pipelines.render import FORWARD_GRAPH, EnvEncoder

    codec = renderer.codec
    decoder = GUIDED_GRAPH if renderer.frame_decoder == "guided" else codec.decoder_graph
    return codec.encoder_graph, EnvEncoder.graph, FORWARD_GRAPH, decoder


def renderer_id(manifest: dict, graphs: tuple[str, ...]) -> str:
    """A forward renderer (its ``graphs``, :func:`forward_graphs`) as the first 12 hex digits of those graphs'
    sha256 values in the bundle's manifest, joined."""
    g = manifest.get("graphs", {})
    return "-".join(str(g[k].get("sha256", "?"))[:12] for k in graphs if k in g)


def _aggregate(rows: list[dict]) -> dict:
    keys = rows[0].keys()
    return {k: float(np.nanmean([r[k] for r in rows])) for k in keys}


def evaluate(net: PixelInverseNet, tune_clips: list[dict], per_frame: bool = True,
             relight: RelightScorer | None = None) -> dict:
    """Mean metrics over the tuning clips without the geometry hint (video, and frame by frame), also for
    the floorless ones; and for the clips with a hint, with it and without it."""
    out: dict = {}
    video, single, floorless, hinted, unhinted = [], [], [], [], []
    for c in tune_clips:
        t = targets(c)
        rgb = c["rgb"].astype(np.float32)
        pred = predict(net, rgb, c["fovs"])
        m = clip_metrics(pred, t)
        if relight is not None:
            try:
                r = relight(str(c["name"]), pred)
            except Exception as e:  # a scoring failure must not stop the campaign: the row says nan
                print(f"[campaign] relight score of {c['name']} failed: {type(e).__name__}: {e}", flush=True)
                r = None
            m["relight_psnr"] = float("nan") if r is None else r
        video.append(m)
        if "hint_depth" in c:  # the same clips with the geometry hint (issue: with vs without)
            hinted.append(clip_metrics(predict(net, rgb, c["fovs"], hint=(c["hint_depth"], c["hint_confidence"])), t))
            unhinted.append(m)
        if str(c["layout"]) == "sky" or not _has_floor(c):
            floorless.append(m)
        if per_frame:
            single.append(clip_metrics(predict(net, rgb, c["fovs"], window=1), t))
    out["video"] = _aggregate(video)
    if single:
        out["per_frame"] = _aggregate(single)
    if floorless:
        out["floorless"] = _aggregate(floorless)
    if hinted:
        out["hint"], out["no_hint_same_clips"] = _aggregate(hinted), _aggregate(unhinted)
    out["clips"] = len(video)
    out["per_clip"] = per_clip_figures(tune_clips, video, SHIP_KEYS)  # promotes() reads PAIRED of them
    return out


def per_clip_figures(clips: list[dict], rows: list[dict], keys: tuple[str, ...] | None = None) -> dict:
    """The clips' names and, per key (default :data:`PAIRED`), each clip's figure: what a clip-by-clip
    comparison of two models on the same clips takes (:func:`promotes`, experiments/paired_compare.py)."""
    keys = PAIRED if keys is None else keys
    return {"names": [str(c["name"]) for c in clips],
            **{k: [float(m.get(k, float("nan"))) for m in rows] for k in keys}}


#: The figures that must not get worse for a promotion, compared clip by clip (:func:`promotes`).
PAIRED = ("relight_psnr", "albedo_si_psnr")
#: The figures kept clip by clip for a bundle (:func:`score_shipped`): a candidate is compared with the shipped
#: bundle on them, clip by clip (experiments/paired_compare.py).
SHIP_KEYS = ("normal_object_deg", "normal_all_deg", "relight_psnr", "albedo_si_psnr", "metallic_rmse",
             "roughness_rmse", "depth_absrel_ss")


def promotes(now: dict, best: dict | None, now_clips: dict | None = None, best_clips: dict | None = None) -> bool:
    """Whether tuning figures ``now`` (``evaluate``'s "video") replace ``best``'s: object-pixel normals lower,
    and neither the relighting PSNR nor the albedo si-PSNR lower by more than the standard error of its mean
    clip-by-clip difference (a non-inferiority margin: a drop that the clips do not tell from zero, like the
    0.003 dB a step that gained 0.44° in the normals lost, does not block it). Without both steps' per-clip
    figures for the same clips (``evaluate``'s "per_clip"), any drop blocks it."""
    if best is None:
        return True
    if not now["normal_object_deg"] < best["normal_object_deg"]:
        return False
    same = bool(now_clips and best_clips and now_clips.get("names") == best_clips.get("names"))
    for k in PAIRED:
        a, b = now.get(k, float("nan")), best.get(k, float("-inf"))
        margin = 0.0
        if same:
            d = np.asarray(now_clips[k], np.float64) - np.asarray(best_clips[k], np.float64)
            d = d[np.isfinite(d)]
            margin = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else 0.0
        if a < b - margin - 1e-9:
            return False
    return True


def unpremultiplied(gb: dict) -> dict:
    """A decomposition's premultiplied buffers (``decompose``'s output) → the unpremultiplied ones the metrics
    and :class:`RelightScorer` take (unit normals), with ``alpha`` kept."""
    a = gb["alpha"]
    inv = np.where(a > 1e-3, 1.0 / np.maximum(a, 1e-3), 0.0)
    pred = {k: gb[k] * inv for k in ("albedo", "normal", "depth", "roughness", "metallic")}
    n = pred["normal"]
    pred["normal"] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
    pred["alpha"] = a
    return pred


def score_shipped(tune_clips: list[dict], split: Path, bundle=None, threads: int = 1, estimator: str = "auto",
                  footage: bool = False, **options) -> dict:
    """A bundle's decomposition (the det. path with its post-stages, the clip's cameras) on the same tuning
    clips and metrics: with the bundle's default estimator ("auto"), the figure the campaign's network has
    to beat to be shipped; with ``estimator="latent"`` / ``"pixel"``, that estimator as ``decompose`` runs it.
    ``footage``: the clips as footage instead — the frames through 8 bits (the sRGB OETF of the metered,
    clipped frames, decoded as the footage reader decodes), the identity camera for every frame, and the
    camera stages off as the CLI has them for footage. ``options``: further DecomposeOptions
    (``temporal="off"``, ``poses="estimate"``, …). The result's ``how`` names the estimator that ran."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.runtime.io.formats import read_clip

    renderer = Renderer(load_bundle(bundle, threads=threads))
    relight = RelightScorer(split, bundle, threads)
    rows, floorless = [], []
    for c in tune_clips:
        clip = read_clip(split / str(c["name"]))
        rgb, cams = clip.buffers["rgb"], clip.cameras
        if footage:
            from diffren.runtime.eval.multiview_eval import _as_video
            from diffren.runtime.io.formats import Camera

            rgb, cams = _as_video(rgb), [Camera(ASSUMED_FOV, np.eye(4))] * len(rgb)
            options = {"level_floor": "off", "static_scene": "off", **options}
        pred = unpremultiplied(renderer.decompose(rgb, det=True, cameras=cams, estimator=estimator, **options))
        m = clip_metrics(pred, targets(c))
        r = relight(str(c["name"]), pred)
        m["relight_psnr"] = float("nan") if r is None else r
        rows.append(m)
        if not _has_floor(c):
            floorless.append(m)
    ran = renderer.decomposer.auto_estimator(det=True) if estimator == "auto" else estimator
    out = {"video": _aggregate(rows), "clips": len(rows), "date": _now(),
           "how": f"{ran} estimator, det., post-stages, " + ("as 8-bit footage" if footage else "the clip's cameras"),
           "per_clip": per_clip_figures(tune_clips, rows, SHIP_KEYS)}
    if floorless:
        out["floorless"] = _aggregate(floorless)
    return out


def _has_floor(c: dict) -> bool:
    return bool(c.get("has_floor", True))


# --------------------------------------------------------------------------- state


class Campaign:
    def __init__(self, a: CampaignArgs, config: PixelInverseConfig | None = None):
        self.a = a
        self.dir = Path(a.state)
        self.dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(a.threads)
        torch.manual_seed(a.seed)
        saved = self.dir / "last" / "state.json"
        if not saved.is_file() and a.resume_from:
            saved = Path(a.resume_from) / "state.json"
        if config is None and saved.is_file() and "config" in json.loads(saved.read_text()):
            cfg = json.loads(saved.read_text())["config"]  # a resumed campaign keeps its network's shape
            config = _config_from_dict(PixelInverseConfig, cfg)
        self.net = PixelInverseNet(config or PixelInverseConfig())
        from .ema import EMA

        self.ema = EMA(self.net, a.ema)
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=a.lr, weight_decay=1e-4, betas=(0.9, 0.99))
        self.state = {"step": 0, "core_seconds": 0.0, "render_seconds": 0.0, "best": None, "started": _now()}
        self.rng = np.random.default_rng(a.seed)
        self._load()
        self.stop = False
        self.relight: RelightScorer | None = None

    # ---- persistence
    def _load(self) -> None:
        from safetensors.torch import load_file, save_file

        last = self.dir / "last"
        if (last / "state.json").is_file():
            self.state = json.loads((last / "state.json").read_text())
            self.net.load_state_dict(load_file(str(last / "model.safetensors")))
            self.ema.model.load_state_dict(load_file(str(last / "ema.safetensors")))
            if (last / "optim.pt").is_file():
                self.opt.load_state_dict(torch.load(last / "optim.pt", weights_only=True))
            if "rng" in self.state:
                self.rng.bit_generator.state = self.state["rng"]
            print(f"[campaign] resumed at step {self.state['step']} "
                  f"({self.state['core_seconds'] / 3600:.2f} core-hours)", flush=True)
        elif self.a.resume_from and (Path(self.a.resume_from) / "state.json").is_file():
            r = Path(self.a.resume_from)  # the committed resume point (EMA weights only, float16)
            self.state = json.loads((r / "state.json").read_text())
            w = {k: v.float() if v.is_floating_point() else v for k, v in load_file(str(r / "ema.safetensors")).items()}
            self.net.load_state_dict(w)
            self.ema.model.load_state_dict(w)
            import shutil

            for name in ("curve.jsonl", "shipped.json"):  # the learning curve goes on
                if (r / name).is_file() and not (self.dir / name).is_file():
                    shutil.copy(r / name, self.dir / name)
            if (r / "best.safetensors").is_file():  # the promoted weights, where they are not the EMA's
                b = self.dir / "best"
                b.mkdir(exist_ok=True)
                save_file({k: v.float() if v.is_floating_point() else v
                           for k, v in load_file(str(r / "best.safetensors")).items()}, str(b / "ema.safetensors"))
            elif (self.state.get("best") or {}).get("step") == self.state["step"]:
                (self.dir / "best").mkdir(exist_ok=True)
                shutil.copy(r / "ema.safetensors", self.dir / "best" / "ema.safetensors")
            print(f"[campaign] resumed from the committed weights at step {self.state['step']}", flush=True)

    def save(self) -> None:
        from safetensors.torch import save_file

        last = self.dir / "last"
        tmp = self.dir / ".last.tmp"
        tmp.mkdir(exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.net.state_dict().items()}, str(tmp / "model.safetensors"))
        save_file({k: v.contiguous() for k, v in self.ema.model.state_dict().items()}, str(tmp / "ema.safetensors"))
        torch.save(self.opt.state_dict(), tmp / "optim.pt")
        self.state["rng"] = self.rng.bit_generator.state
        self.state["args"] = asdict(self.a)
        self.state["config"] = asdict(self.net.config)
        (tmp / "state.json").write_text(json.dumps(self.state, indent=1, default=str))
        if last.exists():
            import shutil

            shutil.rmtree(last)
        os.replace(tmp, last)

    # ---- data
    def render_more(self, target: int) -> None:
        """Render the training clips up to ``target`` (the synth CLI, one thread; existing clips are kept)."""
        t0 = time.process_time()
        w0 = time.time()
        cmd = [sys.executable, "-m", "diffren.synth.cli", "--out", self.a.data, "--clips", str(target), "--seed",
               str(self.a.data_seed), "--kind", self.a.kind, "--spp", str(self.a.spp), "--aov-spp", str(self.a.aov_spp),
               "--threads", "1", "--no-progress"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            print(f"[campaign] render failed: {r.stderr[-500:]}", flush=True)
        # the child's CPU time: its wall time on one thread
        self.state["render_seconds"] += time.time() - w0
        self.state["core_seconds"] += time.time() - w0 - (time.process_time() - t0)

    # ---- the loop
    def evaluate_and_record(self, tune: list[dict]) -> None:
        w0 = time.time()
        if self.relight is None and self.a.relight:
            self.relight = RelightScorer(Path(self.a.tune))
        m = evaluate(self.ema.model, tune, relight=self.relight)
        row = {"step": self.state["step"], "date": _now(), "core_hours": round(self.state["core_seconds"] / 3600, 3),
               "train_clips": self.state.get("train_clips", 0), **m, "eval_seconds": round(time.time() - w0, 1),
               "steps_by_precision": dict(self._steps_by_precision()), "hint_version": HINT_VERSION,
               "object_normal_weight": self.a.object_normal_weight, "metallic_weight": self.a.metallic_weight,
               **({"zoom_p": self.a.zoom_p, "zoom_from": self.state.get("zoom_from")}
                  if self.a.zoom_p else {}),
               **({"decay": self.state["decay"]} if self.state.get("decay") else {}),
               "renderer": self.relight.renderer_id if self.relight is not None else None}
        best = self.state.get("best")
        v = m["video"]
        clips = row.pop("per_clip", None)  # kept with the best weights, not in every curve row
        # promoted when object-pixel normals improve and neither the relighting PSNR nor the albedo drops
        better = promotes(v, best, clips, (best or {}).get("per_clip"))
        row["promoted"] = bool(better)
        if better:
            self._save_best(m, row["renderer"])
        with open(self.dir / "curve.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"[campaign] step {row['step']}: normals obj {v['normal_object_deg']:.2f}° all "
              f"{v['normal_all_deg']:.2f}°, albedo si {v['albedo_si_psnr']:.2f} dB, metal {v['metallic_rmse']:.3f} "
              f"(0: {v['metallic_rmse_zero']:.3f}), rough {v['roughness_rmse']:.3f} (mean: "
              f"{v['roughness_rmse_mean']:.3f}){' PROMOTED' if better else ''}", flush=True)
        if self.a.curve_md:
            write_curve_md(self.dir / "curve.jsonl", Path(self.a.curve_md))

    def _save_best(self, m: dict, renderer: str | None, **extra) -> None:
        """The EMA weights as ``DIR/best`` with their figures ``m`` (:func:`evaluate`), and the state's best."""
        from safetensors.torch import save_file

        b = self.dir / "best"
        b.mkdir(exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.ema.model.state_dict().items()}, str(b / "ema.safetensors"))
        self.state["best"] = {"step": self.state["step"], **m["video"], "per_clip": m["per_clip"],
                              "renderer": renderer, **extra}
        (b / "state.json").write_text(json.dumps({"step": self.state["step"], "metrics": m,
                                                  "config": asdict(self.net.config)}, indent=1))

    def _score_best_per_clip(self, tune: list[dict]) -> None:
        """A best from before per-clip figures were kept, whose tuning clips changed, or whose relighting was
        scored by another forward renderer (the bundle's forward graphs changed, :func:`renderer_id`): scored
        again, clip by clip, so that :func:`promotes` compares figures of one renderer and can weigh a drop
        against its standard error. A new renderer replaces the best's figures (the step stays the best)."""
        best, path = self.state.get("best"), self.dir / "best" / "ema.safetensors"
        names = [str(c["name"]) for c in tune]
        if best and not path.is_file():
            self._score_resumed_as_best(tune)
            return
        if not best:
            return
        if self.relight is None and self.a.relight:
            self.relight = RelightScorer(Path(self.a.tune))
        now = self.relight.renderer_id if self.relight is not None else None
        same_clips = (best.get("per_clip") or {}).get("names") == names
        same_renderer = now is None or best.get("renderer") == now
        if same_clips and same_renderer:
            return
        from safetensors.torch import load_file

        w0 = time.time()
        net = PixelInverseNet(self.net.config)
        net.load_state_dict(load_file(str(path)))
        m = evaluate(net.eval(), tune, per_frame=False, relight=self.relight)
        best["per_clip"] = m["per_clip"]
        if not same_renderer:
            best.update(m["video"], renderer=now)
        self.state["core_seconds"] += time.time() - w0  # one core, as the loop
        why = "clip by clip" if same_renderer else f"with the bundle's forward renderer {now}"
        print(f"[campaign] the best weights (step {best['step']}) scored again {why}", flush=True)

    def _score_resumed_as_best(self, tune: list[dict]) -> None:
        """A resume point whose promoted weights are not kept (an earlier export wrote only the EMA): the
        resumed weights are scored on the tuning clips with this bundle's renderer and become the figure to
        beat, with the promoted step's figures kept beside it (``replaced``); a later step is promoted only
        when it beats weights that are here to ship."""
        old = self.state["best"]
        if self.relight is None and self.a.relight:
            self.relight = RelightScorer(Path(self.a.tune))
        w0 = time.time()
        m = evaluate(self.ema.model.eval(), tune, per_frame=False, relight=self.relight)
        self.state["core_seconds"] += time.time() - w0
        self._save_best(m, self.relight.renderer_id if self.relight is not None else None,
                        replaced={k: v for k, v in old.items() if k != "per_clip"})
        v = m["video"]
        print(f"[campaign] the promoted weights of step {old['step']} are not in the resume point: the resumed "
              f"weights (step {self.state['step']}) scored {v['normal_object_deg']:.2f}° object normals, relight "
              f"{v.get('relight_psnr', float('nan')):.2f} dB, and are the figure to beat", flush=True)

    def run(self) -> dict:
        a = self.a
        share = a.extra_share if a.extra_data else 0.0  # the memory budget, split as the draws are
        pool = ClipPool(self.dir / "cache", a.pool_memory_gb * (1.0 - share))
        tune_pool = ClipPool(self.dir / "tune_cache")
        tune_pool.refresh(Path(a.tune), a.eval_clips)
        tune = _mark_floors(Path(a.tune), tune_pool)
        pool.refresh(Path(a.data), a.max_train_clips)
        if not pool.clips:
            self.render_more(a.render_clips)
            pool.refresh(Path(a.data), a.max_train_clips)
        if not pool.clips:
            raise DiffrenError(f"{a.data}: no training clips")
        extra = None
        if a.extra_data:
            extra = ClipPool(self.dir / "cache_extra", a.pool_memory_gb * share)
            extra.refresh(Path(a.extra_data), a.max_train_clips)
            print(f"[campaign] {len(extra)} extra training clips ({a.extra_data}, share {a.extra_share}; "
                  f"{extra.held_bytes / 2 ** 30:.1f} GiB held in memory)", flush=True)
        print(f"[campaign] {len(pool)} training clips ({pool.held_bytes / 2 ** 30:.1f} GiB held in memory, the "
              f"rest read when drawn), {len(tune)} tuning clips", flush=True)
        self._score_best_per_clip(tune)
        had = int(self.state.get("train_clips", 0))
        if len(pool.clips) < had:  # a resume whose data directory is gone: it regrows 16 clips a render
            print(f"[campaign] the state trained on {had} clips and {a.data} holds {len(pool.clips)}; render them "
                  f"back beside the campaign (picked up at its next render): python -m diffren.synth.cli --out "
                  f"{a.data} --clips {had} --seed {a.data_seed} --kind {a.kind} --spp {a.spp} --aov-spp "
                  f"{a.aov_spp} --threads 1", flush=True)
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, self._on_signal)
        deadline = time.time() + a.hours * 3600
        while not a.no_render and len(pool.clips) < min(a.min_clips, a.max_train_clips) and not self.stop \
                and time.time() < deadline:  # a data directory being rebuilt: too few clips to train on yet
            print(f"[campaign] {len(pool.clips)} training clips, fewer than --min-clips {a.min_clips}: rendering "
                  f"before training", flush=True)
            self.render_more(min(len(pool.names) + 4 * a.render_clips, a.min_clips))
            if not pool.refresh(Path(a.data), a.max_train_clips):
                break  # the renderer adds none: train on what there is
        self.state["train_clips"] = len(pool.clips)
        precision = self._resolve_precision(pool, extra)
        c0 = time.process_time()
        last_render = self.state["step"]
        max_steps = a.max_steps
        if a.decay_steps > 0 or self.state.get("decay"):  # a decay branch: resumed, it goes on with its decay
            decay = self.state.setdefault("decay", {"from": self.state["step"], "steps": int(a.decay_steps)})
            max_steps = min(max_steps, decay["from"] + decay["steps"])
            print(f"[campaign] decay branch: the learning rate falls to 0 from step {decay['from']} to "
                  f"{decay['from'] + decay['steps']}", flush=True)
        if a.zoom_p:
            self.state.setdefault("zoom_from", self.state["step"])
        last_eval = None
        while not self.stop and time.time() < deadline and self.state["step"] < max_steps:
            step = self.state["step"]
            lr = a.lr * min(1.0, (step + 1) / a.warmup) * self._decay_factor(step)
            for g in self.opt.param_groups:
                g["lr"] = lr
            self.net.train()
            x, t = make_batch(pool, self.rng, a.clips, a.window, extra, a.extra_share, a.zoom_p)
            with autocast(precision):
                out = self.net(x, min(a.window, x.shape[0] // a.clips))
            ls = losses(out.float(), t, a.object_normal_weight, a.metallic_weight)
            self.opt.zero_grad(set_to_none=True)
            ls["total"].backward()
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), 1.0)
            self.opt.step()
            self.ema.update(self.net, step)
            self.state["step"] = step = step + 1
            self._steps_by_precision()[precision] += 1
            now = time.process_time()
            self.state["core_seconds"] += now - c0
            c0 = now
            if step % 25 == 0:
                print(f"[campaign] step {step} loss {ls['total'].item():.4f} (n {ls['normal'].item():.3f} "
                      f"a {ls['albedo'].item():.3f} d {ls['depth'].item():.3f} r {ls['roughness'].item():.3f} "
                      f"m {ls['metallic'].item():.3f}) lr {lr:.2e}", flush=True)
            if step in a.eval_at or (step > max(a.eval_at) and step % a.eval_every == 0):
                if len(tune) < a.eval_clips and tune_pool.refresh(Path(a.tune), a.eval_clips):
                    tune = _mark_floors(Path(a.tune), tune_pool)  # a split still being rendered: the curve's
                    # rows name how many clips they scored
                self.evaluate_and_record(tune)
                last_eval = step
                c0 = time.process_time()
            if step % a.ckpt_every == 0:
                self.save()
            if step - last_render >= a.render_every and len(pool.clips) < a.max_train_clips:
                if not a.no_render:
                    self.render_more(len(pool.names) + a.render_clips)
                pool.refresh(Path(a.data), a.max_train_clips)  # with --no-render: the clips rendered beside it
                if extra is not None:  # a directory still being rendered beside the campaign
                    extra.refresh(Path(a.extra_data), a.max_train_clips)
                last_render = step
                c0 = time.process_time()
            self.state["train_clips"] = len(pool.clips)
            if extra is not None:
                self.state["extra_clips"] = len(extra.clips)
        if self.state.get("decay") and self.state["step"] >= max_steps and last_eval != self.state["step"]:
            self.evaluate_and_record(tune)  # the decayed weights: the branch's figure
        self.save()
        return self.state

    def _decay_factor(self, step: int) -> float:
        d = self.state.get("decay")
        return 1.0 if not d else max(0.0, 1.0 - (step - d["from"]) / d["steps"])

    def _steps_by_precision(self) -> dict:
        # steps taken before the precision was recorded ran in float32
        return self.state.setdefault("steps_by_precision", {"fp32": self.state["step"], "bf16": 0})

    def _resolve_precision(self, pool: ClipPool, extra: ClipPool | None) -> str:
        """``--precision auto``: bfloat16 autocast where it trains this network faster on this CPU
        (train/precision.py); the probe's time counts in the core-hours."""
        a = self.a
        w0 = time.time()
        x, _ = make_batch(pool, np.random.default_rng(a.seed + 1), a.clips, a.window, extra, a.extra_share)
        frames = min(a.window, x.shape[0] // a.clips)
        precision, how = choose_precision(a.precision, self.net, lambda net: net(x, frames))
        self.state["core_seconds"] += time.time() - w0
        self._steps_by_precision()
        self.state["precision"] = how
        print(f"[campaign] precision {precision} ({how})", flush=True)
        return precision

    def _on_signal(self, *_):
        self.stop = True


def _mark_floors(tune_dir: Path, pool: ClipPool) -> list[dict]:
    """Tuning clips with ``has_floor`` from their clip.json (a version-3 floor plane, or version 2)."""
    out = []
    for c in pool.clips:
        meta = json.loads((tune_dir / str(c["name"]) / "clip.json").read_text())
        planes = meta.get("synth", {}).get("planes")
        has_floor = planes is None or any(p["class"] in ("floor", "table") for p in planes)
        out.append(dict(c, has_floor=has_floor))
    return out


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M")


def write_curve_md(curve: Path, out: Path) -> None:
    """The learning curve as a Markdown table (tuning split, EMA weights)."""
    rows = [json.loads(l) for l in curve.read_text().splitlines() if l.strip()]
    lines = ["# Inverse campaign: learning curve (tuning split, EMA weights)", "",
             "`diffren train inverse-campaign` (train/inverse_campaign.py); each row is one evaluation. "
             "Normals in degrees (object pixels: floor, walls, table and backdrop left out), albedo si-PSNR in dB "
             "(sRGB, per-channel scale), relighting PSNR against the path-traced twins (the runtime's default "
             "relighting: albedo gain, the fast tier), metallic RMSE against predicting 0, roughness RMSE against the clip's "
             "mean, depth abs-rel after each frame's scale and shift.", "",
             "Without the geometry hint unless named; 'hint obj' is the object-pixel normal error on the clips "
             "whose cameras move enough for runtime/stages/multiview.py, with the hint / without it.", "",
             "| step | date (UTC) | core-h | train clips | normals obj | normals all | floorless obj | per-frame obj "
             "| hint obj (without) | albedo si | relight dB | metal (0) | rough (mean) | rough corr | depth | promoted |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v, pf, fl = r["video"], r.get("per_frame", {}), r.get("floorless", {})
        h, nh = r.get("hint"), r.get("no_hint_same_clips")
        hint = f"{h['normal_object_deg']:.2f} ({nh['normal_object_deg']:.2f})" if h else ""
        lines.append(
            f"| {r['step']} | {r['date']} | {r['core_hours']:.2f} | {r.get('train_clips', '')} | "
            f"{v['normal_object_deg']:.2f} | {v['normal_all_deg']:.2f} | {fl.get('normal_object_deg', float('nan')):.2f} "
            f"| {pf.get('normal_object_deg', float('nan')):.2f} | {hint} | {v['albedo_si_psnr']:.2f} | "
            f"{v.get('relight_psnr', float('nan')):.2f} | "
            f"{v['metallic_rmse']:.3f} ({v['metallic_rmse_zero']:.3f}) | {v['roughness_rmse']:.3f} "
            f"({v['roughness_rmse_mean']:.3f}) | {v['roughness_corr']:.2f} | {v['depth_absrel_ss']:.3f} | "
            f"{'yes' if r.get('promoted') else ''} |")
    v3 = [r["step"] for r in rows if r.get("hint_version", 1) >= 3]
    if v3 and v3[0] != rows[0]["step"]:
        lines += ["", f"The rows from step {v3[0]} on score 'hint obj' with the hints of the multi-view stage that meters "
                      "the clip's exposure itself and computes denser flows (train/inverse_campaign.py HINT_VERSION 3), "
                      "and the campaign has trained on those since its restart before that row; the earlier rows and "
                      "steps used the frames at their rendered exposure, where dark clips got almost none."]
    weighted = [r for r in rows if r.get("object_normal_weight", 0.0)]
    if weighted:
        w = weighted[0]
        prev = rows[rows.index(w) - 1]["step"] if rows.index(w) else 0
        lines += ["", f"The rows from step {w['step']} on come from training whose normals' loss weighs object pixels "
                      f"{1 + w['object_normal_weight']:g}× against floor, walls and backdrops (`--object-normal-weight "
                      f"{w['object_normal_weight']:g}`, from step {prev})."]
    renderers = [r.get("renderer") for r in rows]
    for k in range(1, len(rows)):
        if renderers[k - 1] and renderers[k] and renderers[k] != renderers[k - 1]:  # None: not recorded
            lines += ["", f"From step {rows[k]['step']} on the relighting column is scored by another forward renderer "
                          f"(`{renderers[k]}`, train/inverse_campaign.py renderer_id): compare it within one renderer "
                          "(the campaign scores its best weights again when the renderer changes)."]
    metal = [r for r in rows if r.get("metallic_weight", METALLIC_WEIGHT) != METALLIC_WEIGHT]
    if metal:
        lines += ["", f"The rows from step {metal[0]['step']} on come from training with the metallic classification "
                      f"weighted {metal[0]['metallic_weight']:g} (`--metallic-weight`; default {METALLIC_WEIGHT:g})."]
    zoomed = [r for r in rows if r.get("zoom_p")]
    if zoomed:
        lines += ["", f"The rows from step {zoomed[0]['step']} on come from training that shows "
                      f"{100 * zoomed[0]['zoom_p']:g} % of the windows through a longer lens (`--zoom-p "
                      f"{zoomed[0]['zoom_p']:g}`, from step {zoomed[0].get('zoom_from', '?')})."]
    if rows and rows[-1].get("steps_by_precision"):
        sp = rows[-1]["steps_by_precision"]
        lines += ["", f"Training steps to step {rows[-1]['step']} by the forward's precision (train/precision.py: "
                      f"bfloat16 autocast where the CPU trains faster with it): float32 {sp.get('fp32', 0)}, "
                      f"bfloat16 {sp.get('bf16', 0)}."]
    state = curve.parent / "last" / "state.json"
    for r in (json.loads(state.read_text()).get("rollbacks", []) if state.is_file() else []):
        lines += ["", f"At step {r['at']} ({r['date']}) the main line went back to the promoted weights of step "
                      f"{r['to']} (`--rollback-to-best`): {r['why']}."]
    shipped = curve.with_name("shipped.json")
    if shipped.is_file():  # the figure to beat: the shipped bundle's default decomposition, same clips
        b = json.loads(shipped.read_text())
        v, fl = b["video"], b.get("floorless", {})
        how = b.get("how", "latent det. path, post-stages, the clip's cameras")
        lines += ["", f"The shipped bundle's default decomposition ({how}) on "
                      f"the same {b['clips']} clips, {b['date']} (train/inverse_campaign.py score_shipped): normals obj "
                      f"{v['normal_object_deg']:.2f}°, all {v['normal_all_deg']:.2f}°, floorless obj "
                      f"{fl.get('normal_object_deg', float('nan')):.2f}°; albedo si {v['albedo_si_psnr']:.2f} dB; relight "
                      f"{v['relight_psnr']:.2f} dB; metal {v['metallic_rmse']:.3f} (0: {v['metallic_rmse_zero']:.3f}); "
                      f"rough {v['roughness_rmse']:.3f} (mean: {v['roughness_rmse_mean']:.3f}), corr "
                      f"{v['roughness_corr']:.2f}; depth {v['depth_absrel_ss']:.3f}."]
    out.parent.mkdir(parents=True, exist_ok=True)
    from .curve_plot import plot_curve

    png = plot_curve({"main line": rows}, out.with_suffix(".png"),
                     title=f"inverse campaign: tuning split, EMA weights ({_now()[:10]})")
    lines[2:2] = [f"![the learning curve]({png.name})", ""]
    out.write_text("\n".join(lines) + "\n")


def state_network(state_dir: Path, which: str = "best") -> tuple[PixelInverseNet, dict]:
    """A campaign state's EMA weights (``which``: ``best``, the promoted ones, or ``last``) as an eval-mode
    network of the state's config, and that directory's ``state.json``."""
    from safetensors.torch import load_file

    cfg = json.loads((state_dir / "last" / "state.json").read_text())["config"]
    net = PixelInverseNet(_config_from_dict(PixelInverseConfig, cfg))
    net.load_state_dict(load_file(str(state_dir / which / "ema.safetensors")))
    net.eval()
    return net, json.loads((state_dir / which / "state.json").read_text())


def report_heldout(state_dir: Path, split: Path, out_md: Path, threads: int = 1) -> dict:
    """The promoted weights and the shipped bundle's default decomposition on a held-out split (the same
    metrics as the learning curve, relighting against its twins), written as Markdown."""
    torch.set_num_threads(threads)
    net, best = state_network(state_dir, "best")
    pool = ClipPool(state_dir / f"cache_{split.name}")
    pool.refresh(split, 10 ** 6)
    clips = _mark_floors(split, pool)
    ours = evaluate(net, clips, relight=RelightScorer(split, threads=threads))
    shipped = score_shipped(clips, split, threads=threads)
    res = {"split": str(split), "clips": len(clips), "date": _now(), "step": best["step"], "campaign": ours,
           "shipped": shipped}
    rows = [("the campaign's network (step %d, EMA)" % best["step"], ours["video"], ours.get("floorless", {})),
            (f"the shipped bundle's default ({shipped['how']})", shipped["video"], shipped.get("floorless", {}))]
    lines = [f"# Inverse campaign: held-out split ({len(clips)} clips of {split.name}), {res['date']}", "",
             "`diffren train inverse-campaign --state DIR --data X --tune X --report-heldout SPLIT` "
             "(train/inverse_campaign.py report_heldout). Metrics as in curve.md; no geometry hint.", "",
             "| model | normals obj | normals all | floorless obj | albedo si / plain | relight dB | metal (0) "
             "| rough (mean) | rough corr | depth |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, v, fl in rows:
        lines.append(f"| {name} | {v['normal_object_deg']:.2f} | {v['normal_all_deg']:.2f} | "
                     f"{fl.get('normal_object_deg', float('nan')):.2f} | {v['albedo_si_psnr']:.2f} / "
                     f"{v.get('albedo_psnr', float('nan')):.2f} | "
                     f"{v.get('relight_psnr', float('nan')):.2f} | {v['metallic_rmse']:.3f} ({v['metallic_rmse_zero']:.3f}) "
                     f"| {v['roughness_rmse']:.3f} ({v['roughness_rmse_mean']:.3f}) | {v['roughness_corr']:.2f} | "
                     f"{v['depth_absrel_ss']:.3f} |")
    if "hint" in ours:
        lines += ["", f"With the geometry hint, on the {split.name} clips whose cameras move enough: normals obj "
                      f"{ours['hint']['normal_object_deg']:.2f}° (without: {ours['no_hint_same_clips']['normal_object_deg']:.2f}°)."]
    lines += ["", f"Per frame (the same weights, one frame at a time): normals obj "
                  f"{ours['per_frame']['normal_object_deg']:.2f}° (video: {ours['video']['normal_object_deg']:.2f}°)."]
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n".join(lines) + "\n")
    out_md.with_suffix(".json").write_text(json.dumps(res, indent=1))
    return res


def write_shipped(state_dir: Path, split: Path, bundle: str | None = None, threads: int = 1) -> Path:
    """A bundle's default decomposition (:func:`score_shipped`) on the tuning split, as
    ``state_dir/shipped.json``: the figure the campaign's network has to beat to be shipped."""
    pool = ClipPool(state_dir / "tune_cache")
    pool.refresh(split, 10 ** 6)
    res = score_shipped(_mark_floors(split, pool), split, bundle=bundle, threads=threads)
    if bundle:
        res["bundle"] = str(bundle)
    state_dir.mkdir(parents=True, exist_ok=True)
    (state_dir / "shipped.json").write_text(json.dumps(res, indent=1))
    return state_dir / "shipped.json"


def export_checkpoint(state_dir: Path, ckpt_dir: Path, which: str = "best") -> Path:
    """The promoted (``best``) or latest EMA weights as a ``pixel_inverse`` checkpoint (train/checkpoint.py)
    that ``diffren export`` puts in a bundle, with how they were trained."""
    from safetensors.torch import load_file

    from .checkpoint import save_checkpoint

    src = state_dir / which
    meta = json.loads((state_dir / "last" / "state.json").read_text())
    cfg = meta["config"]
    config = _config_from_dict(PixelInverseConfig, cfg)
    net = PixelInverseNet(config)
    net.load_state_dict(load_file(str(src / "ema.safetensors")))
    info = json.loads((src / "state.json").read_text()) if (src / "state.json").is_file() else {"step": meta["step"]}
    step = int(info.get("step", meta["step"]))
    hours = round(meta["core_seconds"] / 3600, 3)  # the campaign's so far; the curve has them at the step's figures
    curve = state_dir / "curve.jsonl"
    for line in (curve.read_text().splitlines() if curve.is_file() and which == "best" else []):
        row = json.loads(line)
        if int(row.get("step", -1)) == step and "core_hours" in row:
            hours = row["core_hours"]
    extra = {"command": "diffren train inverse-campaign", "campaign_step": step,
             "core_hours": hours, "args": meta.get("args"),
             "tuning": info.get("metrics"), "exposure_reference": EXPOSURE_REFERENCE}
    return save_checkpoint(ckpt_dir, "pixel_inverse", net, config, extra)


def rollback_to_best(state_dir: Path, why: str) -> dict:
    """The main line goes on from the promoted weights: ``last``'s network and EMA become ``best``'s, the
    optimiser state goes (its moments belong to the weights left behind), and the state records the rollback
    (``rollbacks``: at which step, to which, why). The step count and the core-hours go on: the steps
    trained since the best were spent."""
    from safetensors.torch import load_file, save_file

    last, best = state_dir / "last", state_dir / "best" / "ema.safetensors"
    st = json.loads((last / "state.json").read_text())
    if not st.get("best") or not best.is_file():
        raise DiffrenError(f"{state_dir}: no promoted weights to go back to")
    w = load_file(str(best))
    for name in ("model.safetensors", "ema.safetensors"):
        save_file({k: v.contiguous() for k, v in w.items()}, str(last / name))
    (last / "optim.pt").unlink(missing_ok=True)
    st.setdefault("rollbacks", []).append({"at": st["step"], "to": st["best"]["step"], "why": why, "date": _now()})
    (last / "state.json").write_text(json.dumps(st, indent=1, default=str))
    return st


def export_resume(state_dir: Path, out: Path) -> Path:
    """The committed resume point: the EMA weights as float16 (half the bytes that stay in git's history;
    a resumed campaign trains on from them in float32), the state JSON and the learning curve (no
    optimiser state: the budget)."""
    import shutil

    from safetensors.torch import load_file, save_file

    last = state_dir / "last"
    out.mkdir(parents=True, exist_ok=True)
    w = load_file(str(last / "ema.safetensors"))
    save_file({k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in w.items()},
              str(out / "ema.safetensors"))
    st = json.loads((last / "state.json").read_text())
    st.pop("rng", None)
    (out / "state.json").write_text(json.dumps(st, indent=1))
    for name in ("curve.jsonl", "shipped.json"):  # the learning curve and the figure to beat
        if (state_dir / name).is_file():
            shutil.copy(state_dir / name, out / name)
    best = st.get("best") or {}
    (out / "best.safetensors").unlink(missing_ok=True)
    if best and best.get("step") != st["step"] and (state_dir / "best" / "ema.safetensors").is_file():
        # the promoted weights, so that a resume on another machine can still ship them
        b = load_file(str(state_dir / "best" / "ema.safetensors"))
        save_file({k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in b.items()},
                  str(out / "best.safetensors"))
    return out


if __name__ == "__main__":
    from .campaign_cli import add_parser, run_cli

    ap = argparse.ArgumentParser(prog="python -m diffren.train.inverse_campaign")
    add_parser(ap.add_subparsers(dest="cmd", required=True))
    sys.exit(run_cli(ap.parse_args(["inverse-campaign", *sys.argv[1:]])))
