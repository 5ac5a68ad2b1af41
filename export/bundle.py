"""Checkpoints → model bundle (ONNX graphs + manifest.json), and tiny checkpoints for tests.

``export_bundle(ckpt_dir, out_dir)`` reads the checkpoints vae, env_encoder, inverse,
forward (and inverse_det if present), checks they fit together and the contract, exports
every graph, verifies each against torch with onnxruntime, and writes the manifest. The
bundle is written into a temporary sibling and renamed into place, so a failure leaves no
partial bundle.
"""
from __future__ import annotations

import math
import shutil
import tempfile
import warnings
from pathlib import Path

import torch

from diffren.runtime.contract import DET_PIXEL_CHANNELS, FORWARD_COND_CHANNELS, LATENT_CHANNELS
from diffren.runtime.io.formats import GBUFFERS, replace_dir
from diffren.train.checkpoint import checkpoint_paths, load_checkpoint, save_checkpoint
from diffren.train.data import vae_identity
from diffren.train.env_encoder import EnvEncoder, EnvEncoderConfig
from diffren.train.guided_decoder import GuidedDecoderConfig
from diffren.train.tiny_vae import GBufferDecoderConfig, TinyVAEConfig
from diffren.train.unet import SpatioTemporalUNet, UNetConfig
from diffren.train.vae import VAE, VAEConfig

from .manifest import build_manifest, graph_entry, write_manifest
from .onnx_export import DEFAULT_OPSET, export_graph, parity

#: graph name → (checkpoint name, role in the models dict)
GRAPH_SOURCES: dict[str, tuple[str, str]] = {
    "vae_encoder": ("vae", "vae"),
    "vae_decoder": ("vae", "vae"),
    "env_encoder": ("env_encoder", "env_encoder"),
    "inverse_unet": ("inverse", "unet"),
    "forward_unet": ("forward", "unet"),
    "inverse_unet_det": ("inverse_det", "unet"),
    "vae_encoder_tiny": ("vae_tiny", "vae"),
    "vae_decoder_tiny": ("vae_tiny", "vae"),
    "gbuffer_decoder": ("gbuffer_decoder", "gbuffer_decoder"),
    "guided_decoder": ("guided_decoder", "guided_decoder"),
    "guided_gbuffer_decoder": ("guided_gbuffer_decoder", "guided_gbuffer_decoder"),
    "material_head": ("material_head", "material_head"),
    "pixel_inverse": ("pixel_inverse", "pixel_inverse"),
}
#: Checkpoints a bundle may add to the required four (each makes optional graphs).
OPTIONAL_CHECKPOINTS = ("inverse_det", "vae_tiny", "gbuffer_decoder", "guided_decoder", "guided_gbuffer_decoder",
                        "material_head", "pixel_inverse")
#: Accept ORT − torch up to this fraction of the output's max |value| (fp32 graphs).
PARITY_REL_TOL = 1e-4


class ExportError(RuntimeError):
    """Checkpoints that cannot make a valid bundle, or a graph that fails its parity check."""


def _check_models(models: dict[str, tuple], vae_space: str | None = None) -> None:
    """Refuse checkpoints that do not fit together. ``vae_space``: the VAE's latent-space
    identity (train.data.vae_identity), which a tiny VAE must have been distilled into."""
    inv = models["inverse"][1]
    fwd = models["forward"][1]
    env = models["env_encoder"][1]
    if inv.cond_channels != LATENT_CHANNELS or inv.n_domains != len(GBUFFERS) or inv.env_channels is not None:
        raise ExportError(f"inverse: need cond_channels={LATENT_CHANNELS}, n_domains={len(GBUFFERS)}, "
                          f"no env; got {inv.cond_channels}, {inv.n_domains}, {inv.env_channels}")
    if fwd.cond_channels != FORWARD_COND_CHANNELS or fwd.n_domains != 0 or fwd.env_channels is None:
        raise ExportError(f"forward: need cond_channels={FORWARD_COND_CHANNELS}, n_domains=0, env_channels; "
                          f"got {fwd.cond_channels}, {fwd.n_domains}, {fwd.env_channels}")
    if tuple(env.channels) != tuple(fwd.env_channels):
        raise ExportError(f"env_encoder channels {env.channels} ≠ forward UNet env_channels {fwd.env_channels}")
    if "inverse_det" in models:
        import dataclasses

        det = models["inverse_det"][1]
        if det.pixel_channels not in (0, DET_PIXEL_CHANNELS):
            raise ExportError(f"inverse_det reads {det.pixel_channels} pixel channels; the runtime makes "
                              f"{DET_PIXEL_CHANNELS} (runtime/guided.py det_pixel_cond)")
        if dataclasses.replace(det, pixel_channels=0, pixel_width=inv.pixel_width) != inv:
            warnings.warn("inverse_det has a different config from inverse; exporting it as is")
    for name, cmd in (("vae_tiny", "vae-tiny"), ("gbuffer_decoder", "gbuffer-decoder")):
        if name not in models:
            continue
        tiny, vae = models[name][2], models["vae"][2]
        if tiny.get("latent_id") is None or (vae_space is not None and tiny["latent_id"] != vae_space):
            raise ExportError(f"{name} was trained in the latent space {tiny.get('latent_id')}, the VAE's is "
                              f"{vae_space}: retrain it with `diffren train {cmd} --vae` on this VAE")
        if abs(float(tiny.get("latent_scale", 0)) - float(vae.get("latent_scale", -1))) > 1e-6:
            raise ExportError(f"{name} latent_scale {tiny.get('latent_scale')} ≠ the VAE's {vae.get('latent_scale')}")
    for name, unet_cfg in (("inverse", inv), ("forward", fwd)):
        if unet_cfg.in_channels != LATENT_CHANNELS or unet_cfg.out_channels != LATENT_CHANNELS:
            raise ExportError(f"{name}: in/out channels must be {LATENT_CHANNELS}")


def load_models(ckpt_dir) -> dict[str, tuple]:
    """{checkpoint name: (model, config, extra)} for every checkpoint a bundle uses."""
    names = ["vae", "env_encoder", "inverse", "forward"]
    names += [n for n in OPTIONAL_CHECKPOINTS if checkpoint_paths(ckpt_dir, n)[1].is_file()]
    out = {}
    for n in names:
        try:
            out[n] = load_checkpoint(ckpt_dir, n)
        except FileNotFoundError as e:
            raise ExportError(f"{e} (a bundle needs checkpoints {', '.join(names)})") from None
    return out


def export_bundle(ckpt_dir, out_dir, opset: int = DEFAULT_OPSET, verify: bool = True, log=print,
                  precisions=(), calib_clips=(), lora_scale: float | None = None, storage: str = "fp32") -> dict:
    """Export every graph from the checkpoints in ``ckpt_dir`` into the bundle ``out_dir``.

    Returns the manifest. With ``verify`` each graph is run by onnxruntime and torch on a
    random input of a shape other than the export example (B=1, F=2) and the max error
    printed; a relative error above PARITY_REL_TOL is an :class:`ExportError`.
    ``precisions`` (e.g. ``("fp16w", "int8")``): also write those variants of every graph
    (export/precision.py; int8 is calibrated on ``calib_clips``) before the bundle is moved
    into place. ``lora_scale``: when ``ckpt_dir`` holds ``forward_lora`` (train/lora.py), it
    is merged into the forward UNet at this scale first (None → 1.0; 0 → its co-trained
    base alone) and recorded as manifest ``training.forward.lora``. ``storage="fp16w"``: the
    graphs themselves are then stored with fp16 weights (export/precision.py store_fp16w),
    after every variant has been made from the fp32 graphs.
    """
    if storage not in ("fp32", "fp16w"):
        raise ExportError(f"storage must be fp32 or fp16w, got {storage!r}")
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    out_dir = Path(out_dir)
    ckpts = load_models(ckpt_dir)
    _check_models(ckpts, vae_identity(ckpt_dir))
    from diffren.train.lora import apply_forward_lora  # the real-domain LoRA, merged before export

    try:
        lora_info = apply_forward_lora(ckpts, ckpt_dir, lora_scale)
    except (ValueError, RuntimeError) as e:
        raise ExportError(f"forward_lora: {e}") from None
    vae_extra = ckpts["vae"][2]
    if "latent_scale" in vae_extra:
        latent_scale = float(vae_extra["latent_scale"])
    else:
        warnings.warn(f"{ckpt_dir}/vae.json: extra has no 'latent_scale'; using 1.0")
        latent_scale = 1.0
    if not (math.isfinite(latent_scale) and latent_scale > 0):
        raise ExportError(f"latent_scale must be finite and > 0, got {latent_scale}")
    n_levels = ckpts["forward"][1].n_levels

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        graphs, report = {}, {}
        for graph, (ckpt, role) in GRAPH_SOURCES.items():
            if ckpt not in ckpts:
                continue
            models = {role: ckpts[ckpt][0].eval()}
            path = export_graph(graph, models, tmp / f"{graph}.onnx", opset=opset)
            if verify:
                rec = parity(path, graph, models, shapes=((1, 2, None, None),))[0]
                report[graph] = rec
                log(f"{graph}: max |onnx − torch| = {rec['max_abs_err']:.3g} "
                    f"(output max |·| {rec['max_abs_ref']:.3g}, relative {rec['rel_err']:.2g})")
                if not rec["rel_err"] <= PARITY_REL_TOL:
                    raise ExportError(f"{graph}: ONNX output differs from torch by {rec['max_abs_err']:.3g} "
                                      f"(relative {rec['rel_err']:.3g} > {PARITY_REL_TOL})")
            graphs[graph] = graph_entry(path)
        training = {name: {"class": type(m).__name__, "config": _asdict(cfg), **extra}
                    for name, (m, cfg, extra) in ckpts.items()}
        if lora_info is not None:
            training["forward"]["lora"] = lora_info
        inv_extra = ckpts["inverse"][2]
        manifest = build_manifest(
            graphs, latent_scale=latent_scale, env_levels=n_levels, training=training,
            train_resolution=inv_extra.get("train_resolution", (128, 128)),
            train_frames=inv_extra.get("train_frames", 8),
        )
        if "inverse_det" in ckpts and ckpts["inverse_det"][1].pixel_channels:  # runtime/guided.py det_pixel_cond
            manifest["det_pixel_channels"] = int(ckpts["inverse_det"][1].pixel_channels)
        if "guided_decoder" in ckpts:  # the scalar the forward path normalises env maps to (runtime/hints.py)
            ref = ckpts["guided_decoder"][2].get("exposure_reference")
            if ref is None or not (math.isfinite(float(ref)) and float(ref) > 0):
                raise ExportError("guided_decoder: its checkpoint records no exposure_reference (> 0)")
            manifest["exposure_reference"] = float(ref)
        if "guided_gbuffer_decoder" in ckpts:  # the input exposure the inverse path normalises to
            if "gbuffer_decoder" not in ckpts:
                raise ExportError("guided_gbuffer_decoder refines gbuffer_decoder's output: the bundle needs both")
            ref = ckpts["guided_gbuffer_decoder"][2].get("rgb_exposure_reference")
            if ref is None or not (math.isfinite(float(ref)) and float(ref) > 0):
                raise ExportError("guided_gbuffer_decoder: its checkpoint records no rgb_exposure_reference (> 0)")
            manifest["rgb_exposure_reference"] = float(ref)
        if verify:
            manifest["export_parity"] = report
        write_manifest(tmp, manifest)
        if precisions:
            from .precision import make_variants

            manifest = make_variants(tmp, precisions, calib_clips, log=log)
        if storage == "fp16w":
            from .precision import store_fp16w

            manifest = store_fp16w(tmp, log=log)
        replace_dir(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def _asdict(cfg) -> dict:
    import dataclasses

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}


# --------------------------------------------------------------------------- tiny checkpoints


TINY_VAE = VAEConfig(base_channels=8, channel_mult=(1, 1, 2, 2), n_res_blocks=1)
TINY_TINY_VAE = TinyVAEConfig(channels=(8, 8, 16), blocks=(1, 1, 1))
TINY_GBUFFER_DECODER = GBufferDecoderConfig(channels=(8, 8, 8), blocks=(1, 1, 1))
TINY_ENV = EnvEncoderConfig(channels=(8, 16, 16))
TINY_GUIDED_DECODER = GuidedDecoderConfig(widths=(4, 4, 8, 8), latent_blocks=1)
TINY_UNET = dict(channels=(16, 16, 32), head_channels=8, emb_channels=32, fourier_channels=16)


def randomize_(model: torch.nn.Module, generator: torch.Generator) -> torch.nn.Module:
    """Redraw every parameter (zero-initialised ones included) so that each layer matters.

    Weights ~ N(0, 1/fan_in); norm gains 1 + N(0, 0.1²); biases N(0, 0.1²). For tests:
    outputs stay O(1) yet depend on every layer of the graph.
    """
    with torch.no_grad():
        for name, p in model.named_parameters():
            n = torch.randn(p.shape, generator=generator, dtype=p.dtype)
            if p.dim() > 1:
                p.copy_(n / math.sqrt(p[0].numel()))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.1 * n)
            else:
                p.copy_(0.1 * n)
    return model


def make_tiny_checkpoints(path_dir, seed: int = 0, with_det: bool = False, with_tiny_vae: bool = False,
                          with_gbuffer_decoder: bool = False, with_guided_decoder: bool | str = False,
                          with_guided_gbuffer_decoder: bool | str = False, with_material_head: bool | str = False,
                          with_pixel_inverse: bool = False) -> Path:
    """Tiny random models (a few channels) saved as vae, env_encoder, inverse, forward
    (and inverse_det, vae_tiny, gbuffer_decoder, guided_decoder) checkpoints in ``path_dir``:
    enough to build a small bundle fast. ``with_guided_decoder="init"`` keeps the guided
    decoder as initialised (zero residual: it returns the classic composite), True randomises it;
    ``with_material_head`` likewise (its untrained head returns the estimate, runtime/materials.py).

    The VAE's latent_scale is measured as for a trained one (1/std of posterior means of
    random images), so it is the honest value for these weights.
    """
    d = Path(path_dir)
    g = torch.Generator().manual_seed(int(seed))
    prov = {"seed": int(seed), "command": f"export.bundle.make_tiny_checkpoints(seed={seed})", "tiny": True,
            "steps": 0, "train_resolution": [128, 128], "train_frames": 8}
    vae = randomize_(VAE(TINY_VAE), g).eval()
    with torch.no_grad():
        mean, _ = vae.encode(torch.rand((4, 3, 32, 32), generator=g) * 2 - 1)
    latent_scale = float(1.0 / mean.std())
    save_checkpoint(d, "vae", vae, TINY_VAE, {**prov, "latent_scale": latent_scale})
    save_checkpoint(d, "env_encoder", randomize_(EnvEncoder(TINY_ENV), g), TINY_ENV, prov)
    inv_cfg = UNetConfig.inverse(**TINY_UNET)
    save_checkpoint(d, "inverse", randomize_(SpatioTemporalUNet(inv_cfg), g), inv_cfg, prov)
    fwd_cfg = UNetConfig.forward(env_channels=TINY_ENV.channels, **TINY_UNET)
    save_checkpoint(d, "forward", randomize_(SpatioTemporalUNet(fwd_cfg), g), fwd_cfg, prov)
    if with_det:
        save_checkpoint(d, "inverse_det", randomize_(SpatioTemporalUNet(inv_cfg), g), inv_cfg, prov)
    if with_tiny_vae:
        from diffren.train.tiny_vae import TinyVAE

        save_checkpoint(d, "vae_tiny", randomize_(TinyVAE(TINY_TINY_VAE), g), TINY_TINY_VAE,
                        {**prov, "latent_scale": latent_scale, "latent_id": vae_identity(d, "vae")})
    if with_gbuffer_decoder:
        from diffren.train.tiny_vae import GBufferDecoder

        save_checkpoint(d, "gbuffer_decoder", randomize_(GBufferDecoder(TINY_GBUFFER_DECODER), g), TINY_GBUFFER_DECODER,
                        {**prov, "latent_scale": latent_scale, "latent_id": vae_identity(d, "vae")})
    if with_guided_decoder:
        from diffren.train.guided_decoder import GuidedDecoder

        dec = GuidedDecoder(TINY_GUIDED_DECODER)
        if with_guided_decoder != "init":
            randomize_(dec, g)
        save_checkpoint(d, "guided_decoder", dec, TINY_GUIDED_DECODER, {**prov, "exposure_reference": 0.5})
    if with_guided_gbuffer_decoder:
        from diffren.train.guided_decoder import GuidedDecoder, gbuffer_config

        cfg = gbuffer_config(widths=(4, 4, 8, 8), latent_blocks=1)
        dec = GuidedDecoder(cfg)
        if with_guided_gbuffer_decoder != "init":
            randomize_(dec, g)
        save_checkpoint(d, "guided_gbuffer_decoder", dec, cfg, {**prov, "rgb_exposure_reference": 0.25})
    if with_material_head:
        from diffren.train.material_head import MaterialHead, small_config

        head = MaterialHead(small_config())
        if with_material_head != "init":
            randomize_(head, g)
        save_checkpoint(d, "material_head", head, small_config(), prov)
    if with_pixel_inverse:
        from diffren.train.pixel_inverse import PixelInverseConfig, PixelInverseNet

        cfg = PixelInverseConfig(widths=(4, 8, 8, 16, 16), enc_blocks=(1, 1, 1, 1, 1), dec_blocks=(1, 1, 1, 1, 1),
                                 head_channels=4)
        save_checkpoint(d, "pixel_inverse", randomize_(PixelInverseNet(cfg), g), cfg, prov)
    return d
