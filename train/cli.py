"""``diffren train …``: build caches, train the VAE, the denoisers and the det. variant.

    diffren train cache       --data DIR [--cache CACHE] [--workers W]
    diffren train vae         --data DIR --out CKPT_DIR --steps N [--seed S] [--batch B] [--threads T]
    diffren train vae --decoder-from VAE_DIR ...   (decoder-only fine-tune: latents stay valid)
    diffren train vae-tiny    --data DIR --out CKPT_DIR [--vae VAE_DIR] --steps N  (train/train_tiny_vae.py)
    diffren train gbuffer-decoder --data DIR --out CKPT_DIR [--vae VAE_DIR] --steps N
                              (the five G-buffers in one decode; train/train_gbuffer_decoder.py)
    diffren train latents     --data DIR --out CKPT_DIR [--vae CKPT_DIR] [--latents LAT_DIR]
    diffren train inverse     --data DIR --out CKPT_DIR --steps N [...]
    diffren train forward     --data DIR --out CKPT_DIR --steps N [...]
    diffren train inverse-det --data DIR --out CKPT_DIR --steps N [--init CKPT_DIR] [...]
    diffren train guided-cache --data DIR --bundle BUNDLE --cache CACHE [--steps 4 --extra-steps 15]
    diffren train guided-decoder --cache CACHE --out CKPT_DIR --steps N   (train/train_guided_decoder.py:
                              the forward renderer's full-resolution decoder on radiance hints)
    diffren train guided-gbuffer-cache --data DIR --bundle BUNDLE --cache CACHE
    diffren train guided-gbuffer-decoder --cache CACHE --out CKPT_DIR --steps N  (train/train_guided_gbuffer.py)
    diffren train material-cache --data DIR --bundle BUNDLE --cache CACHE
    diffren train material-head --cache CACHE --out CKPT_DIR --steps N  (train/train_material_head.py)
    diffren train inverse-e2e --cache GGCACHE --bundle BUNDLE --ckpt CKPT_DIR --out DIR --steps N
                              (train/e2e_inverse.py: the det. model fine-tuned end to end through its decoders)
    diffren train inverse-campaign --state DIR --data DIR --tune DIR [--hours H]
                              (train/inverse_campaign.py: the full-resolution inverse network's
                              resumable campaign: renders its data, learning curve, promotion)
    diffren train eval-vae    --data EVAL_DIR --out CKPT_DIR
    diffren train recover     --out CKPT_DIR [--bundle BUNDLE] [--only a,b]   (train/recover.py: the
                              checkpoints a bundle was exported from, rebuilt from its graphs)
    diffren train wise-ft     --base CKPT_DIR --tuned CKPT_DIR --name NAME --alpha A --out CKPT_DIR
                              (train/wise_ft.py: a fine-tune interpolated with its starting point)
    diffren train real-clips   --out DIR [--photos a,b] [--clips-per-photo K]     (train/real.py)
    diffren train pseudo-label --clips DIR --bundle BUNDLE --out DIR [--steps N]  (train/real.py)
    diffren train forward-lora --data SYNTH_DIR --real REAL_DIR --out CKPT_DIR --steps N [--init DIR]
                                                                       (train/train_lora.py)

``--data`` is a clip directory (its image cache ``DIR.cache`` is built or updated first),
an image cache, or (denoisers) a latent cache. Model sizes are the model classes' default
configs; ``--small`` picks tiny ones (tests). All checkpoints of a run family share one
``CKPT_DIR`` (vae, inverse, forward, env_encoder, inverse_det), as export expects.
"""
from __future__ import annotations

import argparse
import json
import sys

from diffren.runtime.errors import DiffrenError


def _common(p: argparse.ArgumentParser, steps_default: int, batch_default: int) -> None:
    p.add_argument("--data", required=True, help="clip directory, image cache, or latent cache")
    p.add_argument("--out", required=True, help="checkpoint directory")
    p.add_argument("--steps", type=int, default=steps_default, help="total training steps (a resumed run continues to N)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=batch_default)
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--small", action="store_true", help="tiny model configs (tests)")
    p.add_argument("--cache", default=None, help="image cache dir (default: DATA.cache)")
    p.add_argument("--workers", type=int, default=1, help="processes reading EXRs when building a cache")
    p.add_argument("--no-progress", action="store_true")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="diffren train", description="train diffren's models (torch, CPU)")
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("cache", help="encode a clip directory into an image cache")
    p.add_argument("--data", required=True)
    p.add_argument("--cache", default=None, help="output dir (default: DATA.cache)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--max-clips", type=int, default=None)

    p = sub.add_parser("vae", help="train the VAE")
    _common(p, 20000, 8)
    p.add_argument("--crop", type=int, default=64, help="random crop size (0 = full frames)")
    p.add_argument("--loss", choices=("l1", "l2"), default="l1")
    p.add_argument("--kl-weight", type=float, default=1e-6)
    p.add_argument("--eval-data", default=None, help="held-out clip dir or image cache for the PSNR report")
    p.add_argument("--holdout", type=float, default=0.05, help="held-out fraction/count when no --eval-data")
    p.add_argument("--eval-clips", type=int, default=16)
    p.add_argument("--eval-frames", type=int, default=2)
    p.add_argument("--decoder-from", default=None, metavar="CKPT_DIR",
                   help="fine-tune only the decoder of this VAE (encoder frozen: its latents and the denoisers stay valid)")

    p = sub.add_parser("vae-tiny", help="distil the tiny VAE (fast encode/decode) into a trained VAE's latent space")
    _common(p, 4000, 16)
    p.add_argument("--vae", default=None, help="dir with the full VAE checkpoint (default: --out)")
    p.add_argument("--latents", default=None, help="latent cache dir (default: CACHE.latents/<vae id>)")
    p.add_argument("--crop", type=int, default=64, help="decoder crop in pixels, a multiple of 8 (0 = full frames)")
    p.add_argument("--enc-weight", type=float, default=1.0, help="weight of the encoder's latent MSE")
    p.add_argument("--eval-data", default=None, help="held-out clip dir or image cache for the PSNR report")
    p.add_argument("--eval-clips", type=int, default=32)

    p = sub.add_parser("gbuffer-decoder", help="train the G-buffer decoder (five buffers in one decode) in a VAE's latent space")
    _common(p, 4000, 16)
    p.add_argument("--vae", default=None, help="dir with the full VAE checkpoint (and vae_tiny, compared; default: --out)")
    p.add_argument("--latents", default=None, help="latent cache dir (default: CACHE.latents/<vae id>)")
    p.add_argument("--crop", type=int, default=64, help="crop in pixels, a multiple of 8 (0 = full frames)")
    p.add_argument("--keep", type=float, default=0.7, help="per-buffer keep probability of a partial sample")
    p.add_argument("--p-all", type=float, default=0.5, help="probability that a sample has all five buffers")
    p.add_argument("--eval-data", default=None, help="held-out clip dir or image cache for the PSNR report")
    p.add_argument("--eval-clips", type=int, default=32)
    p.add_argument("--eval-frames", type=int, default=2)

    p = sub.add_parser("eval-vae", help="reconstruction PSNR per kind of a trained VAE")
    p.add_argument("--data", required=True, help="clip dir or image cache")
    p.add_argument("--out", required=True, help="checkpoint dir holding vae")
    p.add_argument("--clips", type=int, default=16)
    p.add_argument("--frames", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cache", default=None)
    p.add_argument("--workers", type=int, default=1)

    p = sub.add_parser("latents", help="encode an image cache with the trained VAE into a latent cache")
    p.add_argument("--data", required=True, help="clip dir or image cache")
    p.add_argument("--out", required=True, help="checkpoint dir holding vae (unless --vae)")
    p.add_argument("--vae", default=None)
    p.add_argument("--latents", default=None, help="output dir (default: CACHE.latents/<vae id>)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cache", default=None)
    p.add_argument("--workers", type=int, default=1)

    for mode, help_ in (("inverse", "train the inverse renderer"), ("forward", "train the forward renderer + env encoder"),
                        ("inverse-det", "fine-tune the inverse model into the one-step deterministic variant")):
        p = sub.add_parser(mode, help=help_)
        _common(p, 20000 if mode != "inverse-det" else 2000, 2)
        p.add_argument("--frames", type=int, default=8, help="frames per clip window")
        p.add_argument("--frames-mix", default=None, metavar="F[:W],...",
                       help="mix window lengths, e.g. 1,2,4,8 or 1:1,8:3 (weights): each step one length F with "
                            "round(batch·frames/F) clips (default: always --frames)")
        p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                       help="where the models train (cuda: cuda:LOCAL_RANK under torchrun)")
        p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                       help="bf16: forward passes under torch.autocast(bfloat16); weights stay fp32")
        p.add_argument("--vae", default=None, help="dir with the VAE checkpoint (default: --out)")
        p.add_argument("--latents", default=None, help="latent cache dir (default: CACHE.latents/<vae id>)")
        p.add_argument("--ema", type=float, default=0.999)
        p.add_argument("--warmup", type=int, default=100)
        p.add_argument("--grad-clip", type=float, default=1.0)
        if mode == "forward":
            p.add_argument("--cond-dropout", type=float, default=0.05)
        if mode == "inverse-det":
            p.add_argument("--init", default=None, help="dir with the inverse checkpoint (default: --out)")
            p.add_argument("--det-input", choices=("zeros", "noise"), default="zeros",
                           help="x_σ at σ_det: zeros (as the runtime runs it) or σ_det·ε")
    p = sub.add_parser("recover", help="rebuild the torch checkpoints of a bundle from its graphs (to train on)")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--bundle", default=None, help="model bundle (default: the shipped one)")
    p.add_argument("--only", default=None, help="comma-separated checkpoint names (default: all the manifest records)")

    p = sub.add_parser("wise-ft", help="a fine-tuned checkpoint interpolated with its starting point (train/wise_ft.py)")
    p.add_argument("--base", required=True, help="checkpoint directory the fine-tune started from")
    p.add_argument("--tuned", required=True, help="checkpoint directory of the fine-tune")
    p.add_argument("--name", required=True, help="checkpoint name in both (e.g. guided_decoder)")
    p.add_argument("--alpha", type=float, required=True, help="0: the base, 1: the fine-tune")
    p.add_argument("--out", required=True, help="checkpoint directory to write")

    p = sub.add_parser("guided-cache", help="the forward model's latents + radiance hints of a clip directory, "
                                            "for the guided decoder (train/train_guided_decoder.py)")
    p.add_argument("--data", required=True, help="clip directory (clips with R,G,B, G-buffers and env map)")
    p.add_argument("--bundle", required=True, help="the bundle whose forward model makes the latents")
    p.add_argument("--cache", required=True, help="output directory (resumable)")
    p.add_argument("--steps", type=int, default=4, help="Euler steps of every clip's latent")
    p.add_argument("--extra-steps", type=int, default=15, help="Euler steps of the second latent (0: none)")
    p.add_argument("--extra-every", type=int, default=3, help="every k-th clip gets the second latent")
    p.add_argument("--hint-qualities", default=None,
                   help="visibility-hint qualities LIGHTSxSTEPS,… cycled over the clips (default: the runtime's)")
    p.add_argument("--shard", default="0/1", help="fill only clips k with k %% n == i (i/n; processes share a cache)")
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-progress", action="store_true")
    p = sub.add_parser("guided-decoder", help="train the forward renderer's full-resolution guided decoder")
    p.add_argument("--cache", required=True, help="guided cache (diffren train guided-cache)")
    p.add_argument("--out", required=True, help="checkpoint directory")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", type=int, default=64, help="crop size in pixels (multiple of 8; 0 = full frames)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--small", action="store_true", help="a tiny decoder (tests)")
    p.add_argument("--init", default=None, help="checkpoint directory to fine-tune from")
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--eval-cache", default=None, help="guided cache of a held-out split for the report")
    p.add_argument("--shift", type=float, default=0.0,
                   help="share of crops at a random sub-cell offset, their latent resampled there (0-1)")
    p.add_argument("--no-progress", action="store_true")

    def cache_parser(cmd: str, help_: str) -> None:
        """A cache made by running a bundle over a clip directory (guided-gbuffer-cache, material-cache)."""
        p = sub.add_parser(cmd, help=help_)
        p.add_argument("--data", required=True)
        p.add_argument("--bundle", required=True)
        p.add_argument("--cache", required=True)
        p.add_argument("--shard", default="0/1", help="fill only clips k with k %% n == i (i/n; processes share a cache)")
        p.add_argument("--max-clips", type=int, default=None)
        p.add_argument("--threads", type=int, default=1)
        p.add_argument("--no-progress", action="store_true")

    cache_parser("guided-gbuffer-cache", "det. latents, joint decodes and frames of a clip directory, "
                                         "for the guided G-buffer decoder (train/train_guided_gbuffer.py)")
    p = sub.add_parser("guided-gbuffer-decoder", help="train the inverse renderer's full-resolution guided G-buffer decoder")
    p.add_argument("--cache", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--crop", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--small", action="store_true")
    p.add_argument("--init", default=None, help="checkpoint directory to fine-tune from")
    p.add_argument("--widths", default=None, help="decoder widths at H,H/2,H/4,H/8, e.g. 24,48,64,96 "
                                                  "(default: gbuffer_config's; ignored with --init)")
    p.add_argument("--latent-blocks", type=int, default=None, help="residual blocks after the latent joins (with "
                                                                    "--init: grown to this many, identity at the start)")
    p.add_argument("--angle", action="store_true", help="normals' angular loss: the angle itself, not 1 − cos")
    p.add_argument("--scalar-l2", type=float, default=0.0, help="weight of an MSE on roughness and metallic")
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--eval-cache", default=None)
    p.add_argument("--no-progress", action="store_true")

    cache_parser("material-cache", "the det. networks' estimate, frames and true materials of a clip directory, "
                                   "for the material head (train/train_material_head.py)")
    p = sub.add_parser("material-head", help="train the inverse renderer's material head (roughness, metallic)")
    p.add_argument("--cache", required=True, help="a material cache, or several separated by commas")
    p.add_argument("--out", required=True)
    p.add_argument("--eval-cache", default=None, help="material cache of a held-out split for the report")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=2, help="clips per step")
    p.add_argument("--frames", type=int, default=8, help="frames per clip per step (a random window)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--small", action="store_true", help="a tiny head (tests)")
    p.add_argument("--no-temporal", action="store_true",
                   help="no per-level pooling over frames (the context at the deepest level only)")
    p.add_argument("--no-albedo", action="store_true", help="roughness and metallic only (the albedo as estimated)")
    p.add_argument("--ckpt-every", type=int, default=250)
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("inverse-e2e", help="fine-tune the det. inverse model end to end through the G-buffer "
                                          "decoders with pixel-space task losses")
    p.add_argument("--cache", required=True, help="a guided-gbuffer-cache (normalised frames, coverage, target codes)")
    p.add_argument("--bundle", required=True, help="the bundle whose RGB encoder makes the condition")
    p.add_argument("--ckpt", required=True, help="checkpoints to start from (inverse_det, gbuffer_decoder, "
                                                 "guided_gbuffer_decoder)")
    p.add_argument("--out", required=True)
    p.add_argument("--eval-cache", default=None)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames-mix", default="8:0.5,4:0.2,2:0.15,1:0.15",
                   help="window lengths and their probabilities (8 frames per step in all)")
    p.add_argument("--crop", type=int, default=64, help="decoder crop in pixels (0 = whole frames)")
    p.add_argument("--lr-unet", type=float, default=2e-5)
    p.add_argument("--lr-decoder", type=float, default=2e-4)
    p.add_argument("--base-weight", type=float, default=0.5, help="weight of the joint decoder's task loss")
    p.add_argument("--scalar-l2", type=float, default=0.0, help="weight of an MSE term on roughness and metallic")
    p.add_argument("--scalar-l1", type=float, default=1.0,
                   help="weight of their L1 term (0: the MSE alone, whose minimiser is the mean an RMSE rewards)")
    p.add_argument("--angle", action="store_true", help="normals' angular loss: the angle itself, not 1 − cos")
    p.add_argument("--anchor", default=None, help="checkpoint dir whose frozen chain gives the targets of "
                                                  "--anchor-buffers (distillation in place of the truth)")
    p.add_argument("--anchor-buffers", default="roughness,metallic")
    p.add_argument("--anchor-latent", type=float, default=0.0,
                   help="weight of an MSE between the anchored buffers' det. latents and the anchor's")
    p.add_argument("--pixel-cond", action="store_true",
                   help="the det. UNet also reads the full-resolution frames (a zero-initialised patch stem)")
    p.add_argument("--pixel-width", type=int, default=64, help="width of that patch stem")
    p.add_argument("--lr-pixel", type=float, default=3e-4, help="learning rate of the patch stem")
    p.add_argument("--augment", action="store_true",
                   help="mirror training windows left-right (the normal's x negated) with p = 1/2")
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--max-clips", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--ckpt-every", type=int, default=250)
    p.add_argument("--no-progress", action="store_true")

    from .real_cli import add_parsers  # real domain: real-clips, pseudo-label, forward-lora

    add_parsers(sub, _common)
    from .campaign_cli import add_parser as add_campaign

    add_campaign(sub)
    return ap


def main(argv: list[str]) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    command = ["diffren", "train", *argv]
    try:
        return _run(args, command)
    except DiffrenError as e:
        print(f"diffren train: {e}", file=sys.stderr)
        return 1


def _run(args, command) -> int:
    from . import data as D

    if args.cmd == "inverse-campaign":
        from .campaign_cli import run_cli

        return run_cli(args)

    if args.cmd == "cache":
        store = D.build_image_cache(args.data, args.cache, workers=args.workers, max_clips=args.max_clips)
        rate = D.cache_read_rate(store)
        D.log(f"cache read: {rate:.0f} images/s (random single-image reads)")
        return 0

    if args.cmd == "recover":
        from .recover import recover_checkpoints

        names = [n for n in args.only.split(",") if n] if args.only else None
        print(json.dumps(recover_checkpoints(args.bundle, args.out, names, log=D.log)))
        return 0

    if args.cmd == "wise-ft":
        from .wise_ft import wise_ft

        print(json.dumps(wise_ft(args.base, args.tuned, args.name, args.alpha, args.out, command=command)))
        return 0

    if args.cmd == "guided-cache":
        from diffren.runtime.shading.hints import parse_hint_quality
        from diffren.synth.cli import parse_shard

        from .train_guided_decoder import build_cache

        try:
            qualities = [parse_hint_quality(q) for q in args.hint_qualities.split(",")] if args.hint_qualities else None
        except ValueError as e:
            raise DiffrenError(f"--hint-qualities: {e}") from None
        print(json.dumps(build_cache(args.data, args.bundle, args.cache, args.steps, args.extra_steps, args.extra_every,
                                     args.threads, args.seed, args.max_clips, not args.no_progress, qualities,
                                     parse_shard(args.shard))))
        return 0
    if args.cmd in ("guided-gbuffer-cache", "material-cache"):  # the same arguments, one builder each
        from diffren.synth.cli import parse_shard

        if args.cmd == "guided-gbuffer-cache":
            from .train_guided_gbuffer import build_cache as build
        else:
            from .train_material_head import build_cache as build
        print(json.dumps(build(args.data, args.bundle, args.cache, args.threads, args.max_clips, not args.no_progress,
                               parse_shard(args.shard))))
        return 0
    if args.cmd == "guided-gbuffer-decoder":
        from . import train_guided_gbuffer as TGG

        g = TGG.GuidedGBufferTrainArgs(cache=args.cache, out=args.out, steps=args.steps, seed=args.seed,
                                       batch=args.batch, crop=args.crop, lr=args.lr, threads=args.threads,
                                       small=args.small, init=args.init, ckpt_every=args.ckpt_every, eval_cache=args.eval_cache,
                                       widths=tuple(int(w) for w in args.widths.split(",")) if args.widths else None,
                                       latent_blocks=args.latent_blocks, angle=args.angle, scalar_l2=args.scalar_l2,
                                       command=command, progress=not args.no_progress)
        print(json.dumps(TGG.train_guided_gbuffer_decoder(g)))
        return 0
    if args.cmd == "material-head":
        from . import train_material_head as TMH

        m = TMH.MaterialHeadTrainArgs(cache=args.cache, out=args.out, eval_cache=args.eval_cache, steps=args.steps,
                                      seed=args.seed, batch=args.batch, frames=args.frames, lr=args.lr,
                                      threads=args.threads, small=args.small, temporal=not args.no_temporal, albedo=not args.no_albedo,
                                      ckpt_every=args.ckpt_every,
                                      max_clips=args.max_clips, command=command, progress=not args.no_progress)
        print(json.dumps(TMH.train_material_head(m)))
        return 0
    if args.cmd == "inverse-e2e":
        from . import e2e_inverse as E2E

        e = E2E.E2EArgs(cache=args.cache, bundle=args.bundle, ckpt=args.ckpt, out=args.out, eval_cache=args.eval_cache,
                        steps=args.steps, seed=args.seed, frames_mix=args.frames_mix, crop=args.crop,
                        lr_unet=args.lr_unet, lr_decoder=args.lr_decoder, base_weight=args.base_weight,
                        scalar_l2=args.scalar_l2, scalar_l1=args.scalar_l1, angle=args.angle, anchor=args.anchor,
                        anchor_buffers=args.anchor_buffers, anchor_latent=args.anchor_latent,
                        pixel_cond=args.pixel_cond, pixel_width=args.pixel_width, lr_pixel=args.lr_pixel,
                        augment=args.augment, warmup=args.warmup,
                        max_clips=args.max_clips, threads=args.threads, ckpt_every=args.ckpt_every, command=command,
                        progress=not args.no_progress)
        print(json.dumps(E2E.train_inverse_e2e(e)))
        return 0
    if args.cmd == "guided-decoder":
        from . import train_guided_decoder as TGD

        g = TGD.GuidedDecoderTrainArgs(cache=args.cache, out=args.out, steps=args.steps, seed=args.seed, batch=args.batch,
                                       crop=args.crop, lr=args.lr, threads=args.threads, small=args.small, init=args.init,
                                       ckpt_every=args.ckpt_every, eval_cache=args.eval_cache, command=command,
                                       progress=not args.no_progress, shift=args.shift)
        print(json.dumps(TGD.train_guided_decoder(g)))
        return 0

    from .real_cli import REAL_COMMANDS

    if args.cmd in REAL_COMMANDS:
        from .real_cli import run as run_real

        return run_real(args, command)

    from . import train_vae as TV

    if args.cmd == "vae":
        a = TV.VAETrainArgs(
            data=args.data, out=args.out, steps=args.steps, seed=args.seed, batch=args.batch, threads=args.threads,
            small=args.small, crop=args.crop or None, loss=args.loss, kl_weight=args.kl_weight,
            ckpt_every=args.ckpt_every, log_every=args.log_every, cache=args.cache, workers=args.workers,
            eval_data=args.eval_data, holdout=args.holdout, eval_clips=args.eval_clips, eval_frames=args.eval_frames,
            decoder_from=args.decoder_from, command=command, progress=not args.no_progress,
        )
        if args.lr is not None:
            a.lr = args.lr
        print(json.dumps(TV.train_vae(a)))
        return 0
    if args.cmd == "vae-tiny":
        from . import train_tiny_vae as TT

        t = TT.TinyVAETrainArgs(
            data=args.data, out=args.out, vae=args.vae, steps=args.steps, seed=args.seed, batch=args.batch,
            threads=args.threads, crop=args.crop, enc_weight=args.enc_weight, small=args.small,
            ckpt_every=args.ckpt_every, log_every=args.log_every, cache=args.cache, latents=args.latents,
            workers=args.workers, eval_data=args.eval_data, eval_clips=args.eval_clips, command=command,
            progress=not args.no_progress,
        )
        if args.lr is not None:
            t.lr = args.lr
        print(json.dumps(TT.train_tiny_vae(t)))
        return 0
    if args.cmd == "gbuffer-decoder":
        from . import train_gbuffer_decoder as TG

        g = TG.GBufferDecoderTrainArgs(
            data=args.data, out=args.out, vae=args.vae, steps=args.steps, seed=args.seed, batch=args.batch,
            threads=args.threads, crop=args.crop, keep=args.keep, p_all=args.p_all, small=args.small,
            ckpt_every=args.ckpt_every, log_every=args.log_every, cache=args.cache, latents=args.latents,
            workers=args.workers, eval_data=args.eval_data, eval_clips=args.eval_clips, eval_frames=args.eval_frames,
            command=command, progress=not args.no_progress,
        )
        if args.lr is not None:
            g.lr = args.lr
        print(json.dumps(TG.train_gbuffer_decoder(g)))
        return 0
    if args.cmd == "eval-vae":
        TV.set_threads(args.threads)
        vae, _, _ = TV.load_vae(args.out)
        store = D.resolve_image_cache(args.data, args.cache, workers=args.workers)
        ids = list(range(len(store)))[: args.clips]
        print(json.dumps(TV.evaluate_vae(vae, store, ids, args.frames)))
        return 0
    if args.cmd == "latents":
        store = D.resolve_image_cache(args.data, args.cache, workers=args.workers)
        lat = TV.build_latents(store, args.vae or args.out, args.latents, args.threads)
        D.log(f"latent cache {lat.path}: {len(lat)} clips (latent_scale {lat.index['latent_scale']:.4f})")
        print(lat.path)
        return 0

    from . import train_denoiser as TD

    a = TD.DenoiserTrainArgs(
        mode=args.cmd, data=args.data, out=args.out, steps=args.steps, seed=args.seed, batch=args.batch,
        frames=args.frames, threads=args.threads, small=args.small, ema=args.ema, warmup=args.warmup,
        grad_clip=args.grad_clip, ckpt_every=args.ckpt_every, log_every=args.log_every, vae=args.vae,
        cache=args.cache, latents=args.latents, workers=args.workers, command=command,
        progress=not args.no_progress, frames_mix=args.frames_mix, device=args.device, precision=args.precision,
    )
    if args.lr is not None:
        a.lr = args.lr
    if args.cmd == "forward":
        a.cond_dropout = args.cond_dropout
    if args.cmd == "inverse-det":
        a.init = args.init
        a.det_input = args.det_input
    summary = TD.train_denoiser(a)
    if summary.get("rank", 0) == 0:  # under torchrun: rank 0 reports
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
