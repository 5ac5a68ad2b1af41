"""Train the forward renderer's full-resolution guided decoder (train/guided_decoder.py).

Two steps, each resumable:

``diffren train guided-cache --data DIR --bundle BUNDLE --cache CACHE`` runs the *deployed*
forward path of BUNDLE on every clip of DIR exactly as ``diffren render`` does up to the
decoder (runtime/render.py :meth:`Render.sample_latent`: env map exposure-normalised, G-buffer
and env encodings, the forward UNet sampled with Euler × ``steps``, seeded per clip), and
stores per clip: the denoised latent, the guide (radiance hints + G-buffers of the
normalised env, runtime/hints.py :func:`guided_inputs`) and the target (the path-traced
frame at the same normalised exposure, tone-mapped). Every ``extra_every``-th clip also gets
the latent of ``extra_steps`` steps, so the decoder learns the latents of the slower tiers
too. The decoder thus trains on the latents it will decode, errors included, not on clean
VAE latents of the truth. ``hint_qualities`` (e.g. ``12x24,48x24``): clip k's hints are computed
at the (k mod n)-th (runtime/hints.py HintQuality; recorded per clip), so the decoder learns the
hints of every quality tier; default: the runtime's DEFAULT_HINT_QUALITY. ``shard`` (i, n): this
process fills clips k ≡ i (mod n) only.

``diffren train guided-decoder --cache CACHE --out CKPT_DIR`` fits the decoder: random
frames, random aligned crops (``crop`` pixels, ``crop/8`` latents), L1 in the tone-mapped
display space (where every PSNR of the project is measured) plus an L1 on image gradients
(edges, checkers), Adam with warm-up and cosine decay, an EMA of the weights (the
checkpoint holds the EMA). The report ``guided_decoder.eval.json`` gives the held-out PSNR
of the decoder, of its starting point (the classic composite), and of the bundle's VAE
decoder on the same latents.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.errors import DiffrenError

from .guided_common import cache_files, crop_origin, fill_cache, fit

NAME = "guided_decoder"


# --------------------------------------------------------------------------- cache


def build_cache(data, bundle, cache, steps: int = 4, extra_steps: int = 15, extra_every: int = 3,
                threads: int = 1, seed: int = 0, max_clips: int | None = None, show_progress: bool = True,
                hint_qualities: list | None = None, shard: tuple[int, int] = (0, 1)) -> dict:
    """Latent, guide and target of every clip of ``data`` under ``bundle`` → ``cache/NAME.npz`` (resumable)."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.encodings import tonemap
    from diffren.runtime.eval.evaluate import list_clips
    from diffren.runtime.io.formats import GBUFFERS, read_clip
    from diffren.runtime.shading.hints import DEFAULT_HINT_QUALITY
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(bundle, threads=threads))
    dirs = list_clips(data)[:max_clips]
    info = {"data": str(data), "bundle": str(bundle), "clips": len(dirs), "steps": steps,
            "extra_steps": extra_steps, "extra_every": extra_every, "seed": seed,
            "exposure_reference": r.exposure_reference}
    qualities = list(hint_qualities or [DEFAULT_HINT_QUALITY])
    if hint_qualities:
        info["hint_qualities"] = [f"{q.lights}x{q.steps}" for q in qualities]

    def arrays_of(k: int, d: Path) -> dict:
        clip = read_clip(d)
        gb = {b: clip.buffers[b] for b in (*GBUFFERS, "alpha") if b in clip.buffers}
        s = seed * 100003 + k
        q = qualities[k % len(qualities)]
        cond = r.encode_gbuffers(gb)
        lat, prep = r.sample_latent(gb, clip.env, clip.cameras, clip.env_to_world, steps=steps, seed=s, hints=True,
                                    gbuffer_cond=cond, hint_quality=q)
        arrays = {"latent": lat.astype(np.float32), "guide": prep.guide.astype(np.float16),
                  "target": tonemap(clip.buffers["rgb"] * np.float32(prep.k)).astype(np.float16),
                  "k": np.float64(prep.k), "steps": np.int64(steps),
                  "hint_lights": np.int64(q.lights), "hint_steps": np.int64(q.steps)}
        if extra_steps and k % max(1, extra_every) == 0:
            lat2, _ = r.sample_latent(gb, clip.env, clip.cameras, clip.env_to_world, steps=extra_steps, seed=s,
                                      hints=False, gbuffer_cond=cond)
            arrays["latent_extra"] = lat2.astype(np.float32)
        return arrays

    return fill_cache(Path(cache), dirs, info, arrays_of, "guided cache", show_progress, shard)


def subcell_shift(lat: np.ndarray, fy: float, fx: float) -> np.ndarray:
    """A latent ``[C, h+1, w+1]`` resampled bilinearly at the fractional cell offset ``(fy, fx)`` in [0, 1):
    ``[C, h, w]``, the latent of content moved by less than one cell."""
    a = (1.0 - fy) * lat[:, :-1] + fy * lat[:, 1:]
    return (1.0 - fx) * a[:, :, :-1] + fx * a[:, :, 1:]


class CacheSampler:
    """Random frames (with aligned crops) from a guided cache: (latent, guide, target) tensors.

    ``shift``: the share of crops that start at a random pixel inside a latent cell rather than on
    the latent grid, their latent resampled to that sub-cell offset (:func:`subcell_shift`). A clip
    panning by a few pixels a frame moves its content by fractions of a cell, which grid-aligned crops
    never show the decoder. (Measured on the v3 fine-tune: not what made its relit pan change more;
    runtime/assets/bundle/TRAINING.md, "guided_decoder on v3 scenes".)"""

    def __init__(self, files: list[Path], shift: float = 0.0):
        if not files:
            raise DiffrenError("guided cache: no clips")
        if not 0.0 <= shift <= 1.0:
            raise DiffrenError(f"sub-cell shift share must be in [0, 1], got {shift}")
        self.shift = float(shift)
        self.clips = []
        for f in files:
            z = np.load(f)
            lats = [z["latent"]] + ([z["latent_extra"]] if "latent_extra" in z.files else [])
            self.clips.append((lats, np.asarray(z["guide"]), np.asarray(z["target"])))

    def sample(self, batch: int, rng: np.random.Generator, crop: int):
        L, G, T = [], [], []
        for _ in range(batch):
            lats, guide, target = self.clips[int(rng.integers(len(self.clips)))]
            lat = lats[int(rng.integers(len(lats)))]
            f = int(rng.integers(lat.shape[0]))
            h, w = lat.shape[-2:]
            d = guide.shape[1] // h
            shifted = self.shift > 0.0 and rng.random() < self.shift
            # a shifted crop needs one spare cell below and right of it
            y, x, cl = crop_origin(rng, h - shifted, w - shifted, d, crop)
            oy, ox = (int(rng.integers(d)), int(rng.integers(d))) if shifted else (0, 0)
            if shifted:
                L.append(subcell_shift(lat[f, :, y:y + cl + 1, x:x + cl + 1], oy / d, ox / d))
            else:
                L.append(lat[f, :, y:y + cl, x:x + cl])
            py, px = d * y + oy, d * x + ox
            G.append(guide[f, py:py + d * cl, px:px + d * cl].transpose(2, 0, 1))
            T.append(target[f, py:py + d * cl, px:px + d * cl].transpose(2, 0, 1))
        as_t = lambda a: torch.from_numpy(np.ascontiguousarray(np.stack(a), np.float32))  # noqa: E731
        return as_t(L), as_t(G), as_t(T)


# --------------------------------------------------------------------------- training


@dataclass
class GuidedDecoderTrainArgs:
    cache: str  # guided cache directory (build_cache)
    out: str  # checkpoint directory (guided_decoder.*)
    steps: int = 4000
    seed: int = 0
    batch: int = 8
    crop: int = 64
    lr: float = 1e-3
    warmup: int = 200
    grad_weight: float = 0.5
    ema: float = 0.999
    threads: int | None = 1
    holdout: int = 24  # last clips of the cache held out for the report (when no eval_cache)
    eval_cache: str | None = None  # a guided cache of a held-out split (e.g. the eval seed): the report's clips
    small: bool = False
    init: str | None = None  # checkpoint directory to fine-tune from (its weights and configuration)
    ckpt_every: int = 500
    log_every: int = 10
    command: list[str] | None = None
    progress: bool = True
    shift: float = 0.0  # share of crops at a sub-cell offset (CacheSampler)


def _grad_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    dx = lambda t: t[..., :, 1:] - t[..., :, :-1]  # noqa: E731
    dy = lambda t: t[..., 1:, :] - t[..., :-1, :]  # noqa: E731
    return (dx(pred) - dx(target)).abs().mean() + (dy(pred) - dy(target)).abs().mean()


def loss_fn(pred: torch.Tensor, target: torch.Tensor, grad_weight: float) -> torch.Tensor:
    """L1 in the tone-mapped display space + ``grad_weight`` × L1 of the image gradients."""
    return (pred - target).abs().mean() + grad_weight * _grad_l1(pred, target)


@torch.no_grad()
def evaluate(model, files: list[Path], vae_decode=None) -> dict:
    """Held-out PSNR (dB, tone-mapped) of the decoder, of the classic composite it starts
    from, and (``vae_decode``: scaled latents → tone-mapped frames) of the VAE decoder."""
    model.eval()
    vals = {"guided": [], "guided_extra_steps": [], "composite": [], "vae": []}
    for f in files:
        z = np.load(f)
        lat, guide, target = z["latent"], np.asarray(z["guide"], np.float32), np.asarray(z["target"], np.float32)
        g = torch.from_numpy(guide.transpose(0, 3, 1, 2).copy())
        t = target.transpose(0, 3, 1, 2)
        y = model(torch.from_numpy(lat), g).numpy()
        mse = lambda a: float(np.mean((a - t) ** 2))  # noqa: E731
        vals["guided"].append(mse(y))
        vals["composite"].append(mse(g[:, :3].numpy()))
        if "latent_extra" in z.files:
            vals["guided_extra_steps"].append(mse(model(torch.from_numpy(z["latent_extra"]), g).numpy()))
        if vae_decode is not None:
            vals["vae"].append(mse(vae_decode(lat)))
    model.train()
    return {k: float(np.mean([-10 * np.log10(max(m, 1e-12)) for m in v])) for k, v in vals.items() if v}


def train_guided_decoder(a: GuidedDecoderTrainArgs) -> dict:
    from .guided_decoder import GuidedDecoderConfig, small_config

    if a.crop and a.crop % 8:
        raise DiffrenError(f"--crop must be a multiple of 8, got {a.crop}")
    train_files, eval_files, info_cache = cache_files(a, "guided-cache")
    if not info_cache.get("exposure_reference"):
        raise DiffrenError(f"{a.cache}: made with a bundle that has no exposure_reference; the guided decoder "
                           f"learns the normalised exposure (set the bundle manifest's exposure_reference)")
    sampler = CacheSampler(train_files, a.shift)

    def batch_loss(model, rng):
        lat, guide, target = sampler.sample(a.batch, rng, a.crop)
        return loss_fn(model(lat, guide), target, a.grad_weight)

    extra = {"cache": info_cache, "train_clips": len(train_files), "eval_clips": [f.stem for f in eval_files],
             "exposure_reference": info_cache.get("exposure_reference"), "subcell_shift": a.shift}
    return fit(NAME, a, small_config() if a.small else GuidedDecoderConfig(), batch_loss,
               lambda ema: evaluate(ema, eval_files), extra,
               lambda step, ev: {"step": step, "psnr": ev, "clips": extra["eval_clips"]})
