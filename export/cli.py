"""``diffren export --ckpt DIR --out BUNDLE_DIR [--opset 18] [--no-verify]``: checkpoints → bundle."""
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
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "export":
        argv = argv[1:]
    args = build_parser().parse_args(argv)
    from pathlib import Path

    from .bundle import ExportError, export_bundle

    if not Path(args.ckpt).is_dir():
        print(f"diffren export: {args.ckpt}: not a directory", file=sys.stderr)
        return 2
    try:
        manifest = export_bundle(args.ckpt, args.out, opset=args.opset, verify=not args.no_verify)
    except (ExportError, FileNotFoundError, ValueError) as e:
        print(f"diffren export: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: {', '.join(manifest['graphs'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
