"""``diffren`` command line (DESIGN §5, contract): parse, build the options, call one pipeline, write its output.

    diffren decompose CLIP --out DIR [--buffers albedo,normal,depth,roughness,metallic] [--det]
                                     [--no-metal] [--constant metallic=0,roughness=0.5,albedo=0.8/0.7/0.6]
                                     [--static-scene auto|on|off] [--level-floor auto|off] [--ensemble auto|none|mirror]
                                     [--refine edges|none] [--materials auto|head|none]
    diffren render    CLIP --env ENV --out DIR [--quality preview|fast|balanced|best]   (preview: classic)
    diffren relight   CLIP --env ENV --out DIR [--no-metal] [--constant …] [--static-scene …] [--level-floor …]
    diffren edit      CLIP --out DIR [--env ENV] [--mask PNG|DIR | --mask-where EXPR] [--albedo R/G/B]
                      [--roughness V] [--metallic V] [--insert OBJ_CLIP [--depth-scale S]] [--decompose]
                      (docs/editing.md)
    footage: CLIP of decompose / relight / edit may be a video, a folder or glob of frames, or one image
             (runtime/io/footage.py): [--frames START:STOP[:STEP]] [--max-frames N] [--input-transfer srgb|linear]
             [--exposure EV] [--work-res auto|native|N] [--fit pad|crop] [--upsample jbu|guided|jbf|bilinear]
    lighting (render / relight / edit; runtime/shading/envcontrols.py): [--rotate AZ[,EL]] [--spin DEG]
             [--env-exposure EV]
    outputs: [--preview png|mp4|none] [--no-exr] [--report] [--overwrite]
    diffren demo      [--out DIR] [--overwrite]
    diffren synth|train|export|eval|bench …      (synth, train, export: the training side; the [train] extras)
    common: --bundle DIR --steps N --sampler euler|heun --seed S --threads T [--quality Q] [--ort-cache DIR]
            [--precision fp32|fp16w|int8] [--vae full|tiny-decoder|tiny]
            --window N --overlap K   (frames per denoiser window / shared between windows;
                                      default: the bundle's train_frames and half of it)
    diffren --version

Each command builds its job's options (frozen dataclasses, validated when made), checks the output
location, loads the bundle, calls one pipeline (runtime/pipelines/clips.py, edit.py, demo.py) and writes
the output object it returns (runtime/outputs/write.py, demo.py). Outputs are clip directories (DESIGN
§3.1) written atomically (the clip and its PNG contact sheet ``preview.png`` are assembled in a temporary
sibling, then renamed into place). ``--out`` on an existing, non-empty directory is refused unless
``--overwrite`` is given (and even then unless it is an earlier output): no run deletes a user's files.
A user error (bad argument, bad clip, bad bundle, unwritable output, frames too large for the memory
budget) exits non-zero with one line on stderr and no traceback, and leaves no output behind; the output
location and the frame size are checked before any model runs.
"""
from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import time
from pathlib import Path

from diffren.runtime import __version__
from diffren.runtime.models.materials import MATERIAL_MODES
from diffren.runtime.stages.albedo_gain import ALBEDO_GAIN_MODES
from diffren.runtime.stages.ensemble import ENSEMBLES
from diffren.runtime.stages.flow_filter import RADIUS as TEMPORAL_RADIUS
from diffren.runtime.stages.refine import REFINES
from diffren.runtime.errors import DiffrenError, OptionsError
from diffren.runtime.io.formats import GBUFFERS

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


#: A bad command line, or options that do not go together (exit 2).
UsageError = OptionsError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(f"{self.prog}: error: {message}")


# --------------------------------------------------------------------------- argument types


def _number(cast, what: str, ok):
    """An argparse type: ``cast`` of the text, refused as "expected {what}" unless ``ok(value)``."""

    def parse(s: str):
        try:
            v = cast(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got '{s}'") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {what}, got '{s}'")
        return v

    return parse


_positive_int = _number(int, "a positive integer", lambda v: v >= 1)
_nonneg_int = _number(int, "an integer ≥ 0", lambda v: v >= 0)
_seed = _nonneg_int
_positive_float = _number(float, "a positive number", lambda v: 0 < v < math.inf)
_churn = _number(float, "a number ≥ 0", lambda v: 0 <= v < math.inf)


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


def _where(s: str) -> str:
    from diffren.runtime.pipelines.edit import parse_where

    try:
        parse_where(s)
    except DiffrenError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return s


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
    from diffren.runtime.shading.envcontrols import check_spin

    try:
        return check_spin(float(s))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e) if "[" in str(e) else f"expected degrees per frame, got '{s}'") from None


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
    """--preview / --no-exr / --report / --overwrite: the options of every command that writes a clip."""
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
    o.add_argument("--overwrite", action="store_true",
                   help="replace an earlier output at --out (without it an existing, non-empty --out is refused; "
                        "a directory that is not an output of diffren is refused even with it)")
    return op



def _common_options() -> argparse.ArgumentParser:
    """Model and sampling: the options of every command that runs the models."""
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

    return common


def _known_options() -> argparse.ArgumentParser:
    """Known buffers and the decomposition's post-stages (decompose, relight)."""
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
    k.add_argument("--ensemble", choices=list(ENSEMBLES), default="auto",
                   help="mirror = also decompose the clip mirrored left-right and average the two estimates "
                        "(runtime/stages/ensemble.py; twice the networks' time); auto = mirror for the "
                        "full-resolution pixel network, none for the latent model")
    k.add_argument("--refine", choices=list(REFINES), default="edges",
                   help="edges = refine albedo, normals, roughness and metallic on the frames with an edge-aware "
                        "filter so outlines follow the frames' edges (runtime/refine.py, measured in README); "
                        "none = the networks' buffers as decoded")
    k.add_argument("--multiview-depth", choices=["off", "on"], default="off",
                   help="on = where the clip's cameras move, fuse the depth with the frames' own multi-view "
                        "triangulation (runtime/stages/multiview.py; the depth is then in the cameras' units, "
                        "clip.json diffren.multiview_depth says where it came from); off = relative, as estimated")
    k.add_argument("--poses", choices=["auto", "estimate", "off"], default="auto",
                   help="estimate = where the clip's cameras do not move, estimate relative poses from the frames "
                        "for the multi-view geometry (the network's hint, --multiview-depth; "
                        "runtime/stages/footage_poses.py, clip.json diffren.poses records them); auto = estimate "
                        "for footage with --multiview-depth on, else off; off = none")
    k.add_argument("--temporal", choices=["flow", "off"], default="flow",
                   help="flow = filter albedo, normals, roughness and metallic along the frames' own optical flow "
                        "over ±--temporal-radius frames, and relight's relit frames along the same flow "
                        "(runtime/stages/flow_filter.py: less flicker, motion and occlusions kept; measured in "
                        "docs/results.md); off = as estimated per window")
    k.add_argument("--temporal-radius", type=int, default=TEMPORAL_RADIUS, metavar="N",
                   help=f"frames either side that --temporal flow averages with (default {TEMPORAL_RADIUS}; "
                        "larger: steadier on long still shots, the filter's time grows with it)")
    k.add_argument("--estimator", choices=["auto", "latent", "pixel"], default="auto",
                   help="auto = for the det. one-pass decomposition (the default) pixel where the bundle has its "
                        "pixel_inverse graph (the shipped one has), else latent; with --steps / --quality, latent; "
                        "pixel = the full-resolution video network (runtime/models/pixel_estimator.py; "
                        "train/inverse_campaign.py trains it), with the clip's multi-view depth as its hint where "
                        "its cameras move; latent = the latent diffusion inverse model (its det. one step by "
                        "default, or sampled)")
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

    return known


def _add_edit(sub, parents) -> None:
    ed = sub.add_parser("edit", parents=parents, help="edit materials / insert an object, then re-render")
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
    ed.add_argument("--ensemble", choices=list(ENSEMBLES), default="auto",
                    help="where buffers are estimated: mirror = also decompose the clip mirrored and average; "
                         "auto = mirror for the pixel network")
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


def build_parser() -> argparse.ArgumentParser:
    common, known = _common_options(), _known_options()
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

    _add_edit(sub, [common, footage, light, outputs])

    dm = sub.add_parser("demo", parents=[common],
                        help="decompose + relight the shipped sample clip; writes mp4 previews and a gallery index.html")
    dm.add_argument("--out", type=Path, default=Path("diffren_demo"), help="output directory (default ./diffren_demo)")
    dm.add_argument("--overwrite", action="store_true",
                    help="replace an earlier demo output at --out (without it an existing, non-empty --out is refused)")
    dm.set_defaults(func=cmd_demo)

    for name, mod in DELEGATED.items():  # listed for --help; dispatched before parsing
        runtime_side = mod.startswith("diffren.runtime.") or mod == "diffren.export.bench"
        side = "" if runtime_side else "; needs the [train] extras"
        sub.add_parser(name, help=f"{name} … ({mod}{side})", add_help=False)
    return p


# --------------------------------------------------------------------------- options from the command line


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
    """The guided decoder's visibility-hint quality of the --quality tier (runtime/pipelines/renderer.py
    Tier.hints; --steps / --sampler do not change it); None for the classic renderer."""
    from diffren.runtime.pipelines.renderer import quality_preset

    preset = quality_preset(args.quality or default_quality)
    return None if preset is None else preset.hints


def _render_options(args, default_quality: str = "balanced"):
    """The forward render's options from --quality / --steps / --sampler / --seed (None: the classic renderer)."""
    from diffren.runtime.pipelines.render import RenderOptions

    preset = _sampling(args, default_quality)
    if preset is None:
        return None
    sampler, steps = preset
    return RenderOptions(steps, sampler, args.seed, _hint_quality(args, default_quality))


def _use_det(args, renderer) -> bool:
    """The one-step det. inverse model: with --det, and by default (no --quality, --steps or
    --sampler given) when the bundle has it — on the held-out split it measured better than
    15-step sampling on every inverse metric (README, Table 3). Any of those flags selects
    sampling instead."""
    if args.det:
        return True
    explicit = args.quality is not None or bool(args.steps) or bool(args.sampler)
    return not explicit and renderer.bundle.has_graph("inverse_unet_det")


def _camera_stage(args, name: str) -> str:
    """The mode of a post-stage that reads the clip's cameras (``--static-scene`` / ``--level-floor``):
    auto is off for footage, whose identity cameras are unknown, not static or level."""
    from diffren.runtime.io.footage import is_footage

    mode = getattr(args, name, "auto")
    return "off" if mode == "auto" and is_footage(args.clip) else mode


def _static_scene(args) -> str:
    return _camera_stage(args, "static_scene")


def _poses(args) -> str:
    """``--poses``: auto is estimate for footage (identity cameras: unknown) whose depth is asked to be
    multi-view (``--multiview-depth on``), else off: as the network's hint alone the estimated poses measured
    level (docs/results.md), and they cost time."""
    from diffren.runtime.io.footage import is_footage

    mode = getattr(args, "poses", "auto")
    if mode != "auto":
        return mode
    return "estimate" if is_footage(args.clip) and getattr(args, "multiview_depth", "off") == "on" else "off"


def _level_floor(args) -> str:
    return _camera_stage(args, "level_floor")


def _albedo_gain_mode(args) -> str:
    """``--albedo-gain`` as given, else the command's default: auto for relight and edit (which re-render the
    estimate), none for decompose."""
    return getattr(args, "albedo_gain", None) or ("auto" if args.command in ("relight", "edit") else "none")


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


def _decompose_options(args, renderer, sampling: tuple[str, int], buffers=None, constants=None):
    """The decomposition's options: the sampling, det. (--det, or the bundle's default), the post-stages."""
    from diffren.runtime.io.formats import GBUFFERS as GB
    from diffren.runtime.pipelines.decompose import DecomposeOptions

    sampler, steps = sampling
    return DecomposeOptions(tuple(buffers or GB), steps, sampler, args.seed, det=_use_det(args, renderer),
                            constants=constants or {}, ensemble=args.ensemble, materials=args.materials,
                            refine=args.refine, level_floor=_level_floor(args), static_scene=_static_scene(args),
                            albedo_gain=_albedo_gain_mode(args), estimator=getattr(args, "estimator", "auto"),
                            multiview_depth=getattr(args, "multiview_depth", "off"),
                            poses=_poses(args),
                            temporal=getattr(args, "temporal", "flow"),
                            temporal_radius=getattr(args, "temporal_radius", TEMPORAL_RADIUS))


def _input_options(args):
    """Where the input is and how it is read (the footage options, --source-env)."""
    from diffren.runtime.io.inputs import InputOptions

    return InputOptions(args.clip, frames=getattr(args, "frames", None), max_frames=getattr(args, "max_frames", None),
                        transfer=getattr(args, "input_transfer", None), exposure=getattr(args, "exposure", 0.0),
                        work_res=getattr(args, "work_res", "auto"), fit=getattr(args, "fit", "pad"),
                        upsample=getattr(args, "upsample", "jbu"), source_env=getattr(args, "source_env", None))


def _light(args):
    from diffren.runtime.shading.envcontrols import LightOptions

    return LightOptions(getattr(args, "env", None), getattr(args, "rotate", None), getattr(args, "spin", None),
                        getattr(args, "env_exposure", 0.0) or 0.0)


def _outputs(args):
    from diffren.runtime.outputs.write import OutputOptions

    return OutputOptions(args.out, getattr(args, "preview", "png"), not getattr(args, "no_exr", False),
                         getattr(args, "report", False), getattr(args, "overwrite", False))


def _load(args):
    """The renderer of --bundle and the model options; the bundle's notes said."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    bundle = load_bundle(args.bundle, threads=args.threads, cache_dir=args.ort_cache,
                         precision=getattr(args, "precision", "fp32"), engine=getattr(args, "engine", "onnxruntime"))
    for note in bundle.notes:
        _note(f"note: {note}")
    return Renderer(bundle, window=args.window, overlap=args.overlap, vae=getattr(args, "vae", None),
                    churn=getattr(args, "churn", 0.0), gbuffer_decoder=getattr(args, "gbuffer_decoder", None),
                    frame_decoder=getattr(args, "frame_decoder", None))


def _note(line: str) -> None:
    """A note or warning for the user (footage conversions, an LDR env map, bundle fallbacks): one stderr line."""
    print(f"diffren: {line}", file=sys.stderr)


def _write(output, args) -> int:
    """Write a pipeline's output object where --out says, and say so."""
    from diffren.runtime.outputs.write import write_output

    write_output(output, _outputs(args))
    print(f"wrote {args.out} {output.summary}")
    return 0


# --------------------------------------------------------------------------- subcommands
# each: the options from the command line (cheap checks first), the output location, the model, one
# pipeline (runtime/pipelines/), its output object written (runtime/outputs/write.py)


def cmd_decompose(args) -> int:
    from diffren.runtime.outputs.write import check_output
    from diffren.runtime.pipelines.clips import DecomposeJob, decompose_clip

    sampling, consts, inputs = _sampling(args), _known(args), _input_options(args)
    check_output(args.out, [args.clip], _outputs(args).overwrite)
    renderer = _load(args)
    job = DecomposeJob(inputs, _decompose_options(args, renderer, sampling, args.buffers, consts))
    return _write(decompose_clip(renderer, job, say=_note), args)


def cmd_render(args) -> int:
    from diffren.runtime.outputs.write import check_output
    from diffren.runtime.pipelines.clips import RenderJob, render_clip

    options, inputs, light = _render_options(args), _input_options(args), _light(args)
    check_output(args.out, [args.clip], _outputs(args).overwrite)
    renderer = _load(args) if options is not None else None
    return _write(render_clip(renderer, RenderJob(inputs, light, options, args.threads), say=_note), args)


def cmd_relight(args) -> int:
    from diffren.runtime.outputs.write import check_output
    from diffren.runtime.pipelines.clips import RelightJob, relight_clip
    from diffren.runtime.pipelines.relight import RelightOptions

    render, consts, inputs, light = _render_options(args), _known(args), _input_options(args), _light(args)
    check_output(args.out, [args.clip], _outputs(args).overwrite)
    renderer = _load(args)
    decompose = _decompose_options(args, renderer, (render.sampler, render.steps), constants=consts)
    job = RelightJob(inputs, light, RelightOptions(decompose, render))
    return _write(relight_clip(renderer, job, say=_note), args)


def cmd_edit(args) -> int:
    """Decompose if needed, insert / edit the G-buffers, render before and after under one env
    (runtime/pipelines/edit.py ``edit_clip``)."""
    from diffren.runtime.outputs.write import check_output
    from diffren.runtime.pipelines.edit import EditJob, EditOptions, edit_clip

    render, inputs, light = _render_options(args), _input_options(args), _light(args)
    edit = EditOptions(args.albedo, args.roughness, args.metallic, args.mask, args.mask_where, args.insert,
                       args.depth_scale, args.decompose)
    check_output(args.out, [args.clip] + [p for p in (args.insert, args.mask, args.env) if p is not None],
                 _outputs(args).overwrite)
    renderer = _load(args)
    decompose = _decompose_options(args, renderer, (render.sampler, render.steps))
    return _write(edit_clip(renderer, EditJob(inputs, light, edit, decompose, render), say=_note), args)


def cmd_demo(args) -> int:
    from diffren.runtime.outputs.demo import write_demo
    from diffren.runtime.outputs.write import check_output
    from diffren.runtime.pipelines.demo import DemoOptions, run_demo

    options = DemoOptions(SAMPLE_CLIP, DEMO_ENVS, _render_options(args, default_quality="fast"))
    check_output(args.out, [], args.overwrite, marker="demo.json")
    t0 = time.perf_counter()
    renderer = _load(args)
    output = run_demo(renderer, options, load_seconds=time.perf_counter() - t0)
    write_demo(output, args.out)
    print("\n".join(output.report_lines(Path(args.out))))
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
