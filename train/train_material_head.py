"""Train the inverse renderer's material head (train/material_head.py; issue 12: albedo, roughness and metallic).

``diffren train material-cache --data DIR --bundle BUNDLE --cache CACHE`` runs the deployed det.
networks' pass of BUNDLE on every clip (runtime/decompose.py ``Decompose._estimate``: the frames
exposure-normalised, the RGB latent, the det. one-step model, the bundle's G-buffer decoder; no
refinement or post-stage, the coverage given) and stores per clip the normalised frames, the
coverage, the estimate (the material head's input) and the true albedo, roughness and metallic.
The clips must be ones the bundle was not trained on: the head learns to correct the networks'
errors on clips they have not seen, which is what it meets on a user's footage.

``diffren train material-head --cache CACHE --out CKPT_DIR`` fits the head with Table 3's own score
as the loss: per buffer (the albedo's sRGB code, roughness, metallic), the mean over clips of each
clip's RMSE on covered pixels (:func:`clip_rmse_loss`). Whole clips (the head pools over frames and the frame),
Adam, cosine decay, EMA; mirrored clips with p = 1/2 (the normal's x negated).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from diffren.runtime.errors import DiffrenError
from diffren.runtime.models.materials import HEAD_BUFFERS, HEAD_OUTPUTS, head_inputs, input_channel

from .guided_common import cache_files, fill_cache, fit

NAME = "material_head"


def build_cache(data, bundle, cache, threads: int = 1, max_clips: int | None = None, show_progress: bool = True,
                shard: tuple[int, int] = (0, 1)) -> dict:
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.eval.evaluate import list_clips
    from diffren.runtime.io.formats import GBUFFERS, read_clip
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(bundle, threads=threads))
    dirs = list_clips(data)[:max_clips]
    info = {"data": str(data), "bundle": str(bundle), "clips": len(dirs),
            "rgb_exposure_reference": r.decomposer.exposure_reference}

    def arrays_of(_k: int, d: Path) -> dict:
        clip = read_clip(d, load_env=False)
        rgb, a = clip.buffers["rgb"], clip.buffers["alpha"]
        k = r.decomposer.exposure_factor(rgb)
        rgb_n = rgb * np.float32(k)
        est, _ = r.decomposer._estimate(rgb_n, a, None, sampled=list(GBUFFERS), steps=1, sampler="euler", seed=0,
                                        det=True)
        surf = lambda b: np.where(a > 1e-4, clip.buffers[b] / np.maximum(a, 1e-4), 0.0)  # noqa: E731
        arrays = {"rgb": np.clip(rgb_n, 0, 65504).astype(np.float16), "alpha": a.astype(np.float16),
                  "k": np.float64(k)}
        for b in GBUFFERS:
            arrays[f"est_{b}"] = est[b].astype(np.float16)
        for b in HEAD_BUFFERS:
            arrays[f"gt_{b}"] = surf(b).astype(np.float16)
        return arrays

    return fill_cache(Path(cache), dirs, info, arrays_of, "material cache", show_progress, shard)


def load_clip(f: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One cached clip → (head input ``[F, C, H, W]`` f16, target ``[F, 5, H, W]`` f16 in the head's output
    codes (runtime/materials.py HEAD_OUTPUTS: the albedo's sRGB, roughness, metallic), mask ``[F, 1, H, W]``
    bool (true coverage > 0.5), the estimate in the same codes ``[F, 5, H, W]`` f16)."""
    from diffren.runtime.encodings import srgb_encode
    from diffren.runtime.io.formats import GBUFFERS

    z = np.load(f)
    est = {b: np.asarray(z[f"est_{b}"], np.float32) for b in GBUFFERS}
    a = np.asarray(z["alpha"], np.float32)
    x = head_inputs(np.asarray(z["rgb"], np.float32), a, est)

    def codes(get) -> np.ndarray:
        parts = [srgb_encode(np.clip(get(b), 0, 1)) if b == "albedo" else get(b) for b in HEAD_BUFFERS]
        return np.concatenate(parts, -1).transpose(0, 3, 1, 2).astype(np.float16)

    tgt = codes(lambda b: np.asarray(z[f"gt_{b}"], np.float32))
    e = codes(lambda b: np.clip(est[b], 0, 1))
    return x.astype(np.float16), tgt, (a.transpose(0, 3, 1, 2) > 0.5), e


class ClipSampler:
    def __init__(self, files: list[Path]):
        if not files:
            raise DiffrenError("material cache: no clips")
        self.clips = [load_clip(f) for f in files]
        self.nx = input_channel("normal")  # the normal's x

    def sample(self, batch: int, frames: int, rng: np.random.Generator):
        X, T, M = [], [], []
        for _ in range(batch):
            x, t, m, _ = self.clips[int(rng.integers(len(self.clips)))]
            F = x.shape[0]
            n = min(frames, F)
            f0 = int(rng.integers(F - n + 1))
            x, t, m = x[f0:f0 + n], t[f0:f0 + n], m[f0:f0 + n]
            if rng.random() < 0.5:  # mirrored left-right: the normal's x changes sign
                x, t, m = x[..., ::-1].copy(), t[..., ::-1], m[..., ::-1]
                x[:, self.nx] = -x[:, self.nx]
            X.append(x), T.append(t), M.append(m)
        as_t = lambda a, dt=np.float32: torch.from_numpy(np.ascontiguousarray(np.stack(a), dt))  # noqa: E731
        return as_t(X), as_t(T), as_t(M)


def output_layout(channels: int) -> list[tuple[str, slice, slice]]:
    """(buffer, its channels in a head output of ``channels`` channels, in the 5-channel target)."""
    from diffren.runtime.models.materials import head_outputs

    out, j = [], 0
    full = {b: k for b, k in zip(HEAD_BUFFERS, np.cumsum([0] + [c for _, c in HEAD_OUTPUTS])[:-1])}
    for b, c in head_outputs(channels):
        out.append((b, slice(j, j + c), slice(int(full[b]), int(full[b]) + c)))
        j += c
    return out


def clip_rmse_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Table 3's own score as the loss: the sum over the head's buffers of the mean over the batch's clips of
    each clip's RMSE on covered pixels (``target``: all five codes). Against a pooled MSE it weighs every clip
    alike, so the head does not trade the many clips the estimate already gets right (e.g. no metal, said so)
    for a hedge on the few it gets wrong: measured, a pooled MSE improved the pooled metallic RMSE of the
    tuning split and worsened its mean over clips (0.222 → 0.243 at 750 steps)."""
    m = mask.float()
    per_clip = m.sum(dim=(1, 2, 3, 4)).clamp_min(1.0)
    loss = pred.new_zeros(())
    for _, sp, st in output_layout(pred.shape[2]):
        se = ((pred[:, :, sp] - target[:, :, st]) ** 2 * m).sum(dim=(1, 2, 3, 4))
        loss = loss + torch.sqrt(se / (per_clip * (sp.stop - sp.start)) + 1e-4).mean()
    return loss


@torch.no_grad()
def evaluate(model, clips) -> dict:
    """Per buffer, the mean over clips (as Table 3) of the RMSE on covered pixels, of the estimate and of the
    head; for the albedo (its sRGB code, as Table 3 scores it) the PSNR."""
    from diffren.runtime.models.materials import MULTIPLE, pad_to

    model.eval()
    rows = []
    for x, t, m, e in clips:
        xp, (H, W) = pad_to(np.asarray(x, np.float32), MULTIPLE)
        y = model(torch.from_numpy(xp)[None])[0, :, :, :H, :W].numpy()
        t, e = np.asarray(t, np.float32), np.asarray(e, np.float32)
        mm = m[:, 0]
        row = {}
        for b, sp, st in output_layout(y.shape[1]):
            for who, v in (("estimate", e[:, st]), ("head", y[:, sp])):
                mse = float(((v - t[:, st]) ** 2).transpose(0, 2, 3, 1)[mm].mean())
                row[f"{b}_{who}_rmse"] = mse ** 0.5
                if b == "albedo":
                    row[f"albedo_{who}_psnr"] = -10.0 * np.log10(max(mse, 1e-12))
        rows.append(row)
    keys = rows[0].keys() if rows else []
    return {k: float(np.mean([r[k] for r in rows])) for k in keys} | {"clips": len(clips)}


@dataclass
class MaterialHeadTrainArgs:
    cache: str
    out: str
    eval_cache: str | None = None
    steps: int = 3000
    seed: int = 0
    batch: int = 2
    frames: int = 8
    lr: float = 1e-3
    threads: int = 1
    small: bool = False
    temporal: bool = True
    albedo: bool = True
    ckpt_every: int = 250
    max_clips: int | None = None
    ema: float = 0.999
    warmup: int = 100
    holdout: int = 24
    log_every: int = 10
    command: list | None = None
    progress: bool = True


def train_material_head(a: MaterialHeadTrainArgs) -> dict:
    """Fit the head on ``a.cache`` (one material cache, or several separated by commas) with the guided
    decoders' loop (train/guided_common.py fit: EMA, resumable state, CSV log, checkpoints); the report is
    :func:`evaluate` on ``a.eval_cache`` (or the cache's last clips)."""
    from .material_head import MaterialHead, MaterialHeadConfig, small_config

    caches = [c for c in str(a.cache).split(",") if c]  # several caches (e.g. clips of several seeds) train together
    train_files, eval_files, info = cache_files(dataclasses.replace(a, cache=caches[0]), "material-cache")
    for extra_cache in caches[1:]:
        more, _, more_info = cache_files(dataclasses.replace(a, cache=extra_cache, eval_cache=a.eval_cache or extra_cache),
                                         "material-cache")
        if more_info.get("bundle") != info.get("bundle"):
            raise DiffrenError(f"{extra_cache}: made with bundle {more_info.get('bundle')}, {caches[0]} with "
                               f"{info.get('bundle')}")
        train_files += more
    train_files = train_files[:a.max_clips]
    t_load = time.perf_counter()
    sampler = ClipSampler(train_files)
    held = [load_clip(f) for f in eval_files]
    print(f"material head: {len(train_files)} training clips, {len(held)} held out "
          f"(loaded in {time.perf_counter() - t_load:.0f} s)", flush=True)
    config = small_config() if a.small else MaterialHeadConfig(temporal=a.temporal, out_channels=5 if a.albedo else 2)

    def batch_loss(model, rng):
        x, t, m = sampler.sample(a.batch, a.frames, rng)
        return clip_rmse_loss(model(x), t, m)

    extra = {"cache_info": info, "train_clips": len(train_files), "eval_clips": len(held),
             "rgb_exposure_reference": info.get("rgb_exposure_reference")}
    return fit(NAME, a, config, batch_loss, lambda ema: evaluate(ema, held), extra,
               lambda step, report: {"step": step, **report}, make_model=MaterialHead)
