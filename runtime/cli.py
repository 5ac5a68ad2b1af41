"""``diffren`` command line (DESIGN §5, contract): a thin layer over :mod:`runtime.pipeline`.

    diffren decompose CLIP --out DIR [--buffers albedo,normal,depth,roughness,metallic] [--det]
                                     [--no-metal] [--constant metallic=0,roughness=0.5,albedo=0.8/0.7/0.6]
                                     [--static-scene auto|on|off] [--level-floor auto|off] [--ensemble none|mirror]
                                     [--refine edges|none] [--materials auto|head|none]
    diffren render    CLIP --env ENV --out DIR [--quality preview|fast|balanced|best]   (preview: classic)
    diffren relight   CLIP --env ENV --out DIR [--no-metal] [--constant …] [--static-scene …] [--level-floor …]
    diffren edit      CLIP --out DIR [--env ENV] [--mask PNG|DIR | --mask-where EXPR] [--albedo R/G/B]
                      [--roughness V] [--metallic V] [--insert OBJ_CLIP [--depth-scale S]] [--decompose]
                      (docs/editing.md)
    footage: CLIP of decompose / relight / edit may be a video, a folder or glob of frames, or one image
             (runtime/footage.py): [--frames START:STOP[:STEP]] [--max-frames N] [--input-transfer srgb|linear]
             [--exposure EV] [--work-res auto|native|N] [--fit pad|crop] [--upsample jbu|guided|jbf|bilinear]
    lighting (render / relight / edit; runtime/envcontrols.py): [--rotate AZ[,EL]] [--spin DEG] [--env-exposure EV]
    diffren demo      [--out DIR]
    diffren synth|train|export …      (the training side; needs the [train] extras)
    common: --bundle DIR --steps N --sampler euler|heun --seed S --threads T [--quality Q] [--ort-cache DIR]
            [--precision fp32|fp16w|int8] [--vae full|tiny-decoder|tiny]
            --precision fp32|fp16w|int8   (graph variants written by `diffren export --precision`)
            --window N --overlap K   (frames per denoiser window / shared between windows;
                                      default: the bundle's train_frames and half of it)

Outputs are clip directories (DESIGN §3.1) written atomically (the clip and its PNG
contact sheet ``preview.png`` are assembled in a temporary sibling, then renamed into
place). A user error (bad argument, bad clip, bad bundle, unwritable output, frames too
large for the memory budget) exits non-zero with one line on stderr and no traceback,
and leaves no output behind; the output location and the frame size are checked before
any model runs.
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from diffren.runtime import __version__
from diffren.runtime.stages.ensemble import ENSEMBLES
from diffren.runtime.models.materials import MATERIAL_MODES
from diffren.runtime.stages.albedo_gain import ALBEDO_GAIN_MODES
from diffren.runtime.stages.refine import REFINES
from diffren.runtime.errors import ClipError, DiffrenError
from diffren.runtime.io.formats import GBUFFERS, replace_dir

#: Subcommands served by other packages: name → module whose ``main(argv) -> int`` runs it.
DELEGATED = {"synth": "diffren.synth.cli", "train": "diffren.train.cli", "export": "diffren.export.cli", "eval": "diffren.runtime.eval.cli",
             "bench": "diffren.export.bench"}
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


def _constants(s: str) -> dict[str, tuple[float, ...]]:
    """``metallic=0,roughness=0.5,albedo=0.8/0.7/0.6`` → {name: values} (checked by pipeline.parse_constants)."""
    from diffren.runtime.pipelines.decompose import CONSTANT_BUFFERS

    out = {}
    for item in (i.strip() for i in s.split(",")):
        if not item:
            continue
        name, eq, value = item.partition("=")
        name = name.strip()
        if not eq or name not in CONSTANT_BUFFERS:
            raise argparse.ArgumentTypeError(
                f"expected NAME=VALUE with NAME one of {','.join(CONSTANT_BUFFERS)}, got '{item}'")
        try:
            vals = tuple(float(v) for v in value.split("/"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"'{item}': not a number") from None
        out[name] = vals
    if not out:
        raise argparse.ArgumentTypeError("no constant named")
    return out


def _nonneg_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer ≥ 0, got '{s}'") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer ≥ 0, got '{s}'")
    return v


def _unit_values(s: str) -> tuple[float, ...]:
    """``0.8/0.2/0.1`` or ``0.5`` → values, each in [0, 1]."""
    try:
        vals = tuple(float(v) for v in s.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers in [0, 1] (R/G/B or one value), got '{s}'") from None
    if len(vals) not in (1, 3) or not all(0.0 <= v <= 1.0 for v in vals):
        raise argparse.ArgumentTypeError(f"expected 1 or 3 values in [0, 1], got '{s}'")
    return vals


def _unit(s: str) -> float:
    vals = _unit_values(s)
    if len(vals) != 1:
        raise argparse.ArgumentTypeError(f"expected one value in [0, 1], got '{s}'")
    return vals[0]


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got '{s}'") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got '{s}'")
    return v


def _where(s: str) -> str:
    from diffren.runtime.pipelines.edit import parse_where

    try:
        parse_where(s)
    except DiffrenError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return s


def _churn(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number ≥ 0, got '{s}'") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"expected a number ≥ 0, got '{s}'")
    return v


def _frame_range(s: str) -> tuple:
    from diffren.runtime.io.footage import parse_frame_range

    try:
        return parse_frame_range(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _ev(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of stops (EV), got '{s}'") from None
    if not math.isfinite(v) or abs(v) > 64:
        raise argparse.ArgumentTypeError(f"expected a number of stops in [-64, 64], got '{s}'")
    return v


def _rotate(s: str) -> tuple[float, float]:
    from diffren.runtime.shading.envcontrols import parse_rotate

    try:
        return parse_rotate(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _degrees(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees per frame, got '{s}'") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number of degrees, got '{s}'")
    return v


def _work_res(s: str):
    if s in ("auto", "native"):
        return s
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected auto, native or a short side in pixels, got '{s}'") from None
    if not 16 <= v <= 2048:
        raise argparse.ArgumentTypeError(f"expected a short side of 16 to 2048 pixels, got '{s}'")
    return v


def _footage_options() -> argparse.ArgumentParser:
    """Footage in (runtime/footage.py): videos, image frames, any resolution."""
    from diffren.runtime.io.footage import DEFAULT_MAX_FRAMES, FITS, UPSAMPLERS

    fp = _Parser(add_help=False)
    f = fp.add_argument_group("footage (CLIP as a video, a folder or glob of frames, or one image; runtime/footage.py)")
    f.add_argument("--frames", type=_frame_range, default=None, metavar="START:STOP[:STEP]",
                   help="source frames to take (STOP may be left out); also applies to a clip directory")
    f.add_argument("--max-frames", type=_positive_int, default=None, metavar="N",
                   help=f"take at most the first N selected frames (footage without it: at most {DEFAULT_MAX_FRAMES}, "
                        f"more is refused)")
    f.add_argument("--input-transfer", choices=["srgb", "linear"], default=None,
                   help="how frame values map to linear light (default: srgb for 8/16-bit frames, linear for "
                        "EXR / float TIFF)")
    f.add_argument("--exposure", type=_ev, default=0.0, metavar="EV", help="multiply the linear input by 2^EV")
    f.add_argument("--work-res", type=_work_res, default="auto", metavar="auto|native|N",
                   help="short side the models run at: auto = the bundle's training size for footage and for clip "
                        "directories larger than that (measured in README); native = as given; N pixels")
    f.add_argument("--fit", choices=list(FITS), default="pad",
                   help="make the resized frames a multiple of the models' size by padding (whole frame kept) or "
                        "by cropping the long side (the output is the cropped region); default pad")
    f.add_argument("--upsample", choices=list(UPSAMPLERS), default="jbu",
                   help="bring results back to the input's resolution, guided by the input frame: jbu (joint "
                        "bilateral upsampling, default), guided (fast guided filter), jbf (bilinear + joint "
                        "bilateral filter) or bilinear (no guide); measured in results/upsampling.md")
    return fp


def _light_options() -> argparse.ArgumentParser:
    """Relight controls (runtime/envcontrols.py)."""
    lp = _Parser(add_help=False)
    li = lp.add_argument_group("lighting (runtime/envcontrols.py)")
    li.add_argument("--rotate", type=_rotate, default=None, metavar="AZ[,EL]",
                    help="rotate the env map by AZ degrees about world up (+Y), then EL about the camera's "
                         "horizontal axis")
    li.add_argument("--spin", type=_degrees, default=None, metavar="DEG",
                    help="turntable: frame f's env map rotated by f*DEG degrees about +Y")
    li.add_argument("--env-exposure", type=_ev, default=0.0, metavar="EV", help="multiply the env map by 2^EV")
    return lp


def _output_options() -> argparse.ArgumentParser:
    """--preview / --no-exr: the options of every command that writes outputs (runtime/previews.py)."""
    op = _Parser(add_help=False)
    o = op.add_argument_group("outputs (runtime/previews.py)")
    o.add_argument("--preview", choices=["mp4", "png", "none"], default="png",
                   help="png: the contact sheet preview.png (default); mp4: also one tone-mapped mp4 per buffer / "
                        "result and preview_side_by_side.mp4 (H.264, else VP9, else MPEG-4; previews.json "
                        "names the codec); none: no preview files")
    o.add_argument("--no-exr", action="store_true",
                   help="write no frame_*.exr (previews and clip.json only: the output is then not a readable "
                        "clip directory); needs --preview png or mp4")
    o.add_argument("--report", action="store_true",
                   help="also write index.html: a static gallery of the output (previews, contact sheet, the "
                        "renderer's timings, the settings of clip.json; runtime/gallery.py)")
    return op


def _report(args, renderer) -> None:
    """--report: index.html in the (already written) output directory, written atomically."""
    if getattr(args, "report", False):
        from diffren.runtime.outputs.gallery import write_report

        write_report(args.out, args.command, renderer.timings if renderer is not None else [])


def _preview_opts(args) -> dict:
    return {"preview": getattr(args, "preview", "png"), "exr": not getattr(args, "no_exr", False)}


def build_parser() -> argparse.ArgumentParser:
    from diffren.runtime.diffusion.edm import SAMPLERS
    from diffren.runtime.models.openvino_engine import ENGINES
    from diffren.runtime.models.frame_decoders import FRAME_DECODERS
    from diffren.runtime.models.gbuffer_decoders import GBUFFER_DECODERS
    from diffren.runtime.pipelines.renderer import QUALITY_PRESETS
    from diffren.runtime.models.codec import VAE_CHOICES

    common = _Parser(add_help=False)
    g = common.add_argument_group("model and sampling")
    g.add_argument("--bundle", type=Path, default=None, help="model bundle directory (default: the shipped one)")
    g.add_argument("--quality", choices=list(QUALITY_PRESETS), default=None,
                   help="speed/accuracy preset: " + ", ".join(
                       f"{k} = {'classic renderer' if v is None else f'{v.sampler} × {v.steps} steps, hints of {v.hints.lights} lights × {v.hints.steps} march steps'}"
                       for k, v in QUALITY_PRESETS.items()))
    g.add_argument("--steps", type=_positive_int, default=None, help="sampling steps (overrides --quality)")
    g.add_argument("--sampler", choices=sorted(SAMPLERS), default=None, help="ODE sampler (overrides --quality)")
    g.add_argument("--seed", type=_seed, default=0, help="noise seed; the same seed gives the same bytes")
    g.add_argument("--churn", type=_churn, default=0.0, metavar="S",
                   help="EDM S_churn for --sampler heun: fresh noise at every step (stochastic sampling; 0 = "
                        "deterministic, the default)")
    g.add_argument("--threads", type=_positive_int, default=None, help="onnxruntime intra-op threads (default: all cores)")
    g.add_argument("--precision", choices=["fp32", "fp16w", "int8"], default="fp32",
                   help="graph precision: fp32 (the bundle's own graphs; the shipped bundle stores their weights "
                        "as fp16, computed in fp32), fp16w (fp16-stored weights, fp32 compute) or int8 (static QDQ); "
                        "graphs without the variant run as stored (default fp32)")
    g.add_argument("--vae", choices=list(VAE_CHOICES), default=None,
                   help="VAE: tiny (distilled encoder + decoder, same latent space), tiny-decoder (full encoder, "
                        "tiny decoder) or full; measured in results/BENCH.md (default: tiny when the bundle has it)")
    g.add_argument("--gbuffer-decoder", choices=list(GBUFFER_DECODERS), default=None,
                   help="decompose: decode all sampled G-buffers in one pass with the bundle's gbuffer_decoder "
                        "(joint) or one VAE decode per buffer (per-buffer); default joint where the bundle has it "
                        "and --vae is not full")
    g.add_argument("--frame-decoder", choices=list(FRAME_DECODERS), default=None,
                   help="render: decode the forward latent with the bundle's guided_decoder, which reads the "
                        "radiance hints and G-buffers at full resolution (guided), or with the VAE's decoder (vae); "
                        "default guided where the bundle has it")
    g.add_argument("--engine", choices=list(ENGINES), default="onnxruntime",
                   help="what runs the ONNX graphs: onnxruntime's CPU provider (default), or OpenVINO's CPU plugin "
                        "on the same files (needs `pip install 'diffren[openvino]'`; openvino-bf16 computes in bf16 "
                        "where the CPU has it); speed and quality of each in results/BENCH.md")
    g.add_argument("--ort-cache", type=Path, default=os.environ.get("DIFFREN_ORT_CACHE") or None, metavar="DIR",
                   help="cache onnxruntime-optimised graphs here (per machine type; never inside the bundle; "
                        "default: $DIFFREN_ORT_CACHE, else no cache)")
    g.add_argument("--window", type=_positive_int, default=None, metavar="N",
                   help="frames per denoiser window for long clips (default: the bundle's train_frames)")
    g.add_argument("--overlap", type=_nonneg_int, default=None, metavar="K",
                   help="frames shared by consecutive windows, blended at every step (default: window // 2)")

    known = _Parser(add_help=False)
    k = known.add_argument_group("known buffers (skip their sampling pass)")
    k.add_argument("--constant", type=_constants, action="append", default=[], metavar="NAME=V,…",
                   help="declare buffers constant, e.g. metallic=0,roughness=0.5,albedo=0.8/0.7/0.6")
    k.add_argument("--no-metal", action="store_true", help="the scene has no metals: metallic = 0, not estimated")
    k.add_argument("--static-scene", choices=["auto", "on", "off"], default="auto",
                   help="one value per still pixel over the clip (runtime/temporal.py): auto = where the clip's "
                        "cameras are known and identical (never for footage); on = the scene is static (e.g. a "
                        "tripod video); off = per-frame estimates")
    k.add_argument("--level-floor", choices=["auto", "off"], default="auto",
                   help="turn the estimated floor to face world up and make its depth that plane's "
                        "(runtime/ground.py): auto = where the clip's cameras are known (never for footage); "
                        "off = as estimated")
    k.add_argument("--ensemble", choices=list(ENSEMBLES), default="none",
                   help="mirror = also decompose the clip mirrored left-right and average the two estimates "
                        "(runtime/ensemble.py; twice the networks' time, measured in README)")
    k.add_argument("--refine", choices=list(REFINES), default="edges",
                   help="edges = refine albedo, normals, roughness and metallic on the frames with an edge-aware "
                        "filter so outlines follow the frames' edges (runtime/refine.py, measured in README); "
                        "none = the networks' buffers as decoded")
    k.add_argument("--materials", choices=list(MATERIAL_MODES), default="auto",
                   help="auto = with the det. model, re-estimate albedo, roughness and metallic with the bundle's "
                        "material head from the frames and the whole estimate (runtime/materials.py, measured in "
                        "README; the shipped bundle has none), where the bundle has one and every buffer is decoded; "
                        "head = require it; none = as decoded")

    k.add_argument("--albedo-gain", choices=list(ALBEDO_GAIN_MODES), default=None,
                   help="env = fit the albedo's per-channel gain, then each pixel's residual (within 1.5x), against "
                        "the frames under the clip's own env map (clip.json \"env\") or --source-env "
                        "(runtime/albedo_gain.py, measured in README): the albedo then follows the frames' exposure, "
                        "as it must for a known light; auto = env where there is such a light (relight's default); "
                        "none = exposure-invariant as estimated (decompose's default)")
    k.add_argument("--source-env", type=Path, default=None, metavar="ENV",
                   help="the light the frames were captured under (an on-set HDRI or light probe, .exr/.hdr, in the "
                        "frames' units; world space for a clip directory, the camera's for footage): --albedo-gain "
                        "fits against it instead of the clip's own env map, and auto then uses it (footage too)")

    footage, light, outputs = _footage_options(), _light_options(), _output_options()

    p = _Parser(prog="diffren", description="DiffusionRenderer on onnxruntime CPU: decompose, render, relight.")
    p.add_argument("--version", action="version", version=f"diffren {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    d = sub.add_parser("decompose", parents=[common, known, footage, outputs], help="video → G-buffers (inverse rendering)")
    d.add_argument("clip", type=Path, metavar="CLIP", help="clip directory with R,G,B, a video, image frames or an image")
    d.add_argument("--out", type=Path, required=True, help="output clip directory")
    d.add_argument("--buffers", type=_buffers, default=list(GBUFFERS),
                   help=f"comma-separated subset of {','.join(GBUFFERS)} (default: all)")
    d.add_argument("--det", action="store_true",
                   help="the deterministic one-step model; also the default when the bundle has it and no "
                        "--quality/--steps/--sampler is given (it measured better than sampling)")
    d.set_defaults(func=cmd_decompose)

    r = sub.add_parser("render", parents=[common, light, outputs], help="G-buffers + env map → video (forward rendering)")
    r.add_argument("clip", type=Path, metavar="CLIP", help="clip directory with G-buffers and cameras")
    r.add_argument("--env", type=Path, required=True,
                   help="equirectangular HDR env map (.exr or .hdr; .png/.jpg accepted with a warning)")
    r.add_argument("--out", type=Path, required=True, help="output clip directory")
    r.set_defaults(func=cmd_render)

    rl = sub.add_parser("relight", parents=[common, known, footage, light, outputs], help="video + new env map → relit video")
    rl.add_argument("clip", type=Path, metavar="CLIP", help="clip directory with R,G,B, a video, image frames or an image")
    rl.add_argument("--env", type=Path, required=True,
                    help="equirectangular HDR env map (.exr or .hdr; .png/.jpg accepted with a warning)")
    rl.add_argument("--out", type=Path, required=True, help="output clip directory")
    rl.add_argument("--det", action="store_true",
                    help="decompose with the deterministic one-step model (the default when the bundle has it "
                         "and no --quality/--steps/--sampler is given)")
    rl.set_defaults(func=cmd_relight)

    ed = sub.add_parser("edit", parents=[common, footage, light, outputs], help="edit materials / insert an object, then re-render")
    ed.add_argument("clip", type=Path, metavar="CLIP",
                    help="clip directory with G-buffers (or R,G,B to decompose), or footage (decomposed)")
    ed.add_argument("--out", type=Path, required=True, help="output clip directory")
    ed.add_argument("--env", type=Path, default=None, help="env map to render under (default: the clip's own env)")
    mk = ed.add_mutually_exclusive_group()
    mk.add_argument("--mask", type=Path, default=None, metavar="PNG|DIR",
                    help="where materials change: a PNG (white = edit) or a folder of one PNG per frame")
    mk.add_argument("--mask-where", type=_where, default=None, metavar="EXPR",
                    help="where materials change, from the clip's buffers: e.g. metallic>0.5, roughness<0.3, alpha>0.5")
    ed.add_argument("--albedo", type=_unit_values, default=None, metavar="R/G/B", help="new base color (linear)")
    ed.add_argument("--roughness", type=_unit, default=None, metavar="V", help="new roughness in [0, 1]")
    ed.add_argument("--metallic", type=_unit, default=None, metavar="V", help="new metallic in [0, 1]")
    ed.add_argument("--insert", type=Path, default=None, metavar="OBJ_CLIP",
                    help="composite this clip's G-buffers (scene camera and units; needs Z and A) by depth")
    ed.add_argument("--depth-scale", type=_positive_float, default=1.0, metavar="S",
                    help="multiply the inserted object's Z by S first (e.g. to the relative depth of a decomposed scene)")
    ed.add_argument("--decompose", action="store_true",
                    help="estimate all G-buffers from R,G,B even if the clip has them (else only missing ones)")
    ed.add_argument("--det", action="store_true",
                    help="decompose with the deterministic one-step model (the default when the bundle has it "
                         "and no --quality/--steps/--sampler is given)")
    ed.add_argument("--ensemble", choices=list(ENSEMBLES), default="none",
                    help="where buffers are estimated: mirror = also decompose the clip mirrored and average")
    ed.add_argument("--refine", choices=list(REFINES), default="edges",
                    help="where buffers are estimated: edges = outlines refined on the frames (runtime/refine.py)")
    ed.add_argument("--materials", choices=list(MATERIAL_MODES), default="auto",
                    help="where buffers are estimated: auto = albedo, roughness and metallic from the material head "
                         "(runtime/materials.py) where the bundle has one")
    ed.add_argument("--albedo-gain", choices=list(ALBEDO_GAIN_MODES), default=None,
                    help="where the albedo is estimated: its gain and per-pixel residual fitted against the frames "
                         "under the clip's own env map (or --source-env), as relight does; auto (default) = where "
                         "there is one; env = required; none = as estimated")
    ed.add_argument("--source-env", type=Path, default=None, metavar="ENV",
                    help="the light the frames were captured under, for --albedo-gain (see decompose)")
    ed.set_defaults(func=cmd_edit)

    dm = sub.add_parser("demo", parents=[common],
                        help="decompose + relight the shipped sample clip; writes mp4 previews and a gallery index.html")
    dm.add_argument("--out", type=Path, default=Path("diffren_demo"), help="output directory (default ./diffren_demo)")
    dm.set_defaults(func=cmd_demo)

    for name, mod in DELEGATED.items():  # listed for --help; dispatched before parsing
        side = "" if mod.startswith("runtime.") or mod == "diffren.export.bench" else "; needs the [train] extras"
        sub.add_parser(name, help=f"{name} … ({mod}{side})", add_help=False)
    return p


# --------------------------------------------------------------------------- shared steps


def _sampling(args, default_quality: str = "balanced") -> tuple[str, int] | None:
    """(sampler, steps) from --quality, overridden by --sampler / --steps; None = classic renderer."""
    from diffren.runtime.pipelines.renderer import quality_preset

    q = args.quality or default_quality
    preset = quality_preset(q)
    if preset is None:
        if args.command == "render":
            if args.steps or args.sampler:
                raise UsageError("diffren render: --quality preview is the classic renderer; it takes no "
                                 "--steps or --sampler")
            return None
        raise UsageError(f"diffren {args.command}: --quality preview (classic renderer) applies to render only")
    return args.sampler or preset.sampler, args.steps or preset.steps


def _hint_quality(args, default_quality: str = "balanced"):
    """The guided decoder's visibility-hint quality of the --quality tier (runtime/pipeline.py
    Tier.hints; --steps / --sampler do not change it); None for the classic renderer."""
    from diffren.runtime.pipelines.renderer import quality_preset

    preset = quality_preset(args.quality or default_quality)
    return None if preset is None else preset.hints


def _use_det(args, renderer) -> bool:
    """The one-step det. inverse model: with --det, and by default (no --quality, --steps or
    --sampler given) when the bundle has it — on the held-out split it measured better than
    15-step sampling on every inverse metric (README, Table 3). Any of those flags selects
    sampling instead."""
    if args.det:
        return True
    explicit = args.quality is not None or bool(args.steps) or bool(args.sampler)
    return not explicit and renderer.bundle.has_graph("inverse_unet_det")


def _check_out(out: Path, inputs: list[Path]) -> Path:
    """Refuse an output path that would overwrite an input, a directory that is not ours, or
    a location where nothing can be written (probed with a temporary directory, removed)."""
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
    anc = out_r.parent
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise DiffrenError(f"{out}: cannot write output here ({anc} is not a directory)")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".diffren-probe-", dir=anc))
    except OSError as e:
        raise DiffrenError(f"{out}: cannot write output here ({anc}: {e.strerror or e})") from None
    return out


def _load(args):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    bundle = load_bundle(args.bundle, threads=args.threads, cache_dir=args.ort_cache,
                         precision=getattr(args, "precision", "fp32"), engine=getattr(args, "engine", "onnxruntime"))
    for note in bundle.notes:
        print(f"diffren: note: {note}", file=sys.stderr)
    return Renderer(bundle, window=args.window, overlap=args.overlap, vae=getattr(args, "vae", None),
                    churn=getattr(args, "churn", 0.0), gbuffer_decoder=getattr(args, "gbuffer_decoder", None),
                    frame_decoder=getattr(args, "frame_decoder", None))


def _check_clip_size(renderer, clip_path: Path) -> None:
    """The memory guard on clip.json's declared size, before any frame is read (a clip.json
    that cannot be read here is left to read_clip, which names the problem). Footage is
    checked by :func:`_read_clip` at the size the models will see, before its frames are read."""
    from diffren.runtime.io.footage import is_footage

    if is_footage(clip_path):
        return
    try:
        meta = json.loads((clip_path / "clip.json").read_text())
        frames, height, width = int(meta["frames"]), int(meta["height"]), int(meta["width"])
    except Exception:
        return
    if frames >= 1 and height >= 1 and width >= 1:
        try:
            renderer.check_size(frames, height, width)
        except DiffrenError as e:
            raise DiffrenError(f"{clip_path}: {e}") from None


def _c_output_muted():
    """:func:`runtime.formats.c_output_muted`, while C libraries read user files: on a corrupt file
    the OpenEXR core prints ``(EXR_ERR_BAD_CHUNK_LEADER) …`` to fd 2 and its Python binding
    ``Warning: Exception raised reading pixel data …`` to fd 1, next to the one-line error
    the reader raises."""
    from diffren.runtime.io.formats import c_output_muted

    return c_output_muted()


def _read_clip(path: Path, need_env: bool = False, args=None, renderer=None, footage: bool = True,
               resize: bool = False):
    """A clip directory, or footage (runtime/footage.py) when ``footage`` (else refused: render).

    With ``args``: --frames / --max-frames select frames of a clip directory too; with
    ``resize`` and a ``renderer`` a clip directory is resized like footage where --work-res
    asks for it (auto: short side over the training size). Footage is read at the
    models' size, one full-resolution frame at a time; the returned FootageClip carries the
    plan that brings results back (:func:`_write_result`)."""
    from diffren.runtime.io.footage import is_footage

    if is_footage(path):
        if not footage:
            cmd = getattr(args, "command", "render")
            raise UsageError(f"diffren {cmd}: {path} is footage (a video or image frames), which has no G-buffers; "
                             f"{cmd} takes a clip directory with G-buffers: run 'diffren decompose {path} --out GB' "
                             f"first, or use 'diffren relight'")
        return _read_footage(path, args, renderer)
    from diffren.runtime.io.formats import read_clip

    try:
        with _c_output_muted():
            clip = read_clip(path, load_env=need_env)
    except (TypeError, ValueError, AttributeError, OverflowError) as e:
        # read_clip does not yet type-check every clip.json value (tests/test_runtime_fuzz.py's
        # xfail lists them); until it does, such a value is still one clear line here
        raise ClipError(f"{path / 'clip.json'}: malformed value ({type(e).__name__}: {e})") from None
    if args is None:
        return clip
    clip = _select_clip_frames(clip, args)
    if resize and renderer is not None and "rgb" in clip.buffers:
        short = _work_short_side(args, renderer, footage=False, height=clip.height, width=clip.width)
        if short is not None:
            from diffren.runtime.io.footage import plan_geometry, resize_clip

            geo = plan_geometry(clip.height, clip.width, short, renderer.bundle.pad_multiple,
                                getattr(args, "fit", "pad"))
            if geo.resized or geo.fit == "crop":
                try:
                    renderer.check_size(clip.frames, geo.work_h, geo.work_w)
                except DiffrenError as e:
                    raise DiffrenError(f"{path}: {e}") from None
                clip = resize_clip(clip, geo, getattr(args, "upsample", "jbu"))
    return clip


def _work_short_side(args, renderer, footage: bool, height: int = 0, width: int = 0):
    """Short side the models run at (None: as given), from --work-res and the bundle's training size."""
    wr = getattr(args, "work_res", "auto")
    if wr == "native":
        return None
    if isinstance(wr, int):
        return wr
    try:
        train = int(min(renderer.bundle.manifest.get("train_resolution") or (128, 128)))
    except (TypeError, ValueError):
        train = 128
    if footage:
        return train
    # a clip directory larger than the training size runs at it too (results/stage14/work_res.md: 12 held-out
    # scenes at 192² decomposed natively give normals 13.2° and relight at 21.1 dB, at 128² 9.7° and 21.8 dB)
    return train if min(height, width) > train else None


def _select_clip_frames(clip, args):
    """--frames / --max-frames on a clip directory (buffers, cameras, env_to_world)."""
    import numpy as np

    rng, mx = getattr(args, "frames", None), getattr(args, "max_frames", None)
    if rng is None and mx is None:
        clip.meta.pop("frames_selected", None)  # an earlier output's record, not this selection
        return clip
    start, stop, step = rng or (0, None, 1)
    idx = list(range(start, clip.frames if stop is None else min(stop, clip.frames), step))[:mx]
    if not idx:
        raise ClipError(f"{clip.path}: --frames selects no frame of the {clip.frames} there")
    clip.buffers = {b: np.ascontiguousarray(v[idx]) for b, v in clip.buffers.items()}
    clip.cameras = [clip.cameras[i] for i in idx]
    if clip.env_to_world is not None:
        clip.env_to_world = np.asarray(clip.env_to_world)[idx]
    clip.meta = {**clip.meta, "frames_selected": {"start": start, "stop": stop, "step": step, "max_frames": mx,
                                                  "count": len(idx)}}
    return clip


def _read_footage(path: Path, args, renderer):
    from diffren.runtime.io.footage import DEFAULT_MAX_FRAMES, FootageSource, plan_geometry, read_footage_lr

    if renderer is None:
        raise UsageError(f"{path}: footage needs a model bundle")
    src = FootageSource(path, frames=getattr(args, "frames", None), max_frames=getattr(args, "max_frames", None),
                        transfer=getattr(args, "input_transfer", None), exposure=getattr(args, "exposure", 0.0),
                        mute=_c_output_muted)
    short = _work_short_side(args, renderer, footage=True)
    geo = plan_geometry(src.height, src.width, short, renderer.bundle.pad_multiple, getattr(args, "fit", "pad"))
    frames = len(src.indices) if src.indices is not None else (getattr(args, "max_frames", None) or DEFAULT_MAX_FRAMES)
    try:
        renderer.check_size(frames, geo.work_h, geo.work_w)
    except DiffrenError as e:
        raise DiffrenError(f"{path}: {e}") from None
    clip = read_footage_lr(src, geo, getattr(args, "upsample", "jbu"))
    for note in src.notes:
        print(f"diffren: note: {path}: {note}", file=sys.stderr)
    return clip


def _read_env(path: Path, args=None):
    """An env map (.exr / .hdr; an LDR .png/.jpg with a warning), times 2^--env-exposure."""
    from diffren.runtime.shading.envcontrols import read_env_any

    warnings = []
    with _c_output_muted():  # the warning is printed once the C libraries are done
        env = read_env_any(path, warn=warnings.append, exposure_ev=getattr(args, "env_exposure", 0.0) or 0.0)
    for w in warnings:
        print(f"diffren: warning: {w}", file=sys.stderr)
    return env


def _env_exposed(env, args):
    """A clip's own env map times 2^--env-exposure."""
    import numpy as np

    ev = getattr(args, "env_exposure", 0.0) or 0.0
    return env if not ev or env is None else (env * np.float32(2.0 ** ev)).astype(np.float32)


def _env_to_world(args, clip):
    """The clip's env_to_world with --rotate / --spin composed in world space (runtime/envcontrols.py)."""
    import numpy as np

    from diffren.runtime.shading.envcontrols import compose_env_to_world

    cams = np.stack([np.asarray(c.cam_to_world, np.float64) for c in clip.cameras])
    return compose_env_to_world(clip.env_to_world, clip.frames, cams, getattr(args, "rotate", None),
                                getattr(args, "spin", None))


def _light_record(args) -> dict:
    """--rotate / --spin / --env-exposure as given, for clip.json."""
    rec = {}
    if getattr(args, "rotate", None) is not None:
        rec["rotate_deg"] = {"azimuth": args.rotate[0], "elevation": args.rotate[1]}
    if getattr(args, "spin", None):
        rec["spin_deg_per_frame"] = args.spin
    if getattr(args, "env_exposure", 0.0):
        rec["env_exposure_ev"] = args.env_exposure
    return {"env_controls": rec} if rec else {}


def _write_result(out: Path, in_clip, out_clip, sheet_rows, preview: str = "png", exr: bool = True) -> None:
    """:func:`_write_outputs`, or — for footage and resized clips — the streamed writer that
    upsamples every result frame to the input's resolution (runtime/footage.py), with the
    source and resize records in clip.json."""
    from diffren.runtime.io.footage import FootageClip, write_upsampled

    if not isinstance(in_clip, FootageClip):
        if "frames_selected" in in_clip.meta:  # --frames / --max-frames on a clip directory
            out_clip.meta["frames_selected"] = in_clip.meta["frames_selected"]
        return _write_outputs(out, out_clip, sheet_rows, preview=preview, exr=exr)
    for k in ("source", "resize", "frames_selected"):
        if k in in_clip.meta:
            out_clip.meta[k] = in_clip.meta[k]
    if in_clip.plan is None:
        return _write_outputs(out, out_clip, sheet_rows, preview=preview, exr=exr)
    from diffren.runtime.outputs.preview import contact_sheet, encode_png

    out_clip.meta["resize"] = {**in_clip.plan.record.get("resize", {}),
                               "preview": "preview.png shows the frames at the models' resolution"}
    in_clip.plan.record["resize"] = out_clip.meta["resize"]
    png = encode_png(contact_sheet(sheet_rows)) if preview != "none" else None  # before anything touches the disk
    if preview != "mp4" and exr:
        return write_upsampled(out, out_clip, in_clip.plan, png)
    _mark_outputs(out_clip.meta, preview, exr, "previews show the frames at the models' resolution")
    _staged_write(out, lambda target: write_upsampled(target, out_clip, in_clip.plan), png, sheet_rows, preview,
                  exr, out_clip.fps, note="frames at the models' resolution (the EXR frames are at the input's)")


def _camera_stage(args, name: str) -> str:
    """The mode of a post-stage that reads the clip's cameras (``--static-scene`` / ``--level-floor``):
    auto is off for footage, whose identity cameras are unknown, not static or level."""
    from diffren.runtime.io.footage import is_footage

    mode = getattr(args, name, "auto")
    return "off" if mode == "auto" and is_footage(args.clip) else mode


def _static_scene(args) -> str:
    return _camera_stage(args, "static_scene")


def _level_floor(args) -> str:
    return _camera_stage(args, "level_floor")


def _post_stage_record(renderer, args=None) -> dict:
    """clip.json provenance of the post-stages: the fraction of pixels the static-scene stage held
    still, the frames whose floor the level-floor stage turned (and by how much) and whose floor depth
    it made a plane (the fit's correlation), the albedo gains and the light they were fitted against
    (``args.source_env`` or the clip's own env map)."""
    rec = {}
    if renderer.decomposer.head_ran:
        rec["materials"] = "albedo, roughness and metallic from the material head (runtime/materials.py)"
    frac = renderer.decomposer.static_fraction
    if frac is not None:
        rec["static_scene"] = {"still_pixels": round(float(frac), 4), "how": "temporal median (runtime/temporal.py)"}
    gains = renderer.albedo_gains
    if gains is not None:
        rec["albedo_gain"] = {"gains_rgb": [None if g is None else round(float(g), 4) for g in gains],
                              "pixel_limit": renderer.gain.pixel_limit,
                              "light": (str(args.source_env) if getattr(args, "source_env", None) is not None
                                        else "the clip's own env map"),
                              "how": "per-channel gain fitted against the frames under that light, then each "
                                     "pixel's residual ratio within [1/pixel_limit, pixel_limit] "
                                     "(runtime/albedo_gain.py)"}
    turns = renderer.decomposer.floor_turns
    if turns is not None:
        rec["level_floor"] = {"turn_deg": [None if t is None else round(t, 2) for t in turns],
                              "how": "floor turned to face world up +Y (runtime/ground.py)"}
        fits = renderer.decomposer.floor_plane_fits
        if fits is not None:
            rec["level_floor"]["plane_depth_corr"] = [None if c is None else round(c, 3) for c in fits]
            rec["level_floor"]["how"] += "; its depth the plane of that normal, fitted per frame"
    return rec


def _albedo_gain_mode(args) -> str:
    """``--albedo-gain`` as given, else the command's default: auto for relight and edit (which re-render the
    estimate), none for decompose."""
    return getattr(args, "albedo_gain", None) or ("auto" if args.command in ("relight", "edit") else "none")


def _albedo_gain(args, clip, own: bool = False) -> dict:
    """The ``--albedo-gain`` keywords of decompose (``own``: of relight, whose ``env`` is the new light): the
    clip's own env map is what the gain is fitted against (``auto`` is resolved by Renderer.decompose);
    ``env`` is refused, with the clip's path, where there is none."""
    mode = _albedo_gain_mode(args)
    source = getattr(args, "source_env", None)
    if source is not None and mode == "none":
        raise UsageError(f"diffren {args.command}: --source-env is the light --albedo-gain fits against; "
                         f"it does nothing with --albedo-gain none")
    env, e2w = (_read_env(source), None) if source is not None else (clip.env, clip.env_to_world)
    if mode == "env" and env is None:
        raise UsageError(f"diffren {args.command}: --albedo-gain env needs the clip's own env map "
                         f"(clip.json \"env\") or --source-env; {args.clip} has none")
    if own:
        return {"albedo_gain": mode, "own_env": env, "own_env_to_world": e2w}
    return {"albedo_gain": mode, "env": env, "env_to_world": e2w}


def _known(args) -> dict:
    """Constant buffers from --constant (repeatable) and --no-metal."""
    consts: dict = {}
    for d in getattr(args, "constant", []) or []:
        for name, v in d.items():
            if name in consts and consts[name] != v:
                raise UsageError(f"diffren {args.command}: --constant gives {name} twice ({consts[name]} and {v})")
            consts[name] = v
    if getattr(args, "no_metal", False):
        if consts.get("metallic", (0.0,)) not in ((0.0,), (0.0, 0.0, 0.0)):
            shown = "/".join(map(str, consts["metallic"]))
            raise UsageError(f"diffren {args.command}: --no-metal contradicts --constant metallic={shown}")
        consts["metallic"] = (0.0,)
    from diffren.runtime.pipelines.decompose import parse_constants

    parse_constants(consts)  # range check before any work
    return consts


def _provenance(args, sampler: str, steps: int, renderer, **extra) -> dict:
    return {"diffren": {"command": args.command, "version": __version__, "bundle": str(renderer.bundle.path),
                        "sampler": sampler, "steps": steps, "seed": args.seed, "window": renderer.window,
                        "overlap": renderer.overlap, "vae": renderer.vae, "gbuffer_decoder": renderer.gbuffer_decoder,
                        "frame_decoder": renderer.frame_decoder, "exposure_reference": renderer.exposure_reference,
                        "churn": renderer.churn,
                        "engine": renderer.bundle.engine, "precision": renderer.bundle.precisions, **extra}}


def _write_outputs(out: Path, clip, sheet_rows, preview: str = "png", exr: bool = True) -> None:
    """Write the clip and its contact sheet ``preview.png`` atomically: both are assembled in a
    temporary sibling directory, which then replaces ``out``; on failure nothing is left
    (not even parent directories this call created). ``preview`` mp4 adds the videos of
    runtime/previews.py, none drops preview.png; ``exr`` False drops the frame_*.exr."""
    from diffren.runtime.io.formats import write_clip
    from diffren.runtime.outputs.preview import contact_sheet, encode_png

    png = encode_png(contact_sheet(sheet_rows)) if preview != "none" else None  # before anything touches the disk
    _mark_outputs(clip.meta, preview, exr)
    _staged_write(out, lambda target: write_clip(target, clip), png, sheet_rows, preview, exr, clip.fps)


def _mark_outputs(meta: dict, preview: str, exr: bool, note: str | None = None) -> None:
    """Record --preview mp4 / --no-exr in clip.json (nothing for the default png with EXR frames)."""
    if preview == "mp4":
        meta.setdefault("diffren", {})["previews"] = "previews.json" + (f" ({note})" if note else "")
    if not exr:
        meta.setdefault("diffren", {})["exr_frames"] = ("not written (--no-exr): previews only; this is not a "
                                                        "readable clip directory")


def _staged_write(out: Path, fill, png: bytes | None, sheet_rows, preview: str, exr: bool, fps: float,
                  note: str | None = None) -> None:
    """Assemble an output in a temporary sibling (``fill(target)`` writes the clip directory at
    ``target``), add the previews, then rename it over ``out``; on failure nothing is left
    (runtime/formats.py :func:`staged_output`)."""
    from diffren.runtime.io.formats import atomic_write_bytes, staged_output

    with staged_output(out) as target:
        staged = Path(fill(target))
        if png is not None:
            atomic_write_bytes(staged / "preview.png", png)
        if preview == "mp4":
            from diffren.runtime.outputs.previews import write_previews

            write_previews(staged, sheet_rows, fps, note=note)
        if not exr:
            from diffren.runtime.outputs.previews import drop_exr

            drop_exr(staged)


# --------------------------------------------------------------------------- subcommands


def _open_rgb_clip(args):
    """The shared start of decompose / relight: sampling choice, declared constants, output
    check, bundle, and the input clip (which must have R,G,B), in that order (cheap checks first)."""
    sampler, steps = _sampling(args)
    consts = _known(args)
    _check_out(args.out, [args.clip])
    renderer = _load(args)
    _check_clip_size(renderer, args.clip)
    clip = _read_clip(args.clip, need_env=_albedo_gain_mode(args) != "none", args=args, renderer=renderer,
                      resize=True)
    clip.require("rgb")
    return sampler, steps, consts, renderer, clip


def cmd_decompose(args) -> int:
    from diffren.runtime.io.formats import Clip
    from diffren.runtime.models.gbuffer_decoders import RELATIVE_DEPTH
    from diffren.runtime.outputs.preview import buffer_rows

    sampler, steps, consts, renderer, clip = _open_rgb_clip(args)
    det = _use_det(args, renderer)
    gb = renderer.decompose(clip.buffers["rgb"], args.buffers, steps, sampler, args.seed, det=det,
                            alpha=clip.buffers.get("alpha"), constants=consts, static_scene=_static_scene(args),
                            cameras=clip.cameras, level_floor=_level_floor(args), ensemble=args.ensemble,
                            refine=args.refine, materials=args.materials, **_albedo_gain(args, clip))
    meta = _provenance(args, sampler, steps, renderer, buffers=args.buffers, det=det, ensemble=args.ensemble,
                       refine=args.refine,
                       depth="relative: Z in [%g, %g] on surfaces" % RELATIVE_DEPTH,
                       constants={k: list(v) for k, v in consts.items()}, **_post_stage_record(renderer, args))
    out_clip = Clip(gb, clip.cameras, clip.fps, meta=meta)
    rows = [("input", "rgb", clip.buffers["rgb"])] + buffer_rows(gb)
    _write_result(args.out, clip, out_clip, rows, **_preview_opts(args))
    _report(args, renderer)
    how = "det. one-step" if det else f"{sampler} × {steps}"
    print(f"wrote {args.out} ({', '.join(gb)}; {clip.frames} frames, {how})")
    return 0


def cmd_render(args) -> int:
    import numpy as np

    from diffren.runtime.io.formats import Clip
    from diffren.runtime.outputs.preview import buffer_rows

    preset = _sampling(args)
    _check_out(args.out, [args.clip])
    renderer = _load(args) if preset is not None else None
    if renderer is not None:
        _check_clip_size(renderer, args.clip)
    clip = _read_clip(args.clip, args=args, footage=False)
    gb = {b: clip.buffers[b] for b in (*GBUFFERS, "alpha") if b in clip.buffers}
    if not any(b in gb for b in GBUFFERS):
        raise ClipError(f"{args.clip}: has none of the G-buffers {','.join(GBUFFERS)}; render needs at least one")
    env = _read_env(args.env, args)
    e2w = _env_to_world(args, clip)
    if preset is None:  # zero steps: the classic composite of the radiance hints (runtime/hints.py)
        from diffren.runtime.shading.hints import preview_render

        sampler, steps = "classic", 0
        try:
            rgb = preview_render(gb, env, clip.cameras, e2w, threads=args.threads or (os.cpu_count() or 1))
        except ClipError as e:
            raise ClipError(f"{args.clip}: {e}") from None
        meta = {"diffren": {"command": "render", "version": __version__, "steps": 0,
                            "renderer": "classic: split-sum IBL + screen-space shadows (runtime/hints.py)"}}
    else:
        sampler, steps = preset
        hq = _hint_quality(args)
        rgb = renderer.render(gb, env, clip.cameras, e2w, steps, sampler, args.seed, hint_quality=hq)
        meta = _provenance(args, sampler, steps, renderer, hint_quality=[hq.lights, hq.steps])
    meta["diffren"].update(env_source=str(args.env), gbuffers=[b for b in GBUFFERS if b in gb], **_light_record(args))
    if not np.all(np.isfinite(rgb)):
        raise DiffrenError(f"{args.clip}: the renderer produced NaN/Inf values")
    out_clip = Clip({"rgb": rgb}, clip.cameras, clip.fps, env=env, env_to_world=e2w, meta=meta)
    _write_outputs(args.out, out_clip, buffer_rows(gb) + [("rendered", "rgb", rgb)], **_preview_opts(args))
    _report(args, renderer)
    print(f"wrote {args.out} ({clip.frames} frames, {sampler} × {steps})")
    return 0


def cmd_relight(args) -> int:
    from diffren.runtime.io.formats import Clip
    from diffren.runtime.outputs.preview import buffer_rows

    sampler, steps, consts, renderer, clip = _open_rgb_clip(args)
    env = _read_env(args.env, args)
    e2w = _env_to_world(args, clip)
    det = _use_det(args, renderer)
    hq = _hint_quality(args)
    rgb, gb = renderer.relight(clip.buffers["rgb"], env, clip.cameras, e2w, steps, sampler,
                               args.seed, alpha=clip.buffers.get("alpha"), det=det, constants=consts, hint_quality=hq,
                               static_scene=_static_scene(args), level_floor=_level_floor(args),
                               ensemble=args.ensemble, refine=args.refine, materials=args.materials,
                               **_albedo_gain(args, clip, own=True))
    meta = _provenance(args, sampler, steps, renderer, env_source=str(args.env), det=det, ensemble=args.ensemble,
                       refine=args.refine,
                       hint_quality=[hq.lights, hq.steps], **_post_stage_record(renderer, args),
                       constants={k: list(v) for k, v in consts.items()}, **_light_record(args))
    out_clip = Clip({"rgb": rgb}, clip.cameras, clip.fps, env=env, env_to_world=e2w, meta=meta)
    rows = [("input", "rgb", clip.buffers["rgb"])] + buffer_rows(gb) + [("relit", "rgb", rgb)]
    _write_result(args.out, clip, out_clip, rows, **_preview_opts(args))
    _report(args, renderer)
    how = f"decompose det. one-step, render {sampler} × {steps}" if det else f"{sampler} × {steps}"
    print(f"wrote {args.out} ({clip.frames} frames, {how})")
    return 0


def cmd_edit(args) -> int:
    """Decompose if needed, insert / edit the G-buffers, render before and after under one env.

    The env features and the unedited G-buffers' condition are encoded once; the edited
    condition re-encodes only the buffers the edit changed (runtime/edit.py)."""
    import numpy as np

    from diffren.runtime.pipelines import edit as E
    from diffren.runtime.io.formats import Clip
    from diffren.runtime.models.gbuffer_decoders import RELATIVE_DEPTH
    from diffren.runtime.outputs.preview import buffer_rows

    sampler, steps = _sampling(args)
    materials = {k: v for k, v in (("albedo", args.albedo), ("roughness", args.roughness),
                                   ("metallic", args.metallic)) if v is not None}
    if not materials and args.insert is None:
        raise UsageError("diffren edit: nothing to edit; give --albedo, --roughness, --metallic and/or --insert")
    if (args.mask is not None or args.mask_where) and not materials:
        raise UsageError("diffren edit: --mask/--mask-where select where materials change; "
                         "give --albedo, --roughness or --metallic")
    inputs = [args.clip] + [p for p in (args.insert, args.mask, args.env) if p is not None]
    _check_out(args.out, inputs)
    renderer = _load(args)
    _check_clip_size(renderer, args.clip)
    from diffren.runtime.io.footage import is_footage

    if args.insert is not None and is_footage(args.clip):
        raise UsageError(f"diffren edit: --insert needs a clip directory scene (an object in its camera and size); "
                         f"{args.clip} is footage: decompose it first and insert into that clip")
    clip = _read_clip(args.clip, need_env=args.env is None or _albedo_gain_mode(args) != "none", args=args,
                      renderer=renderer)
    plan = getattr(clip, "plan", None)
    if args.env is not None:
        env = _read_env(args.env, args)
    elif clip.env is None:
        what = "footage has no env map" if is_footage(args.clip) else "the clip has no env map (clip.json 'env')"
        raise ClipError(f"{args.clip}: {what}; give --env ENV")
    else:
        env = _env_exposed(clip.env, args)
    e2w = _env_to_world(args, clip)
    F, H, W = clip.frames, clip.height, clip.width
    mask = None
    if args.mask is not None and plan is not None:  # a mask of the input's size, resized like the frames
        g = plan.geometry
        mask = np.stack([g.to_work(m) for m in E.load_mask(args.mask, F, g.in_h, g.in_w)])
    elif args.mask is not None:
        mask = E.load_mask(args.mask, F, H, W)  # checked before any model runs
    obj = None
    if args.insert is not None:
        obj_clip = _read_clip(args.insert)
        obj = {b: obj_clip.buffers[b] for b in (*GBUFFERS, "alpha") if b in obj_clip.buffers}
        if (obj_clip.frames, obj_clip.height, obj_clip.width) != (F, H, W):
            raise ClipError(f"{args.insert}: {obj_clip.frames} frames of {obj_clip.width}x{obj_clip.height}, the "
                            f"scene is {F} frames of {W}x{H}; the object must be in the scene's camera")

    gb = {b: clip.buffers[b] for b in (*GBUFFERS, "alpha") if b in clip.buffers}
    estimate = list(GBUFFERS) if args.decompose else [b for b in GBUFFERS if b not in gb]
    det = False
    # the gain corrects an estimated albedo against estimated normals; the clip's own buffers stay as given
    corrects = {"albedo", "normal"} <= set(estimate)
    if _albedo_gain_mode(args) == "env" and not corrects:
        raise UsageError(f"diffren edit: --albedo-gain env corrects an estimated albedo; {args.clip} has its own "
                         f"albedo or normals (add --decompose to estimate them)")
    if estimate:
        clip.require("rgb")
        det = _use_det(args, renderer)
        gain = _albedo_gain(args, clip) if corrects else {"albedo_gain": "none"}
        gb.update(renderer.decompose(clip.buffers["rgb"], estimate, steps, sampler, args.seed,
                                     alpha=gb.get("alpha"), det=det, static_scene=_static_scene(args),
                                     cameras=clip.cameras, level_floor=_level_floor(args), ensemble=args.ensemble,
                                     refine=args.refine, materials=args.materials, **gain))
    before = dict(gb)
    edited, obj_mask = gb, None
    try:
        if obj is not None:
            edited, obj_mask = E.insert_object(edited, obj, args.depth_scale)
        if materials:
            if args.mask_where:
                mask = E.mask_where(edited, args.mask_where)
            edited, _ = E.edit_materials(edited, mask, **materials)
    except DiffrenError as e:
        raise DiffrenError(f"diffren edit: {e}") from None
    changed = E.changed_buffers(before, edited)

    cond0 = renderer.encode_gbuffers(before)
    cond1 = E.reencode_gbuffers(renderer, cond0, edited, changed)
    pads = cond0[1]
    feats = renderer.encode_env(env, H + pads[0] + pads[1], W + pads[2] + pads[3], clip.cameras,
                                e2w, frames=F)
    hq = _hint_quality(args)
    rgb0 = renderer.render(before, env, clip.cameras, e2w, steps, sampler, args.seed,
                           gbuffer_cond=cond0, env_features=feats, hint_quality=hq)
    rgb1 = renderer.render(edited, env, clip.cameras, e2w, steps, sampler, args.seed,
                           gbuffer_cond=cond1, env_features=feats, hint_quality=hq)
    if not (np.all(np.isfinite(rgb0)) and np.all(np.isfinite(rgb1))):
        raise DiffrenError(f"{args.clip}: the renderer produced NaN/Inf values")
    meta = _provenance(args, sampler, steps, renderer, env_source=str(args.env or "clip"),
                       estimated=estimate, det=det if estimate else None, changed=list(changed),
                       materials={k: list(v) if isinstance(v, tuple) else v for k, v in materials.items()},
                       mask=str(args.mask) if args.mask is not None else args.mask_where,
                       insert=str(args.insert) if args.insert is not None else None,
                       depth_scale=args.depth_scale if args.insert is not None else None, **_light_record(args))
    if estimate:  # the decomposition's post-stages, as decompose records them ("materials" here is the edit)
        for key, v in _post_stage_record(renderer, args).items():
            meta["diffren"]["material_head" if key == "materials" else key] = v
    if "depth" in estimate:
        meta["diffren"]["depth"] = "relative: Z in [%g, %g] on surfaces" % RELATIVE_DEPTH
    out_clip = Clip({"rgb": rgb1, **{b: v for b, v in edited.items() if v is not None}}, clip.cameras, clip.fps,
                    env=env, env_to_world=e2w, meta=meta)
    rows = [("input", "rgb", clip.buffers["rgb"])] if "rgb" in clip.buffers else []
    rows += [("before", "rgb", rgb0)] + buffer_rows({b: before[b] for b in changed if b in before}, "before: ")
    if mask is not None:
        rows.append(("mask", "alpha", mask))
    if obj_mask is not None:
        rows.append(("object mask", "alpha", obj_mask))
    rows += buffer_rows({b: edited[b] for b in changed if b in edited}, "after: ") + [("after", "rgb", rgb1)]
    _write_result(args.out, clip, out_clip, rows, **_preview_opts(args))
    _report(args, renderer)
    print(f"wrote {args.out} (changed {', '.join(changed) or 'nothing'}; {F} frames, {sampler} × {steps})")
    return 0


def cmd_demo(args) -> int:
    import numpy as np

    from diffren.runtime.encodings import rotation_y
    from diffren.runtime.io.formats import Clip, write_clip
    from diffren.runtime.io.formats import GBUFFERS as GB
    from diffren.runtime.outputs.preview import buffer_rows, contact_sheet, write_png

    sampler, steps = _sampling(args, default_quality="fast")
    out = Path(args.out)
    if out.exists() and not (out.is_dir() and ((out / "demo.json").is_file() or not any(out.iterdir()))):
        raise UsageError(f"{out}: exists and is not an earlier demo output; refusing to replace it")
    if not SAMPLE_CLIP.is_dir():
        raise DiffrenError(f"{SAMPLE_CLIP}: the sample clip is not installed")
    t0 = time.perf_counter()
    renderer = _load(args)
    bundle = renderer.bundle
    det_graph = "inverse_unet_det" if bundle.has_graph("inverse_unet_det") else "inverse_unet"
    for name in (renderer.vae_encoder_graph, renderer.vae_decoder_graph, det_graph, "env_encoder", "forward_unet"):
        bundle.session(name)  # every session the demo uses, made before the timed stages
    from diffren.runtime.encodings import tonemap

    tonemap(np.ones((1, 1, 3), np.float32))  # imports colour-science (~0.8 s, once per process) here, not in a stage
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
        envs.append((p.stem, _read_env(p), e2w))
    t_read = time.perf_counter() - t0

    rows_t = [("load bundle + sessions + imports", t_load, ""), ("read sample clip", t_read, "")]
    renderer.reset_timings()
    bundle.reset_stats()
    # the one-step det. model where the bundle has it: it measured better than sampling on the
    # held-out split (README, Table 3), and costs one UNet call per buffer
    det = bundle.has_graph("inverse_unet_det")
    gb = renderer.decompose(clip.buffers["rgb"], GB, steps, sampler, args.seed, det=det,
                            alpha=clip.buffers.get("alpha"), cameras=clip.cameras)
    rows_t += [(s, t, "") for s, t in renderer.timings]
    evals = bundle.stats["inverse_unet_det" if det else "inverse_unet"].runs // len(GB)
    renderer.reset_timings()
    # relit as `diffren relight` does by default: the albedo's gain from the clip's own light
    # (runtime/albedo_gain.py); the decomposition shown is decompose's default, exposure-invariant
    t0 = time.perf_counter()
    gb_relit, gains = renderer.gain(gb, clip.buffers["rgb"], clip.env, clip.cameras, clip.env_to_world,
                                    threads=bundle.threads)
    rows_t.append(("albedo gain from the clip's own light (relighting)", time.perf_counter() - t0, ""))
    gb_cond = renderer.encode_gbuffers(gb_relit)  # once, for every env map
    rows_t += [(s, t, "") for s, t in renderer.timings]
    relit = []
    for label, env, rot in envs:
        renderer.reset_timings()
        rgb = renderer.render(gb_relit, env, clip.cameras, rot, steps, sampler, args.seed, gbuffer_cond=gb_cond,
                              hint_quality=_hint_quality(args, default_quality="fast"))
        relit.append((label, env, rot, rgb))
        rows_t += [(f"[{label}] {s.removeprefix('render: ')}", t, "") for s, t in renderer.timings]

    parent = out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    try:
        from diffren.runtime.outputs import gallery
        from diffren.runtime.outputs.previews import write_previews

        inp = [("input", "rgb", clip.buffers["rgb"])]
        meta = _provenance(args, sampler, steps, renderer)
        meta["diffren"]["previews"] = "previews.json"
        write_clip(tmp / "decomposed", Clip(gb, clip.cameras, clip.fps, meta=meta))
        write_previews(tmp / "decomposed", inp + buffer_rows(gb), clip.fps)
        sections = [gallery.section(tmp, "decomposed", "decomposition", images=["decomposition.png"],
                                    timings=[(s, t) for s, t, _ in rows_t if not s.startswith("[")])]
        for i, (label, env, rot, rgb) in enumerate(relit):
            slug = "".join(c if c.isalnum() else "_" for c in label).strip("_")
            meta = _provenance(args, sampler, steps, renderer, env=label)
            meta["diffren"]["previews"] = "previews.json"
            write_clip(tmp / f"relit_{i}_{slug}", Clip({"rgb": rgb}, clip.cameras, clip.fps, env=env, env_to_world=rot,
                                                       meta=meta))
            write_previews(tmp / f"relit_{i}_{slug}", inp + [(f"relit: {label}", "rgb", rgb)], clip.fps)
            sections.append(gallery.section(tmp, f"relit_{i}_{slug}", f"relit: {label}", images=["relighting.png"],
                                            timings=[(s, t) for s, t, _ in rows_t if s.startswith(f"[{label}] ")]))
        write_png(tmp / "decomposition.png", contact_sheet(inp + buffer_rows(gb)))
        write_png(tmp / "relighting.png",
                  contact_sheet(inp + [(f"relit: {lab}", "rgb", rgb) for lab, _, _, rgb in relit]))
        summary = {"sampler": sampler, "steps": steps, "seed": args.seed, "unet_evals_per_buffer": evals,
                   "decompose": "det. one-step" if det else f"{sampler} × {steps}",
                   "envs": [lab for lab, *_ in relit], "timings_s": {s: round(t, 4) for s, t, _ in rows_t},
                   "relit_albedo_gains_rgb": [None if g is None else round(float(g), 4) for g in gains],
                   "bundle": str(bundle.path), "threads": bundle.threads,
                   "clip": f"{clip.frames} frames {clip.width}x{clip.height}", "gallery": gallery.INDEX}
        (tmp / "demo.json").write_text(json.dumps(summary, indent=1))
        gallery.write_gallery(tmp, "diffren demo", sections,
                              summary={k: v for k, v in summary.items() if k != "timings_s"},
                              timings=[(s, t) for s, t, _ in rows_t])
        replace_dir(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)

    how = "decompose: det. one-step" if det else f"decompose: {sampler} × {steps}"
    print(f"diffren demo: {clip.frames} frames {clip.width}x{clip.height}, {how} ({evals} UNet evaluations "
          f"per buffer), render: {sampler} × {steps}, {bundle.threads} threads")
    w = max(len(s) for s, _, _ in rows_t)
    print(f"  {'stage':<{w}}  seconds")
    for s, t, _ in rows_t:
        print(f"  {s:<{w}}  {t:7.3f}")
    print(f"  {'total':<{w}}  {sum(t for _, t, _ in rows_t):7.3f}")
    print(f"wrote {out}/: decomposed/, {', '.join(p.name for p in sorted(out.glob('relit_*')))}, "
          f"decomposition.png, relighting.png, index.html (gallery)")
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
        if getattr(args, "no_exr", False) and getattr(args, "preview", None) == "none":
            raise UsageError(f"diffren {args.command}: --no-exr with --preview none would write nothing; "
                             f"give --preview mp4 or png")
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
    except OSError as e:  # the environment, not a bug: disk full, permissions, a vanished file
        where = f"{e.filename}: " if e.filename else ""
        _say(f"{where}{e.strerror or e}")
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
