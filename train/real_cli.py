"""``diffren train real-clips | pseudo-label | forward-lora`` (wired into train/cli.py).

Parsers only import light modules; torch is imported when forward-lora runs.
"""
from __future__ import annotations

import json

from diffren.runtime.errors import DiffrenError

REAL_COMMANDS = ("real-clips", "pseudo-label", "forward-lora")


def add_parsers(sub, common) -> None:
    """Add the real-domain subcommands to ``diffren train``'s subparsers (``common``: train/cli.py's _common)."""
    from .real import PHOTOS

    p = sub.add_parser("real-clips", help="short pan/zoom 'real videos' from skimage.data photographs (RGB only)")
    p.add_argument("--out", required=True, help="directory receiving one clip directory per clip")
    p.add_argument("--photos", default=",".join(PHOTOS), help=f"comma-separated, from {','.join(PHOTOS)}")
    p.add_argument("--clips-per-photo", type=int, default=2)
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--exposure", type=float, default=1.0, help="radiance of a white pixel after sRGB decoding")
    p.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("pseudo-label", help="label real clips with the bundle's inverse model + an SH lighting fit")
    p.add_argument("--clips", required=True, help="directory of clip directories (RGB)")
    p.add_argument("--bundle", required=True, help="model bundle directory")
    p.add_argument("--out", required=True, help="directory receiving the labelled clips (may equal --clips)")
    p.add_argument("--steps", type=int, default=15, help="sampling steps when the bundle has no one-step model")
    p.add_argument("--sampler", default="euler")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-det", action="store_true", help="sample even if the bundle has the one-step model")
    p.add_argument("--ridge", type=float, default=1e-3, help="relative Tikhonov weight of the SH fit")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads")
    p.add_argument("--max-clips", type=int, default=None)

    p = sub.add_parser("forward-lora", help="fine-tune the forward model with a real-domain LoRA")
    common(p, 2000, 2)
    p.add_argument("--real", required=True, help="pseudo-labelled real clips (or their image / latent cache)")
    p.add_argument("--init", default=None, help="dir with forward + env_encoder (+ vae) to start from (default: --out)")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--vae", default=None)
    p.add_argument("--latents", default=None)
    p.add_argument("--real-cache", default=None)
    p.add_argument("--real-latents", default=None)
    p.add_argument("--lora-lr", type=float, default=1e-4)
    p.add_argument("--rank", type=int, default=4)
    p.add_argument("--alpha", type=float, default=None, help="LoRA alpha (default: rank)")
    p.add_argument("--targets", default="attn,res", help="comma-separated of attn,res,emb,skip,io")
    p.add_argument("--freeze-base", action="store_true", help="train the LoRA alone (base θ frozen)")
    p.add_argument("--real-weight", type=float, default=1.0)
    p.add_argument("--ema", type=float, default=0.999)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--grad-clip", type=float, default=1.0)
    p.add_argument("--cond-dropout", type=float, default=0.05)


def run(args, command) -> int:
    if args.cmd == "real-clips":
        from .real import make_real_clips

        photos = [s for s in args.photos.split(",") if s]
        paths = make_real_clips(args.out, photos, args.clips_per_photo, args.frames, args.size, args.seed, args.exposure)
        print(json.dumps({"clips": [str(p) for p in paths]}))
        return 0
    if args.cmd == "pseudo-label":
        from .real import pseudo_label

        s = pseudo_label(args.clips, args.bundle, args.out, steps=args.steps, sampler=args.sampler, seed=args.seed,
                         det=False if args.no_det else None, threads=args.threads, ridge=args.ridge,
                         max_clips=args.max_clips)
        print(json.dumps({k: v for k, v in s.items() if k != "clips"}))
        return 0
    from .lora import LoRAConfig
    from .train_lora import LoRATrainArgs, train_forward_lora

    a = LoRATrainArgs(
        data=args.data, real=args.real, out=args.out, init=args.init, steps=args.steps, seed=args.seed,
        batch=args.batch, frames=args.frames, threads=args.threads, lora_lr=args.lora_lr, warmup=args.warmup,
        grad_clip=args.grad_clip, ema=args.ema, cond_dropout=args.cond_dropout, rank=args.rank, alpha=args.alpha,
        targets=tuple(t for t in args.targets.split(",") if t), freeze_base=args.freeze_base,
        real_weight=args.real_weight, ckpt_every=args.ckpt_every, log_every=args.log_every, vae=args.vae,
        cache=args.cache, latents=args.latents, real_cache=args.real_cache, real_latents=args.real_latents,
        workers=args.workers, command=command, progress=not args.no_progress,
    )
    if args.lr is not None:
        a.lr = args.lr
    try:
        LoRAConfig(rank=a.rank, alpha=float(a.alpha or a.rank), targets=a.targets)
    except ValueError as e:
        raise DiffrenError(str(e)) from None
    print(json.dumps(train_forward_lora(a)))
    return 0
