"""What the two guided-decoder trainers share (train/train_guided_decoder.py, train/train_guided_gbuffer.py):
the cache files and their split, atomic cache writes, aligned random crops, the learning-rate
schedule, and the training loop itself (EMA of the weights, resumable state, CSV log, checkpoints)."""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import atomic_write_bytes

from .ema import EMA
from .train_vae import (
    CSVLog, _jsonable, load_state, optimizer_step, progress, restore_run_state, rng_state, run_info, save_state,
    set_threads,
)


def cache_files(a, build_cmd: str) -> tuple[list[Path], list[Path], dict]:
    """(training files, held-out files, cache.json) of ``a.cache``: every clip for training and
    ``a.eval_cache``'s for the report, or the cache's last ``a.holdout`` clips held out."""
    cache = Path(a.cache)
    files = sorted(cache.glob("clip_*.npz"))
    if len(files) < 2:
        raise DiffrenError(f"{cache}: needs at least 2 cached clips (run `diffren train {build_cmd}`)")
    if a.eval_cache:
        train_files, eval_files = files, sorted(Path(a.eval_cache).glob("clip_*.npz"))
        if not eval_files:
            raise DiffrenError(f"{a.eval_cache}: no cached clips")
    else:
        hold = min(a.holdout, max(1, len(files) // 10))
        train_files, eval_files = files[:-hold], files[-hold:]
    if not (cache / "cache.json").is_file():
        raise DiffrenError(f"{cache}: no cache.json (build it with `diffren train {build_cmd}`)")
    return train_files, eval_files, json.loads((cache / "cache.json").read_text())


def save_npz_atomic(dst: Path, arrays: dict) -> None:
    tmp = dst.with_name(f".{dst.stem}.tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(dst)


def fill_cache(cache: Path, dirs: list[Path], info: dict, arrays_of: Callable[[int, Path], dict], desc: str,
               show_progress: bool = True, shard: tuple[int, int] = (0, 1)) -> dict:
    """The resumable cache loop of both guided caches: ``cache.json`` (``info``) first, since a
    trainer may start on a growing cache; then ``NAME.npz`` = ``arrays_of(k, dir)`` for the k-th
    clip directory not cached yet, written atomically; ``info`` with the count of new clips.
    ``shard`` = (i, n): only the clips k with k % n == i (n processes fill one cache together;
    what a clip gets depends on k, not on the sharding)."""
    cache.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(cache / "cache.json", json.dumps(info, indent=1).encode())
    i, n = shard
    todo = [(k, d) for k, d in enumerate(dirs) if k % n == i]
    bar = progress(len(todo), 0, desc) if show_progress else None
    new = 0
    for k, d in todo:
        dst = cache / f"{d.name}.npz"
        if not dst.is_file():
            save_npz_atomic(dst, arrays_of(k, d))
            new += 1
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    info = {**info, "new": new}
    atomic_write_bytes(cache / "cache.json", json.dumps(info, indent=1).encode())
    return info


def crop_origin(rng: np.random.Generator, h: int, w: int, d: int, crop: int) -> tuple[int, int, int]:
    """A random crop aligned to the latent grid: (y, x, size) in latent cells of a ``h × w``
    latent whose images are ``d`` times larger; ``crop`` pixels (0: the whole frame)."""
    cl = min(crop // d, h, w) if crop else min(h, w)
    return int(rng.integers(h - cl + 1)), int(rng.integers(w - cl + 1)), cl


def cosine_lr(step: int, a) -> float:
    """Linear warm-up over ``a.warmup`` steps, then cosine decay to 5 % of ``a.lr`` at ``a.steps``."""
    warm = min(1.0, (step + 1) / max(1, a.warmup))
    t = min(1.0, step / max(1, a.steps))
    return a.lr * warm * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * t)))


def fit(name: str, a, config, batch_loss: Callable, evaluate: Callable, extra: dict,
        eval_report: Callable[[int, dict], dict], make_model: Callable | None = None) -> dict:
    """Train ``GuidedDecoder(config)`` (or resume it from ``a.out``; or, with ``a.init``, fine-tune
    the checkpoint ``a.init/NAME``) for ``a.steps`` steps. ``make_model(config)`` builds a fresh model
    (default ``GuidedDecoder``; the material head's trainer passes its own class).

    ``batch_loss(model, rng)`` → the loss of one batch; ``evaluate(ema)`` → the held-out report
    (at the end); ``extra``: recorded in every checkpoint; ``eval_report(step, report)`` → the
    content of ``NAME.eval.json``. The checkpoint holds the EMA of the weights."""
    from .checkpoint import load_checkpoint, save_checkpoint
    from .guided_decoder import GuidedDecoder

    set_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    state = load_state(out, name)
    step = 0
    if state is not None:
        _, config, _ = load_checkpoint(out, name)
    init = getattr(a, "init", None)
    if state is None and init:  # fine-tune: weights and configuration of a checkpoint
        if not (Path(init) / f"{name}.json").is_file():
            raise DiffrenError(f"--init {init}: no {name}.json")
        model, config, _ = load_checkpoint(Path(init), name)
        grow = getattr(a, "latent_blocks", None)
        if grow and grow != config.latent_blocks:  # more blocks at H/8, identity at the start
            from .guided_decoder import grow_latent_blocks

            model = grow_latent_blocks(model, grow)
            config = model.config
    else:
        model = (make_model or GuidedDecoder)(config)
    if state is not None:
        model.load_state_dict(state["model"])
        step = int(state["step"])
    ema = EMA(model, a.ema)
    if state is not None and "ema" in state:
        ema.model.load_state_dict(state["ema"])
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    restore_run_state(state, opt, rng)
    logf = CSVLog(out / f"{name}.log.csv", ["step", "loss", "lr", "sec_per_step", "time"], step)
    info = run_info(a.command, str(a.cache), a.steps, a.seed, trainer=name, args=_jsonable(asdict(a)))

    def checkpoint(final: bool = False) -> dict:
        rec = {**info, "step": step, **extra}
        if final:
            rec["eval"] = evaluate(ema.model)
            (out / f"{name}.eval.json").write_text(json.dumps(eval_report(step, rec["eval"]), indent=1))
        save_state(out, name, {"step": step, "model": model.state_dict(), "ema": ema.model.state_dict(),
                               "optimizer": opt.state_dict(), "rng": rng_state(rng), "torch_rng": torch.get_rng_state()})
        save_checkpoint(out, name, ema.model, config, rec)
        return rec

    model.train()
    t_start, t_last, n_last, times = time.perf_counter(), time.perf_counter(), 0, []
    bar = progress(a.steps, step, name) if a.progress else None
    while step < a.steps:
        t0 = time.perf_counter()
        lr = cosine_lr(step, a)
        for g in opt.param_groups:
            g["lr"] = lr
        loss = batch_loss(model, rng)
        optimizer_step(opt, loss, name.replace("_", " "), step)
        ema.update(model, step)
        step += 1
        times.append(time.perf_counter() - t0)
        n_last += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        if step % a.log_every == 0 or step == a.steps:
            now = time.perf_counter()
            logf.write({"step": step, "loss": loss.item(), "lr": lr, "sec_per_step": (now - t_last) / n_last,
                        "time": time.time()})
            t_last, n_last = now, 0
        if step % a.ckpt_every == 0 and step < a.steps:
            checkpoint()
    if bar is not None:
        bar.close()
    rec = checkpoint(final=True)
    return {"step": step, "sec_per_step": float(np.median(times)) if times else None,
            "seconds": time.perf_counter() - t_start, "eval": rec.get("eval")}
