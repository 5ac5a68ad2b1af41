"""``diffren export --ckpt DIR --out BUNDLE_DIR [--opset 18] [--no-verify] [--lora-scale S] [--storage fp32|fp16w]
[--precision fp16w,int8 --calib CLIPS]``: checkpoints → bundle."""
from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffren export",
                                description="Export the trained checkpoints (vae, env_encoder, inverse, forward "
                                            "[, inverse_det]) to an ONNX model bundle with manifest.json.")
    p.add_argument("--ckpt", required=True, help="directory holding NAME.safetensors + NAME.json checkpoints")
    p.add_argument("--out", required=True, help="bundle directory to write (replaced if it exists)")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime-vs-torch check of each graph")
    p.add_argument("--precision", default="", metavar="P[,P]",
                   help="also write precision variants: fp16w (fp16-stored weights) and/or int8 (static QDQ, "
                        "calibrated on --calib clips), e.g. --precision fp16w,int8")
    p.add_argument("--storage", choices=("fp32", "fp16w"), default="fp32",
                   help="how the bundle's own graphs are stored: fp32, or fp16w (fp16 weights folded back to fp32 "
                        "by onnxruntime at load: half the bytes, fp32 compute; the shipped bundle's choice)")
    p.add_argument("--calib", nargs="+", default=[], metavar="CLIP",
                   help="calibration clip directories (or split directories holding clips) for int8")
    p.add_argument("--lora-scale", type=float, default=None,
                   help="merge CKPT/forward_lora into the forward UNet at this scale (default 1.0 when it exists)")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "export":
        argv = argv[1:]
    args = build_parser().parse_args(argv)
    from pathlib import Path

    from diffren.runtime.errors import DiffrenError

    from .bundle import ExportError, export_bundle

    if not Path(args.ckpt).is_dir():
        print(f"diffren export: {args.ckpt}: not a directory", file=sys.stderr)
        return 2
    try:
        precisions = [p.strip() for p in args.precision.split(",") if p.strip()]
        calib = _calib_clips(args.calib)
        manifest = export_bundle(args.ckpt, args.out, opset=args.opset, verify=not args.no_verify,
                                 precisions=precisions, calib_clips=calib, lora_scale=args.lora_scale,
                                 storage=args.storage)
    except (ExportError, FileNotFoundError, ValueError, DiffrenError) as e:
        print(f"diffren export: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: {', '.join(manifest['graphs'])}")
    return 0


def _calib_clips(paths) -> list:
    """Clip directories from --calib: each path is a clip (has clip.json) or a folder of clips."""
    from pathlib import Path

    out = []
    for p in map(Path, paths):
        if (p / "clip.json").is_file():
            out.append(p)
        elif p.is_dir():
            out.extend(sorted(c for c in p.iterdir() if (c / "clip.json").is_file() and not c.name.endswith(".relit")))
        else:
            raise ValueError(f"{p}: not a clip directory")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
