"""``diffren`` command line (DESIGN §5, contract): a thin layer over :mod:`runtime.pipeline`.

    diffren decompose CLIP --out DIR [--buffers albedo,normal,depth,roughness,metallic] [--det]
    diffren render    CLIP --env ENV --out DIR [--quality preview|fast|balanced|best]   (preview: split-sum)
    diffren relight   CLIP --env ENV --out DIR
    diffren demo      [--out DIR]
    diffren synth|train|export …      (the training side; needs the [train] extras)
    common: --bundle DIR --steps N --sampler euler|heun --seed S --threads T [--quality Q] [--ort-cache DIR]

Outputs are clip directories (DESIGN §3.1) written atomically, with a PNG contact sheet
(``preview.png``) inside. A user error (bad argument, bad clip, bad bundle) exits
non-zero with one line on stderr and no traceback, and leaves no output behind.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from . import __version__
from .errors import ClipError, DiffrenError
from .formats import GBUFFERS

#: Subcommands served by other packages: name → module whose ``main(argv) -> int`` runs it.
DELEGATED = {"synth": "synth.cli", "train": "train.cli", "export": "export.cli"}
#: Packages of the ``[train]`` extra (a missing one gets a hint to install the extras).
_TRAIN_EXTRAS = {"torch", "mitsuba", "drjit", "onnx", "onnxscript", "safetensors", "skimage"}
ASSETS = Path(__file__).resolve().parent / "assets"
SAMPLE_CLIP = ASSETS / "sample_clip"
DEMO_ENVS = ASSETS / "envs"
_EXIT_USAGE = 2
_EXIT_ERROR = 1


class UsageError(DiffrenError):
    """A bad command line."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(f"{self.prog}: error: {message}")


# --------------------------------------------------------------------------- argument types


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{s}'") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{s}'")
    return v


def _seed(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer ≥ 0, got '{s}'") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer ≥ 0, got '{s}'")
    return v


def _buffers(s: str) -> list[str]:
    names = [b.strip() for b in s.split(",") if b.strip()]
    bad = [b for b in names if b not in GBUFFERS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown buffer '{bad[0]}'; choose from {','.join(GBUFFERS)}")
    if not names:
        raise argparse.ArgumentTypeError("no buffer named")
    return list(dict.fromkeys(names))


def build_parser() -> argparse.ArgumentParser:
    from .edm import SAMPLERS
    from .pipeline import QUALITY_PRESETS

    common = _Parser(add_help=False)
    g = common.add_argument_group("model and sampling")
    g.add_argument("--bundle", type=Path, default=None, help="model bundle directory (default: the shipped one)")
    g.add_argument("--quality", choices=list(QUALITY_PRESETS), default=None,
                   help="speed/accuracy preset: " + ", ".join(
                       f"{k} = {'classic renderer' if v is None else f'{v[0]} × {v[1]} steps'}"
                       for k, v in QUALITY_PRESETS.items()))
    g.add_argument("--steps", type=_positive_int, default=None, help="sampling steps (overrides --quality)")
    g.add_argument("--sampler", choices=sorted(SAMPLERS), default=None, help="ODE sampler (overrides --quality)")
    g.add_argument("--seed", type=_seed, default=0, help="noise seed; the same seed gives the same bytes")
    g.add_argument("--threads", type=_positive_int, default=None, help="onnxruntime intra-op threads (default: all cores)")
    g.add_argument("--ort-cache", type=Path, default=os.environ.get("DIFFREN_ORT_CACHE") or None, metavar="DIR",
                   help="cache onnxruntime-optimised graphs here (per machine type; never inside the bundle; "
                        "default: $DIFFREN_ORT_CACHE, else no cache)")

    p = _Parser(prog="diffren", description="DiffusionRenderer on onnxruntime CPU: decompose, render, relight.")
    p.add_argument("--version", action="version", version=f"diffren {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    d = sub.add_parser("decompose", parents=[common], help="video → G-buffers (inverse rendering)")
    d.add_argument("clip", type=Path, metavar="CLIP", help="clip directory with R,G,B")
    d.add_argument("--out", type=Path, required=True, help="output clip directory")
    d.add_argument("--buffers", type=_buffers, default=list(GBUFFERS),
                   help=f"comma-separated subset of {','.join(GBUFFERS)} (default: all)")
    d.add_argument("--det", action="store_true", help="the deterministic one-step model (if the bundle has it)")
    d.set_defaults(func=cmd_decompose)

    r = sub.add_parser("render", parents=[common], help="G-buffers + env map → video (forward rendering)")
    r.add_argument("clip", type=Path, metavar="CLIP", help="clip directory with G-buffers and cameras")
    r.add_argument("--env", type=Path, required=True, help="equirectangular HDR env map (.exr or .hdr)")
    r.add_argument("--out", type=Path, required=True, help="output clip directory")
    r.set_defaults(func=cmd_render)

    rl = sub.add_parser("relight", parents=[common], help="video + new env map → relit video")
    rl.add_argument("clip", type=Path, metavar="CLIP", help="clip directory with R,G,B")
    rl.add_argument("--env", type=Path, required=True, help="equirectangular HDR env map (.exr or .hdr)")
    rl.add_argument("--out", type=Path, required=True, help="output clip directory")
    rl.add_argument("--det", action="store_true", help="decompose with the deterministic one-step model")
    rl.set_defaults(func=cmd_relight)

    dm = sub.add_parser("demo", parents=[common], help="decompose + relight the shipped sample clip")
    dm.add_argument("--out", type=Path, default=Path("diffren_demo"), help="output directory (default ./diffren_demo)")
    dm.set_defaults(func=cmd_demo)

    for name, mod in DELEGATED.items():  # listed for --help; dispatched before parsing
        sub.add_parser(name, help=f"{name} … (training side, {mod}; needs the [train] extras)", add_help=False)
    return p


# --------------------------------------------------------------------------- shared steps


def _sampling(args, default_quality: str = "balanced") -> tuple[str, int] | None:
    """(sampler, steps) from --quality, overridden by --sampler / --steps; None = classic renderer."""
    from .pipeline import quality_preset

    q = args.quality or default_quality
    preset = quality_preset(q)
    if preset is None:
        if args.command == "render":
            if args.steps or args.sampler:
                raise UsageError("diffren render: --quality preview is the classic renderer; it takes no "
                                 "--steps or --sampler")
            return None
        raise UsageError(f"diffren {args.command}: --quality preview (classic renderer) applies to render only")
    sampler, steps = preset
    return args.sampler or sampler, args.steps or steps


def _check_out(out: Path, inputs: list[Path]) -> Path:
    """Refuse an output path that would overwrite an input or a directory that is not ours."""
    out_r = out.resolve()
    for i in inputs:
        i_r = i.resolve()
        if out_r == i_r or i_r in out_r.parents or out_r in i_r.parents:
            raise UsageError(f"{out}: output would overwrite or nest with the input {i}")
    if out_r.exists():
        if not out_r.is_dir() or not (out_r / "clip.json").is_file():
            raise UsageError(f"{out}: exists and is not a clip directory; refusing to replace it")
    if out_r.name in ("", ".", ".."):
        raise UsageError(f"{out}: not a usable output directory name")
    return out


def _load(args):
    from .bundle import load_bundle
    from .pipeline import Renderer

    bundle = load_bundle(args.bundle, threads=args.threads, cache_dir=args.ort_cache)
    return Renderer(bundle)


def _read_clip(path: Path, need_env: bool = False):
    from .formats import read_clip

    return read_clip(path, load_env=need_env)


def _provenance(args, sampler: str, steps: int, renderer, **extra) -> dict:
    return {"diffren": {"command": args.command, "version": __version__, "bundle": str(renderer.bundle.path),
                        "sampler": sampler, "steps": steps, "seed": args.seed, **extra}}


def _write_outputs(out: Path, clip, sheet_rows) -> None:
    """Write the clip (atomic) and its contact sheet ``preview.png`` (temp + rename)."""
    from .formats import atomic_write_bytes, write_clip
    from .preview import contact_sheet, encode_png

    png = encode_png(contact_sheet(sheet_rows))  # before anything touches the disk
    write_clip(out, clip)
    atomic_write_bytes(out / "preview.png", png)


# --------------------------------------------------------------------------- subcommands


def cmd_decompose(args) -> int:
    from .formats import Clip
    from .pipeline import RELATIVE_DEPTH
    from .preview import buffer_rows

    sampler, steps = _sampling(args)
    _check_out(args.out, [args.clip])
    renderer = _load(args)
    clip = _read_clip(args.clip)
    clip.require("rgb")
    gb = renderer.decompose(clip.buffers["rgb"], args.buffers, steps, sampler, args.seed, det=args.det,
                            alpha=clip.buffers.get("alpha"))
    meta = _provenance(args, sampler, steps, renderer, buffers=args.buffers, det=args.det,
                       depth="relative: Z in [%g, %g] on surfaces" % RELATIVE_DEPTH)
    out_clip = Clip(gb, clip.cameras, clip.fps, meta=meta)
    rows = [("input", "rgb", clip.buffers["rgb"])] + buffer_rows(gb)
    _write_outputs(args.out, out_clip, rows)
    print(f"wrote {args.out} ({', '.join(gb)}; {clip.frames} frames, {sampler} × {steps})")
    return 0


def cmd_render(args) -> int:
    import numpy as np

    from .formats import Clip, read_env
    from .preview import buffer_rows

    preset = _sampling(args)
    _check_out(args.out, [args.clip])
    renderer = _load(args) if preset is not None else None
    clip = _read_clip(args.clip)
    gb = {b: clip.buffers[b] for b in (*GBUFFERS, "alpha") if b in clip.buffers}
    if not any(b in gb for b in GBUFFERS):
        raise ClipError(f"{args.clip}: has none of the G-buffers {','.join(GBUFFERS)}; render needs at least one")
    env = read_env(args.env)
    if preset is None:  # zero steps: split-sum image-based lighting of the G-buffers (runtime/classic.py)
        from .classic import render_splitsum

        sampler, steps = "split-sum", 0
        try:
            rgb = render_splitsum({b: v for b, v in gb.items() if b != "alpha"}, env, clip.cameras,
                                  clip.env_to_world, gb.get("alpha"))
        except ClipError as e:
            raise ClipError(f"{args.clip}: {e}") from None
        meta = {"diffren": {"command": "render", "version": __version__, "renderer": "split-sum", "steps": 0}}
    else:
        sampler, steps = preset
        rgb = renderer.render(gb, env, clip.cameras, clip.env_to_world, steps, sampler, args.seed)
        meta = _provenance(args, sampler, steps, renderer)
    meta["diffren"].update(env_source=str(args.env), gbuffers=[b for b in GBUFFERS if b in gb])
    if not np.all(np.isfinite(rgb)):
        raise DiffrenError(f"{args.clip}: the renderer produced NaN/Inf values")
    out_clip = Clip({"rgb": rgb}, clip.cameras, clip.fps, env=env, env_to_world=clip.env_to_world, meta=meta)
    _write_outputs(args.out, out_clip, buffer_rows(gb) + [("rendered", "rgb", rgb)])
    print(f"wrote {args.out} ({clip.frames} frames, {sampler} × {steps})")
    return 0


def cmd_relight(args) -> int:
    from .formats import Clip, read_env
    from .preview import buffer_rows

    sampler, steps = _sampling(args)
    _check_out(args.out, [args.clip])
    renderer = _load(args)
    clip = _read_clip(args.clip)
    clip.require("rgb")
    env = read_env(args.env)
    rgb, gb = renderer.relight(clip.buffers["rgb"], env, clip.cameras, clip.env_to_world, steps, sampler,
                               args.seed, alpha=clip.buffers.get("alpha"), det=args.det)
    meta = _provenance(args, sampler, steps, renderer, env_source=str(args.env), det=args.det)
    out_clip = Clip({"rgb": rgb}, clip.cameras, clip.fps, env=env, env_to_world=clip.env_to_world, meta=meta)
    rows = [("input", "rgb", clip.buffers["rgb"])] + buffer_rows(gb) + [("relit", "rgb", rgb)]
    _write_outputs(args.out, out_clip, rows)
    print(f"wrote {args.out} ({clip.frames} frames, {sampler} × {steps})")
    return 0


def cmd_demo(args) -> int:
    import numpy as np

    from .encodings import rotation_y
    from .formats import Clip, read_env, write_clip
    from .pipeline import GBUFFERS as GB
    from .preview import buffer_rows, contact_sheet, write_png

    sampler, steps = _sampling(args, default_quality="fast")
    out = Path(args.out)
    if out.exists() and not (out.is_dir() and ((out / "demo.json").is_file() or not any(out.iterdir()))):
        raise UsageError(f"{out}: exists and is not an earlier demo output; refusing to replace it")
    if not SAMPLE_CLIP.is_dir():
        raise DiffrenError(f"{SAMPLE_CLIP}: the sample clip is not installed")
    t0 = time.perf_counter()
    renderer = _load(args)
    bundle = renderer.bundle
    for name in ("vae_encoder", "vae_decoder", "inverse_unet", "env_encoder", "forward_unet"):
        bundle.session(name)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    clip = _read_clip(SAMPLE_CLIP, need_env=True)
    clip.require("rgb")
    if clip.env is None:
        raise ClipError(f"{SAMPLE_CLIP / 'clip.json'}: the sample clip names no env map")
    envs = []  # (label, env map, env_to_world per frame)
    e2w = clip.env_to_world if clip.env_to_world is not None else np.repeat(np.eye(3)[None], clip.frames, 0)
    envs.append(("own env rotated 180", clip.env, np.einsum("ij,fjk->fik", rotation_y(np.pi), e2w)))
    for p in sorted(DEMO_ENVS.glob("*.exr")) if DEMO_ENVS.is_dir() else []:
        envs.append((p.stem, read_env(p), e2w))
    t_read = time.perf_counter() - t0

    rows_t = [("load bundle + sessions", t_load, ""), ("read sample clip", t_read, "")]
    renderer.reset_timings()
    bundle.reset_stats()
    gb = renderer.decompose(clip.buffers["rgb"], GB, steps, sampler, args.seed, alpha=clip.buffers.get("alpha"))
    rows_t += [(s, t, "") for s, t in renderer.timings]
    evals = bundle.stats["inverse_unet"].runs // len(GB)
    renderer.reset_timings()
    gb_cond = renderer.encode_gbuffers(gb)  # once, for every env map
    rows_t += [(s, t, "") for s, t in renderer.timings]
    relit = []
    for label, env, rot in envs:
        renderer.reset_timings()
        rgb = renderer.render(gb, env, clip.cameras, rot, steps, sampler, args.seed, gbuffer_cond=gb_cond)
        relit.append((label, env, rot, rgb))
        rows_t += [(f"[{label}] {s.removeprefix('render: ')}", t, "") for s, t in renderer.timings]

    parent = out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    try:
        write_clip(tmp / "decomposed", Clip(gb, clip.cameras, clip.fps, meta=_provenance(args, sampler, steps, renderer)))
        for i, (label, env, rot, rgb) in enumerate(relit):
            slug = "".join(c if c.isalnum() else "_" for c in label).strip("_")
            write_clip(tmp / f"relit_{i}_{slug}", Clip({"rgb": rgb}, clip.cameras, clip.fps, env=env, env_to_world=rot,
                                                       meta=_provenance(args, sampler, steps, renderer, env=label)))
        write_png(tmp / "decomposition.png", contact_sheet([("input", "rgb", clip.buffers["rgb"])] + buffer_rows(gb)))
        write_png(tmp / "relighting.png", contact_sheet([("input", "rgb", clip.buffers["rgb"])] +
                                                        [(f"relit: {lab}", "rgb", rgb) for lab, _, _, rgb in relit]))
        summary = {"sampler": sampler, "steps": steps, "seed": args.seed, "unet_evals_per_buffer": evals,
                   "envs": [lab for lab, *_ in relit], "timings_s": {s: round(t, 4) for s, t, _ in rows_t},
                   "bundle": str(bundle.path), "threads": bundle.threads}
        (tmp / "demo.json").write_text(json.dumps(summary, indent=1))
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)

    print(f"diffren demo: {clip.frames} frames {clip.width}x{clip.height}, {sampler} × {steps} steps "
          f"({evals} UNet evaluations per buffer), {bundle.threads} threads")
    w = max(len(s) for s, _, _ in rows_t)
    print(f"  {'stage':<{w}}  seconds")
    for s, t, _ in rows_t:
        print(f"  {s:<{w}}  {t:7.3f}")
    print(f"  {'total':<{w}}  {sum(t for _, t, _ in rows_t):7.3f}")
    print(f"wrote {out}/: decomposed/, {', '.join(p.name for p in sorted(out.glob('relit_*')))}, "
          f"decomposition.png, relighting.png")
    return 0


# --------------------------------------------------------------------------- entry point


def _delegate(cmd: str, rest: list[str]) -> int:
    modname = DELEGATED[cmd]
    try:
        mod = importlib.import_module(modname)
    except ModuleNotFoundError as e:
        root = (e.name or "").split(".")[0]
        if root in _TRAIN_EXTRAS:
            raise DiffrenError(f"'diffren {cmd}' needs the training extras: pip install 'diffren[train]' "
                               f"({e.name} is not installed)") from None
        if e.name and modname.startswith(e.name):
            raise DiffrenError(f"'diffren {cmd}' is not available in this installation (no module {modname})") from None
        raise
    if not hasattr(mod, "main"):
        raise DiffrenError(f"'diffren {cmd}': {modname} has no main()")
    return int(mod.main(rest) or 0)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 error, 2 bad command line, 130 interrupted)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] in DELEGATED:
            return _delegate(argv[0], argv[1:])
        args = build_parser().parse_args(argv)
        return int(args.func(args) or 0)
    except UsageError as e:
        _say(e)
        return _EXIT_USAGE
    except DiffrenError as e:
        _say(e)
        return _EXIT_ERROR
    except MemoryError:
        _say("out of memory (try fewer frames or a smaller resolution)")
        return _EXIT_ERROR
    except KeyboardInterrupt:
        _say("interrupted")
        return 130
    except SystemExit as e:  # --help / --version
        return e.code if isinstance(e.code, int) else 0


def _say(msg) -> None:
    line = " ".join(str(msg).split()) or "error"
    prefix = "" if line.startswith("diffren") else "diffren: error: "
    print(f"{prefix}{line}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
