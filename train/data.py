"""Training data: clip directories → compact caches of encoded images and of VAE latents.

Reading a clip's EXRs and computing its encodings is slow (seconds per clip), so both are
done once and stored in a *cache*: a directory holding one ``.npy`` per kind (memory-mapped
when read) and ``index.json`` listing the clips (their rows, which kinds they carry, a
fingerprint of their source files, per-clip metadata such as the depth range).

Kinds (:data:`KINDS`), every one a 3-channel image in [−1, 1] made by the runtime's
encodings (one definition serves training and deployment):

* ``rgb``: :func:`runtime.encodings.rgb_encode` of the HDR frame,
* the five G-buffers in :data:`runtime.formats.GBUFFERS` order: :func:`gbuffer_encode`
  (depth normalised per clip by :func:`depth_range` over covered pixels),
* ``env_ldr``, ``env_log``, ``env_dir``: :func:`env_encodings` of the clip's env map for
  each frame (its camera and ``env_to_world``), squeezed to the frame resolution.

The *image cache* stores them as float16 ``[N, 3, H, W]`` (N = all frames of all clips) and
``alpha`` as float16 ``[N, 1, H, W]``. The *latent cache* stores, for the same clips,
float32 scaled latents ``[N, 4, h, w]`` (VAE posterior mean × latent_scale), so denoiser
training never runs the VAE encoder.

Both caches are incremental: rebuilding reuses the rows of every clip whose fingerprint
is unchanged, so new clips from a running generator are added cheaply. A cache is built
in a temporary sibling directory and renamed into place when complete.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from diffren.runtime.contract import ENV_CHANNELS, FORWARD_COND_CHANNELS, LATENT_CHANNELS
from diffren.runtime.encodings import ENV_ENCODINGS, depth_range, env_encodings, gbuffer_encode, rgb_encode
from diffren.runtime.errors import ClipError, DiffrenError
from diffren.runtime.io.formats import GBUFFERS, Clip, read_clip, replace_dir

ENV_KINDS: tuple[str, ...] = tuple(f"env_{e}" for e in ENV_ENCODINGS)  # env_ldr, env_log, env_dir
#: Every image kind the VAE sees, in a fixed order (cache files are named after them).
KINDS: tuple[str, ...] = ("rgb",) + GBUFFERS + ENV_KINDS

IMAGE_CACHE_FORMAT = "diffren-image-cache/1"
LATENT_CACHE_FORMAT = "diffren-latent-cache/1"


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- clips → encoded images


def list_clips(data_dir: str | os.PathLike) -> list[Path]:
    """Clip directories (holding ``clip.json``) directly under ``data_dir``, sorted by name.

    Hidden entries (a writer's temporary ``.name.tmp-…`` directories) are skipped.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DiffrenError(f"{data_dir}: data directory not found")
    return sorted(p for p in data_dir.iterdir() if not p.name.startswith(".") and (p / "clip.json").is_file())


def clip_fingerprint(clip_dir: Path) -> str:
    """Identity of a clip's source files: clip.json bytes + name/size/mtime of every file."""
    h = hashlib.sha1()
    h.update((clip_dir / "clip.json").read_bytes())
    for p in sorted(clip_dir.iterdir()):
        if p.is_file():
            st = p.stat()
            h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def _chw(a: np.ndarray) -> np.ndarray:
    """[F, H, W, C] → [F, C, H, W] float32."""
    return np.ascontiguousarray(np.moveaxis(np.asarray(a, np.float32), -1, 1))


def encode_clip(clip: Clip) -> tuple[dict[str, np.ndarray], dict]:
    """Every kind a clip provides as ``[F, 3, H, W]`` float32 in [−1, 1], plus metadata.

    Kinds whose source buffer (or env map) the clip lacks are absent from the result.
    ``alpha`` (``[F, 1, H, W]``) is included when the clip has it.
    """
    F, H, W = clip.frames, clip.height, clip.width
    out: dict[str, np.ndarray] = {}
    meta: dict = {"frames": F, "height": H, "width": W}
    alpha = clip.buffers.get("alpha")
    if "rgb" in clip.buffers:
        out["rgb"] = _chw(rgb_encode(clip.buffers["rgb"]))
    for g in GBUFFERS:
        if g not in clip.buffers:
            continue
        if g == "depth":
            near, far = depth_range(clip.buffers["depth"], alpha)
            meta["depth_near_far"] = [near, far]
            out[g] = _chw(gbuffer_encode(g, clip.buffers[g], (near, far), alpha))
        else:
            out[g] = _chw(gbuffer_encode(g, clip.buffers[g]))
    if clip.env is not None:
        per = {k: [] for k in ENV_KINDS}
        for f in range(F):
            enc = env_encodings(clip.env, H, W, clip.cameras[f].cam_to_world, clip.env_rotation(f))
            for e in ENV_ENCODINGS:
                per[f"env_{e}"].append(enc[e])
        for k, v in per.items():
            out[k] = _chw(np.stack(v))
    if alpha is not None:
        out["alpha"] = _chw(alpha)
    for k, a in out.items():
        if not np.all(np.isfinite(a)):
            raise ClipError(f"{clip.path}: encoded '{k}' holds NaN/Inf")
    return out, meta


def _read_and_encode(clip_dir: str) -> tuple[str, dict | None, dict | None, str | None, float]:
    """Worker: (clip_dir, arrays, meta, error, seconds). Errors are returned, not raised."""
    t0 = time.perf_counter()
    try:
        arrays, meta = encode_clip(read_clip(clip_dir))
        arrays = {k: v.astype(np.float16) for k, v in arrays.items()}
        return clip_dir, arrays, meta, None, time.perf_counter() - t0
    except (ClipError, OSError, ValueError) as e:
        return clip_dir, None, None, f"{type(e).__name__}: {e}", time.perf_counter() - t0


# --------------------------------------------------------------------------- generic clip-row store


@dataclass
class ClipEntry:
    name: str
    fingerprint: str
    start: int  # first row in every kind's array
    frames: int
    kinds: list[str]  # kinds this clip carries (rows of other kinds are zeros)
    meta: dict


class ClipStore:
    """A cache directory: ``index.json`` + ``<kind>.npy`` arrays of per-frame rows.

    ``arrays[kind]`` is ``[N, C, h, w]`` (memory-mapped unless ``in_memory``); clip ``i``
    owns rows ``clips[i].start : clips[i].start + clips[i].frames``.
    """

    def __init__(self, path: str | os.PathLike, expect_format: str | None = None, in_memory: bool = False):
        self.path = Path(path)
        ip = self.path / "index.json"
        if not ip.is_file():
            raise DiffrenError(f"{self.path}: not a cache (no index.json); build it with `diffren train cache`")
        self.index = json.loads(ip.read_text())
        if expect_format and self.index.get("format") != expect_format:
            raise DiffrenError(f"{self.path}: cache format {self.index.get('format')!r}, expected {expect_format!r}")
        self.clips = [ClipEntry(**c) for c in self.index["clips"]]
        self.kinds = list(self.index["kinds"])
        self.arrays: dict[str, np.ndarray] = {}
        for k in self.kinds:
            a = np.load(self.path / f"{k}.npy", mmap_mode=None if in_memory else "r")
            self.arrays[k] = a

    def __len__(self) -> int:
        return len(self.clips)

    def rows(self, kind: str, i: int, f0: int = 0, n: int | None = None) -> np.ndarray:
        c = self.clips[i]
        n = c.frames - f0 if n is None else n
        return self.arrays[kind][c.start + f0 : c.start + f0 + n]

    def has(self, i: int, kind: str) -> bool:
        return kind in self.clips[i].kinds

    @property
    def fingerprint(self) -> str:
        h = hashlib.sha1()
        for c in self.clips:
            h.update(f"{c.name}:{c.fingerprint};".encode())
        return h.hexdigest()[:16]


def _write_store(
    out_dir: Path,
    fmt: str,
    kinds: dict[str, tuple[int, int, int, np.dtype]],  # kind → (C, h, w, dtype)
    todo: list[tuple[str, str, int]],  # (name, fingerprint, frames) in final order
    old: ClipStore | None,
    produce: Callable[[list[tuple[str, str, int]]], Iterable[tuple[str, dict | None, dict | None, str | None]]],
    extra_index: dict,
) -> ClipStore:
    """Write a store: reuse ``old`` rows of unchanged clips, ``produce`` the rest, swap in."""
    out_dir = Path(out_dir)
    if (
        old is not None
        and old.path.resolve() == out_dir.resolve()
        and list(old.kinds) == list(kinds)
        and [(c.name, c.fingerprint, c.frames) for c in old.clips] == [tuple(t) for t in todo]
        and all(old.arrays[k].shape[1:] == kinds[k][:3] and old.arrays[k].dtype == kinds[k][3] for k in kinds)
    ):
        return old  # nothing changed: no copy
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        total = sum(t[2] for t in todo)
        arrays = {
            k: np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=dt, shape=(max(total, 1), c, h, w))
            for k, (c, h, w, dt) in kinds.items()
        }
        old_by = {}
        if old is not None:
            old_by = {(c.name, c.fingerprint): i for i, c in enumerate(old.clips) if set(old.kinds) >= set(kinds)}
        starts, start = {}, 0
        for name, fp, n in todo:
            starts[name] = start
            start += n
        entries: dict[str, ClipEntry] = {}
        skipped: list[dict] = []
        fresh = []
        for name, fp, n in todo:
            j = old_by.get((name, fp))
            if j is not None and old.clips[j].frames == n:
                oc = old.clips[j]
                for k in kinds:
                    if k in oc.kinds:
                        arrays[k][starts[name] : starts[name] + n] = old.rows(k, j)
                entries[name] = ClipEntry(name, fp, starts[name], n, list(oc.kinds), dict(oc.meta))
            else:
                fresh.append((name, fp, n))
        if old is not None:
            log(f"cache {out_dir}: {len(entries)} clips reused, {len(fresh)} to encode")
        fps = {name: fp for name, fp, _ in fresh}
        frames = {name: n for name, _, n in fresh}
        for name, arrs, meta, err in produce(fresh):
            if err is not None:
                log(f"warning: skipping clip {name}: {err}")
                skipped.append({"name": name, "fingerprint": fps[name], "error": err})
                continue
            n = frames[name]
            got = []
            for k, a in arrs.items():
                if k not in arrays:
                    continue
                if a.shape != (n,) + arrays[k].shape[1:]:
                    raise DiffrenError(
                        f"clip {name}: '{k}' has shape {a.shape}, the cache holds {arrays[k].shape[1:]} per frame "
                        f"(all clips of one cache need the same resolution)"
                    )
                arrays[k][starts[name] : starts[name] + n] = a
                got.append(k)
            entries[name] = ClipEntry(name, fps[name], starts[name], n, sorted(got, key=_kind_order), meta or {})
        for a in arrays.values():
            a.flush()
        del arrays
        index = {
            "format": fmt,
            "kinds": list(kinds),
            "clips": [entries[name].__dict__ for name, _, _ in todo if name in entries],
            **extra_index,
            "skipped": extra_index.get("skipped", []) + skipped,
        }
        (tmp / "index.json").write_text(json.dumps(index, indent=1))
        replace_dir(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return ClipStore(out_dir)


def _kind_order(k: str) -> int:
    order = list(KINDS) + ["alpha"]
    return order.index(k) if k in order else len(order)


# --------------------------------------------------------------------------- image cache


def default_cache_dir(data_dir: str | os.PathLike) -> Path:
    """Where a data dir's image cache lives unless told: a sibling ``<data_dir>.cache``."""
    d = Path(data_dir).resolve()
    return d.with_name(d.name + ".cache")


def build_image_cache(
    data_dir: str | os.PathLike,
    cache_dir: str | os.PathLike | None = None,
    workers: int = 1,
    progress: bool = True,
    max_clips: int | None = None,
) -> ClipStore:
    """Encode every clip of ``data_dir`` into an image cache (incremental; see module doc).

    Returns the opened cache. Prints the read + encode throughput (s/clip, images/s).
    """
    data_dir = Path(data_dir)
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(data_dir)
    clips = list_clips(data_dir)
    if max_clips is not None:
        clips = clips[:max_clips]
    if not clips:
        raise DiffrenError(f"{data_dir}: holds no clip directories (DIR/<clip>/clip.json)")
    todo, H, W = [], None, None
    for c in clips:
        meta = json.loads((c / "clip.json").read_text())
        h, w = int(meta["height"]), int(meta["width"])
        if H is None:
            H, W = h, w
        elif (h, w) != (H, W):
            log(f"warning: skipping clip {c.name}: {w}x{h}, the cache holds {W}x{H}")
            continue
        todo.append((c.name, clip_fingerprint(c), int(meta["frames"])))
    old = None
    if (cache_dir / "index.json").is_file():
        try:
            old = ClipStore(cache_dir, IMAGE_CACHE_FORMAT)
            if old.arrays["rgb"].shape[2:] != (H, W):
                old = None
        except (DiffrenError, OSError, ValueError, KeyError):
            old = None
    if old is not None:  # clips that failed before and are unchanged stay skipped
        bad = {(d["name"], d.get("fingerprint")) for d in old.index.get("skipped", [])}
        for name, fp, _ in todo:
            if (name, fp) in bad:
                log(f"warning: clip {name} still skipped (unchanged since it failed to read)")
        todo = [t for t in todo if (t[0], t[1]) not in bad]
        names = {t[0] for t in todo}
        still_bad = [d for d in old.index.get("skipped", []) if (d["name"], d.get("fingerprint")) in bad
                     and (data_dir / d["name"]).is_dir() and d["name"] not in names]
    else:
        still_bad = []
    kinds = {k: (3, H, W, np.float16) for k in KINDS}
    kinds["alpha"] = (1, H, W, np.float16)
    stats = {"seconds": 0.0, "clips": 0, "images": 0}

    def produce(fresh):
        if not fresh:
            return
        paths = [str(data_dir / name) for name, _, _ in fresh]
        it = _map(_read_and_encode, paths, workers)
        try:
            from tqdm import tqdm

            it = tqdm(it, total=len(paths), desc="encode clips", disable=not progress, file=sys.stderr)
        except ImportError:
            pass
        t0 = time.perf_counter()
        for path, arrs, meta, err, _ in it:
            if err is None:
                stats["clips"] += 1
                stats["images"] += sum(a.shape[0] for k, a in arrs.items() if k != "alpha")
            yield Path(path).name, arrs, meta, err
        stats["seconds"] = time.perf_counter() - t0

    store = _write_store(
        cache_dir,
        IMAGE_CACHE_FORMAT,
        kinds,
        todo,
        old,
        produce,
        {"data_dir": str(data_dir.resolve()), "height": H, "width": W, "created": time.time(), "skipped": still_bad},
    )
    if stats["clips"]:
        s = stats["seconds"]
        log(
            f"encoded {stats['clips']} clips in {s:.1f} s with {workers} worker(s): "
            f"{s / stats['clips']:.2f} s/clip, {stats['images'] / max(s, 1e-9):.1f} images/s from EXR"
        )
    log(f"image cache {cache_dir}: {len(store)} clips, {sum(c.frames for c in store.clips)} frames")
    return store


def _map(fn, items, workers):
    if workers <= 1:
        for x in items:
            yield fn(x)
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # no forked torch thread pools
    with ctx.Pool(workers) as pool:
        yield from pool.imap(fn, items)


def open_image_cache(path: str | os.PathLike) -> ClipStore:
    return ClipStore(path, IMAGE_CACHE_FORMAT)


def resolve_image_cache(data: str | os.PathLike, cache: str | os.PathLike | None = None, workers: int = 1) -> ClipStore:
    """``data`` is an image cache, or a clip directory whose cache is built/updated first."""
    data = Path(data)
    if _index_format(data) == IMAGE_CACHE_FORMAT:
        return open_image_cache(data)
    return build_image_cache(data, cache, workers=workers)


def _index_format(path: Path) -> str | None:
    """The ``format`` of ``path/index.json`` (a cache's or a synth dataset's), or None."""
    try:
        return json.loads((path / "index.json").read_text()).get("format")
    except (OSError, ValueError, AttributeError):
        return None


def cache_read_rate(store: ClipStore, n: int = 256, seed: int = 0) -> float:
    """Random single-image reads per second from a cache (float16 → float32)."""
    rng = np.random.default_rng(seed)
    N = store.arrays[store.kinds[0]].shape[0]
    t0 = time.perf_counter()
    for _ in range(n):
        k = store.kinds[int(rng.integers(len(store.kinds)))]
        _ = np.asarray(store.arrays[k][int(rng.integers(N))], np.float32)
    return n / (time.perf_counter() - t0)


# --------------------------------------------------------------------------- VAE sampling


class VAEImageSampler:
    """Random images across all 9 kinds: a kind uniformly, then a random frame of a clip
    carrying it; optional random square crops (``crop`` pixels) for cheaper VAE steps."""

    def __init__(self, store: ClipStore, clip_ids: list[int] | None = None, kinds: tuple[str, ...] = KINDS):
        self.store = store
        ids = list(range(len(store))) if clip_ids is None else list(clip_ids)
        self.by_kind: dict[str, np.ndarray] = {}
        for k in kinds:
            rows = [store.clips[i].start + f for i in ids if store.has(i, k) for f in range(store.clips[i].frames)]
            if rows:
                self.by_kind[k] = np.asarray(rows, np.int64)
        if not self.by_kind:
            raise DiffrenError(f"{store.path}: no images of kinds {kinds} to train on")
        self.kinds = list(self.by_kind)

    def sample(self, batch: int, rng: np.random.Generator, crop: int | None = None) -> tuple[np.ndarray, list[str]]:
        imgs, kinds = [], []
        for _ in range(batch):
            k = self.kinds[int(rng.integers(len(self.kinds)))]
            row = int(self.by_kind[k][int(rng.integers(len(self.by_kind[k])))])
            img = self.store.arrays[k][row]
            H, W = img.shape[1:]
            if crop is not None and crop < min(H, W):
                y, x = int(rng.integers(H - crop + 1)), int(rng.integers(W - crop + 1))
                img = img[:, y : y + crop, x : x + crop]
            imgs.append(np.asarray(img, np.float32))
            kinds.append(k)
        return np.stack(imgs), kinds


def split_clips(n: int, holdout: float | int, seed: int = 0) -> tuple[list[int], list[int]]:
    """Deterministic split of clip indices into (train, held-out)."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(n)
    k = int(holdout) if holdout >= 1 else int(round(n * holdout))
    k = min(max(k, 0), max(n - 1, 0))
    return sorted(perm[k:].tolist()), sorted(perm[:k].tolist())


# --------------------------------------------------------------------------- latent cache


def vae_identity(vae_ckpt_dir: str | os.PathLike, name: str = "vae") -> str:
    """The identity of the latent space a VAE checkpoint encodes to: sha256 (first 16 hex)
    of its weights file, or, for a decoder-only fine-tune (`train vae --decoder-from`),
    the identity of the VAE whose frozen encoder and latent scale it kept."""
    p = Path(vae_ckpt_dir) / f"{name}.safetensors"
    if not p.is_file():
        raise DiffrenError(f"{p}: VAE checkpoint not found (train it with `diffren train vae`)")
    js = p.with_suffix(".json")
    if js.is_file():
        lid = json.loads(js.read_text()).get("extra", {}).get("latent_id")
        if lid:
            return str(lid)
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def default_latent_dir(image_cache: ClipStore, vae_id: str) -> Path:
    return image_cache.path.with_name(image_cache.path.name + ".latents") / vae_id


def build_latent_cache(
    image_cache: ClipStore,
    encode: Callable[[np.ndarray], np.ndarray],
    latent_scale: float,
    out_dir: str | os.PathLike,
    vae_id: str,
    batch: int = 16,
    progress: bool = True,
) -> ClipStore:
    """Encode every image of ``image_cache`` once: rows = posterior mean × latent_scale.

    ``encode(images [n, 3, H, W] float32) -> posterior mean [n, 4, h, w]`` (unscaled).
    Incremental like the image cache (clips with unchanged fingerprints are reused, and
    only when the VAE identity is the same).
    """
    out_dir = Path(out_dir)
    H, W = image_cache.arrays["rgb"].shape[2:]
    probe = np.asarray(encode(np.zeros((1, 3, H, W), np.float32)))
    C, h, w = probe.shape[1:]
    if C != LATENT_CHANNELS:
        raise DiffrenError(f"VAE latent has {C} channels, the contract says {LATENT_CHANNELS}")
    old = None
    if (out_dir / "index.json").is_file():
        try:
            old = ClipStore(out_dir, LATENT_CACHE_FORMAT)
            if old.index.get("vae_id") != vae_id or abs(old.index.get("latent_scale", 0) - latent_scale) > 1e-9:
                old = None
        except (DiffrenError, OSError, ValueError, KeyError):
            old = None
    todo = [(c.name, c.fingerprint, c.frames) for c in image_cache.clips]
    by_name = {c.name: i for i, c in enumerate(image_cache.clips)}
    stats = {"seconds": 0.0, "images": 0}

    def produce(fresh):
        try:
            from tqdm import tqdm
        except ImportError:  # pragma: no cover
            tqdm = None
        it = fresh if tqdm is None else tqdm(fresh, desc="encode latents", disable=not progress, file=sys.stderr)
        t0 = time.perf_counter()
        for name, _, _ in it:
            i = by_name[name]
            arrs = {}
            for k in image_cache.clips[i].kinds:
                if k not in KINDS:
                    continue
                imgs = np.asarray(image_cache.rows(k, i), np.float32)
                outs = [np.asarray(encode(imgs[s : s + batch]), np.float32) for s in range(0, len(imgs), batch)]
                z = np.concatenate(outs) * np.float32(latent_scale)
                if not np.all(np.isfinite(z)):
                    raise DiffrenError(f"clip {name}: VAE latents of '{k}' hold NaN/Inf")
                arrs[k] = z
                stats["images"] += len(imgs)
            yield name, arrs, dict(image_cache.clips[i].meta), None
        stats["seconds"] = time.perf_counter() - t0

    store = _write_store(
        out_dir,
        LATENT_CACHE_FORMAT,
        {k: (C, h, w, np.float32) for k in KINDS},
        todo,
        old,
        produce,
        {
            "vae_id": vae_id,
            "latent_scale": float(latent_scale),
            "image_cache": str(image_cache.path),
            "image_cache_fingerprint": image_cache.fingerprint,
            "created": time.time(),
        },
    )
    if stats["images"]:
        log(f"encoded {stats['images']} images in {stats['seconds']:.1f} s "
            f"({stats['images'] / max(stats['seconds'], 1e-9):.1f} images/s)")
    return store


def open_latent_cache(path: str | os.PathLike, in_memory: bool = True) -> ClipStore:
    return ClipStore(path, LATENT_CACHE_FORMAT, in_memory=in_memory)


# --------------------------------------------------------------------------- denoiser batches


class ClipBatcher:
    """Batches of clips × frames from a latent cache, for the denoisers.

    ``require``: kinds a clip must carry to be used. A clip with more frames than
    ``frames`` contributes a random window of ``frames`` consecutive frames; clips with
    fewer frames are not used.
    """

    def __init__(self, store: ClipStore, frames: int, require: tuple[str, ...], clip_ids: list[int] | None = None):
        self.store = store
        self.frames = int(frames)
        ids = range(len(store)) if clip_ids is None else clip_ids
        self.ids = [i for i in ids if store.clips[i].frames >= self.frames and all(store.has(i, k) for k in require)]
        if not self.ids:
            raise DiffrenError(
                f"{store.path}: no clip has ≥ {self.frames} frames and all of {', '.join(require)} "
                f"({len(store)} clips in the cache)"
            )

    def sample(self, batch: int, rng: np.random.Generator, kinds: tuple[str, ...]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """(``{kind: [B, F, 4, h, w] float32}``, ``present [B, len(kinds)] bool``); absent kinds are zeros."""
        sel = [self.ids[int(rng.integers(len(self.ids)))] for _ in range(batch)]
        out = {k: [] for k in kinds}
        present = np.zeros((batch, len(kinds)), bool)
        for b, i in enumerate(sel):
            c = self.store.clips[i]
            f0 = int(rng.integers(c.frames - self.frames + 1))
            for j, k in enumerate(kinds):
                present[b, j] = self.store.has(i, k)
                out[k].append(np.asarray(self.store.rows(k, i, f0, self.frames), np.float32))
        return {k: np.stack(v) for k, v in out.items()}, present


def forward_cond(latents: dict[str, np.ndarray], keep: np.ndarray) -> np.ndarray:
    """Forward-model condition (runtime/contract.py): per G-buffer in GBUFFERS order its 4
    scaled latent channels then a mask channel; a dropped/absent buffer is zeros + mask 0.

    ``latents[g]``: ``[B, F, 4, h, w]``; ``keep``: ``[B, 5]`` bool. → ``[B, F, 25, h, w]``.
    """
    B, F, C, h, w = latents[GBUFFERS[0]].shape
    parts = []
    for j, g in enumerate(GBUFFERS):
        m = keep[:, j].astype(np.float32)[:, None, None, None, None]
        parts.append(latents[g] * m)
        parts.append(np.broadcast_to(m, (B, F, 1, h, w)))
    out = np.concatenate(parts, axis=2).astype(np.float32)
    assert out.shape[2] == FORWARD_COND_CHANNELS
    return out


def env_input(latents: dict[str, np.ndarray]) -> np.ndarray:
    """Env-encoder input (runtime/contract.py): scaled latents of ldr ‖ log ‖ dir, 12 channels."""
    out = np.concatenate([latents[k] for k in ENV_KINDS], axis=2).astype(np.float32)
    assert out.shape[2] == ENV_CHANNELS
    return out
