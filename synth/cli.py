"""``diffren synth``: render a dataset of procedural clips (resumable, shardable).

    diffren synth --out DIR --clips N --seed S [--kind objects|scenes|mixed] [--res 128]
                  [--frames 8] [--spp 32] [--aov-spp 16] [--shard k/n] [--threads T] [--relit]
    diffren synth stats DIR [--out stats.json] [--disjoint-from OTHER]
    diffren synth preview DIR --out sheet.png [--clips 6]

Clip k (0-based) is ``DIR/clip_{k:05d}``; its scene seed is a pure function of (S, k), so
any sharding renders the same clips. A clip whose ``clip.json`` exists (clips are written
atomically, so it is complete) is skipped. ``DIR/index.json`` lists every complete clip.
A dataset holds one generator version (``synth.scene.SYNTH_VERSION``): resuming into a
directory rendered by another version stops with a message before anything is written.

Splits are held out by seed: clip seeds are ``SeedSequence([S, k])`` draws (63 bits), so
datasets with different base seeds S (train 1000, eval 900000) share no scene with
overwhelming probability, and ``diffren synth stats DIR --disjoint-from OTHER`` checks it.
``--kind objects`` gives single objects under a static camera with a rotating env map,
``scenes`` 2–5 objects under a moving camera (orbit, dolly or pan), ``mixed`` 40/60.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import atomic_write_bytes
from .envmaps import ENV_KIND_CHOICES
from .layouts import V3_KINDS

INDEX_FORMAT = "diffren-synth-index/1"


def clip_seed(seed: int, k: int) -> int:
    """Scene seed of clip ``k`` of a dataset with base seed ``seed`` (independent of sharding)."""
    return int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1, dtype=np.uint64)[0] >> 1)


def relit_scene(desc):
    """The scene of ``desc`` under another env map (a pure function of its seed), same rotation."""
    import dataclasses

    import numpy as np

    from .envmaps import make_env

    rng = np.random.Generator(np.random.PCG64([int(desc.seed), 0x2E117]))
    env, info = make_env(rng, height=desc.env.shape[0])
    return dataclasses.replace(desc, env=env, info=dict(desc.info, env=info))


def with_env_kind(desc, kind: str):
    """The scene of ``desc`` under an env map of family ``kind`` (``--env-kind``; a pure function of its
    seed), the clip's env rotation kept."""
    import dataclasses

    import numpy as np

    from .envmaps import make_env

    rng = np.random.Generator(np.random.PCG64([int(desc.seed), 0xE4F]))
    env, info = make_env(rng, height=desc.env.shape[0], kind=kind)
    return dataclasses.replace(desc, env=env, info=dict(desc.info, env=info))


def clip_name(k: int) -> str:
    return f"clip_{k:05d}"


def parse_shard(text: str) -> tuple[int, int]:
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise DiffrenError(f"--shard must look like k/n (e.g. 0/4), not '{text}'") from None
    if n < 1 or not 0 <= k < n:
        raise DiffrenError(f"--shard {text}: need n >= 1 and 0 <= k < n")
    return k, n


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # a user error: one clear line, no usage dump / SystemExit
        raise DiffrenError(f"diffren synth: {message}")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="diffren synth", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="dataset directory (created; existing clips are kept)")
    p.add_argument("--clips", type=int, required=True, help="number of clips in the dataset")
    p.add_argument("--seed", type=int, required=True, help="dataset seed (clip k's scene is a function of it and k)")
    p.add_argument("--kind", default="mixed", choices=["objects", "scenes", "mixed", *V3_KINDS],
                   help="version 2: objects | scenes | mixed; version 3 (synth/layouts.py): v3 (a layout per seed) "
                        "or one layout: " + ", ".join(V3_KINDS[1:]))
    p.add_argument("--res", type=int, default=128, help="frame width = height in pixels")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--spp", type=int, default=32, help="samples per pixel of the path-traced frames")
    p.add_argument("--aov-spp", type=int, default=None, help="samples per pixel of the G-buffer passes (min(spp,16))")
    p.add_argument("--env-res", type=int, default=128, help="env map height (width = 2x)")
    p.add_argument("--env-kind", default=None, choices=list(ENV_KIND_CHOICES),
                   help="every clip's env map from this family (default: the random mix); lowsun: a hard sun "
                        "4-20 deg above the horizon")
    p.add_argument("--shard", default="0/1", help="render only clips k with k %% n == shard k (k/n)")
    p.add_argument("--threads", type=int, default=0, help="render threads (0 = all cores)")
    p.add_argument("--relit", action="store_true",
                   help="also render clip_XXXXX.relit: the same scene and cameras under another env map "
                        "(relighting ground truth for `diffren eval`)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _check(args) -> None:
    if args.clips < 1:
        raise DiffrenError(f"--clips must be >= 1, got {args.clips}")
    if args.seed < 0:
        raise DiffrenError(f"--seed must be >= 0, got {args.seed}")
    if not 8 <= args.res <= 4096:
        raise DiffrenError(f"--res must be in [8, 4096], got {args.res}")
    if args.frames < 1:
        raise DiffrenError(f"--frames must be >= 1, got {args.frames}")
    if args.spp < 1 or (args.aov_spp is not None and args.aov_spp < 1):
        raise DiffrenError("--spp and --aov-spp must be >= 1")
    if not 8 <= args.env_res <= 2048:
        raise DiffrenError(f"--env-res must be in [8, 2048], got {args.env_res}")
    if args.threads < 0:
        raise DiffrenError(f"--threads must be >= 0, got {args.threads}")


def _existing(path: Path) -> dict | None:
    """The clip.json of a complete clip at ``path`` (None if absent)."""
    meta = path / "clip.json"
    if not meta.is_file():
        return None
    try:
        m = json.loads(meta.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DiffrenError(f"{meta}: unreadable ({e}); delete the clip directory to re-render it") from None
    return m


def _settings(args, seed: int) -> dict:
    want = {"seed": seed, "res": args.res, "frames": args.frames, "spp": args.spp}
    if getattr(args, "env_kind", None):
        want["env_kind"] = args.env_kind
    return want


def _version_of(meta: dict):
    s = meta.get("synth", {})
    return s.get("version") if isinstance(s, dict) else None


def _matches(meta: dict, want: dict) -> bool:
    s = meta.get("synth", {})
    return (s.get("seed") == want["seed"] and meta.get("width") == want["res"] and meta.get("frames") == want["frames"]
            and s.get("spp") == want["spp"]
            and ("env_kind" not in want or (s.get("env") or {}).get("kind") == want["env_kind"]))


def write_index(out: Path) -> dict:
    """Rewrite ``out/index.json`` from the complete clips present (safe with concurrent shards)."""
    clips = []
    for d in sorted(out.glob("clip_[0-9]*")):
        meta = d / "clip.json"
        if not (d.is_dir() and meta.is_file()) or d.name.endswith(".relit"):
            continue
        try:
            m = json.loads(meta.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            continue
        s = m.get("synth", {})
        clips.append({"name": d.name, "seed": s.get("seed"), "kind": s.get("kind"), "frames": m.get("frames"),
                      "width": m.get("width"), "height": m.get("height"), "env_kind": s.get("env", {}).get("kind"),
                      "version": s.get("version")})
    index = {"format": INDEX_FORMAT, "clips": clips}
    atomic_write_bytes(out / "index.json", (json.dumps(index, indent=1) + "\n").encode())
    return index


def run(args) -> int:
    _check(args)
    shard_k, shard_n = parse_shard(args.shard)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise DiffrenError(f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DiffrenError(f"--out {out}: cannot create it ({e.strerror or e})") from None

    from diffren.runtime.io.formats import write_clip

    from .render import render_clip
    from .scene import make_scene

    from .layouts import SYNTH_VERSION_V3, make_scene_v3
    from .scene import SYNTH_VERSION

    v3 = args.kind in V3_KINDS
    version = SYNTH_VERSION_V3 if v3 else SYNTH_VERSION
    todo = []
    for k in range(shard_k, args.clips, shard_n):
        seed = clip_seed(args.seed, k)
        meta = _existing(out / clip_name(k))
        if meta is not None and _version_of(meta) != version:
            raise DiffrenError(
                f"{out / clip_name(k)}: was rendered by synth version {_version_of(meta)}, this is version "
                f"{version} (other scenes for the same seeds); a dataset holds one version: use another --out")
        if meta is None or (args.relit and _existing(out / (clip_name(k) + ".relit")) is None):
            todo.append((k, seed))
        elif not _matches(meta, _settings(args, seed)):
            raise DiffrenError(
                f"{out / clip_name(k)}: was rendered with other settings than --seed {args.seed} --res {args.res} "
                f"--frames {args.frames} --spp {args.spp}; use another --out or delete it")
    n_shard = len(range(shard_k, args.clips, shard_n))
    from tqdm import tqdm

    bar = tqdm(total=n_shard, initial=n_shard - len(todo), desc=f"synth {out.name}", unit="clip",
               disable=args.no_progress)
    t0 = time.time()
    for i, (k, seed) in enumerate(todo):
        desc = (make_scene_v3 if v3 else make_scene)(seed, args.kind, frames=args.frames, env_height=args.env_res)
        if args.env_kind:
            desc = with_env_kind(desc, args.env_kind)
        # the .relit twin first: once clip_X has its clip.json, the pair is complete
        if args.relit and _existing(out / (clip_name(k) + ".relit")) is None:
            relit = render_clip(relit_scene(desc), res=args.res, spp=args.spp, aov_spp=args.aov_spp,
                                threads=args.threads or None)
            relit.meta["synth"]["index"] = k
            relit.meta["synth"]["relit_of"] = clip_name(k)
            write_clip(out / (clip_name(k) + ".relit"), relit)
        if _existing(out / clip_name(k)) is None:
            clip = render_clip(desc, res=args.res, spp=args.spp, aov_spp=args.aov_spp, threads=args.threads or None)
            clip.meta["synth"]["index"] = k
            clip.meta["synth"]["dataset_seed"] = args.seed
            write_clip(out / clip_name(k), clip)
        bar.update(1)
        bar.set_postfix(s_per_frame=f"{(time.time() - t0) / ((i + 1) * args.frames):.2f}")
        if (i + 1) % 10 == 0:
            write_index(out)
    bar.close()
    write_index(out)
    return 0


def main(argv: list[str]) -> int:
    """Entry point of ``diffren synth`` (the top-level CLI prints DiffrenError as one line).

    ``stats`` / ``preview`` as the first argument run those sub-commands; anything else is
    the generator's argument list."""
    argv = list(argv)
    if argv and argv[0] == "stats":
        from .stats import main as stats_main

        return stats_main(argv[1:])
    if argv and argv[0] == "preview":
        from .preview import main as preview_main

        return preview_main(argv[1:])
    args = _parser().parse_args(argv)
    return run(args)


if __name__ == "__main__":  # python -m diffren.synth.cli ...
    import sys

    try:
        sys.exit(main(sys.argv[1:]))
    except DiffrenError as e:
        print(f"diffren synth: error: {e}", file=sys.stderr)
        sys.exit(2)
