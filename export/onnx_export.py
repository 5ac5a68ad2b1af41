"""Export each deployed graph to ONNX per runtime/contract.py, and check it against torch.

Exporter: the TorchScript-based ``torch.onnx.export(..., dynamo=False)`` at opset 18 with
``dynamic_axes`` (DESIGN §7: matched onnxruntime to 1e-6 on conv + GroupNorm + SDPA here).
Reshapes in the models are built from tensor shapes, so B, F (or N), H, W stay dynamic;
the example inputs avoid size-1 dimensions (which the tracer would otherwise fold) and use
B ≠ F, h ≠ w, so that no two symbolic dims are confused.

Graph wrappers fix each graph's positional signature to the contract's input order.
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from diffren.runtime.contract import (ENV_CHANNELS, FORWARD_COND_CHANNELS, LATENT_CHANNELS, VAE_DOWNSAMPLE, base_graph, env_feat_names, graph_inputs, graph_outputs)
from diffren.runtime.io.formats import GBUFFERS

DEFAULT_OPSET = 18


# --------------------------------------------------------------------------- graph wrappers


class VAEEncoderGraph(nn.Module):
    """image [N, 3, H, W] → latent [N, 4, H/8, W/8]: the posterior mean, *unscaled*."""

    def __init__(self, vae):
        super().__init__()
        self.vae = vae

    def forward(self, image):
        return self.vae.encode(image)[0]


class VAEDecoderGraph(nn.Module):
    """latent [N, 4, h, w] (*unscaled*) → image [N, 3, 8h, 8w]."""

    def __init__(self, vae):
        super().__init__()
        self.vae = vae

    def forward(self, latent):
        return self.vae.decode(latent)


class EnvEncoderGraph(nn.Module):
    """env [B, F, 12, h, w] → (env_feat_0, …, env_feat_{L−1})."""

    def __init__(self, enc):
        super().__init__()
        self.enc = enc

    def forward(self, env):
        return tuple(self.enc(env))


class InverseUNetGraph(nn.Module):
    """(x, c_noise, cond, domain) → F_x: the raw network, no preconditioning."""

    def __init__(self, unet):
        super().__init__()
        self.unet = unet

    def forward(self, x, c_noise, cond, domain):
        return self.unet(x, c_noise, cond, domain=domain)


class ForwardUNetGraph(nn.Module):
    """(x, c_noise, cond, env_feat_0, …, env_feat_{L−1}) → F_x: the raw network."""

    def __init__(self, unet):
        super().__init__()
        self.unet = unet

    def forward(self, x, c_noise, cond, *env_feats):
        return self.unet(x, c_noise, cond, env_feats=list(env_feats))


class GBufferDecoderGraph(nn.Module):
    """latents [N, 25, h, w] (scaled latents + masks) → gbuffers [N, 9, 8h, 8w]."""

    def __init__(self, dec):
        super().__init__()
        self.dec = dec

    def forward(self, latents):
        return self.dec(latents)


# --------------------------------------------------------------------------- example inputs


def _level_size(n: int, level: int) -> int:
    """Spatial size at UNet / env level ``level``: repeated ceil-halving (stride-2 conv, pad 1)."""
    for _ in range(level):
        n = -(-n // 2)
    return n


def example_inputs(graph: str, models: dict, B: int = 2, F: int = 3, h: int | None = None, w: int | None = None,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, ...]:
    """Random inputs for ``graph`` in contract order. h, w are *latent* sizes (images: 8h × 8w).

    ``models`` maps "vae", "env_encoder", "unet" to the models whose configs fix channel counts.
    Defaults: h = 3·2^(L−1), w = 5·2^(L−1) latents, so no level has a size-1 dimension.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    graph = base_graph(graph)
    L = _n_levels(models)
    h = h if h is not None else 3 * 2 ** max(L - 1, 0)
    w = w if w is not None else 5 * 2 ** max(L - 1, 0)

    def randn(*shape):
        return torch.randn(shape, generator=g)

    if graph == "vae_encoder":
        return (torch.rand((B * F, 3, VAE_DOWNSAMPLE * h, VAE_DOWNSAMPLE * w), generator=g) * 2 - 1,)
    if graph == "vae_decoder":
        return (randn(B * F, LATENT_CHANNELS, h, w),)
    if graph == "guided_decoder":
        from diffren.runtime.shading.hints import GUIDE_CHANNELS

        return (randn(B * F, LATENT_CHANNELS, h, w),
                torch.rand((B * F, GUIDE_CHANNELS, VAE_DOWNSAMPLE * h, VAE_DOWNSAMPLE * w), generator=g))
    if graph == "guided_gbuffer_decoder":
        from diffren.runtime.models.gbuffer_decoders import GBUFFER_GUIDE_CHANNELS

        lat = randn(B * F, FORWARD_COND_CHANNELS, h, w)
        lat[:, LATENT_CHANNELS::LATENT_CHANNELS + 1] = 1.0
        return lat, torch.rand((B * F, GBUFFER_GUIDE_CHANNELS, VAE_DOWNSAMPLE * h, VAE_DOWNSAMPLE * w), generator=g) * 2 - 1
    if graph == "material_head":
        from diffren.runtime.models.materials import MATERIAL_HEAD_CHANNELS, MULTIPLE

        return (torch.rand((F + 1, MATERIAL_HEAD_CHANNELS, MULTIPLE * max(1, h // 2), MULTIPLE * max(1, w // 2)),
                           generator=g) * 2 - 1,)
    if graph == "pixel_inverse":
        from diffren.runtime.pixel_inverse import INPUT_CHANNELS, MULTIPLE

        return (torch.rand((B * F, INPUT_CHANNELS, MULTIPLE * max(1, h // 2), MULTIPLE * max(1, w // 2)),
                           generator=g) * 2 - 1, torch.tensor([F], dtype=torch.int64))
    if graph == "gbuffer_decoder":
        lat = randn(B * F, FORWARD_COND_CHANNELS, h, w)
        lat[:, LATENT_CHANNELS::LATENT_CHANNELS + 1] = (torch.rand(B * F, len(GBUFFERS), 1, 1, generator=g) < 0.7).float()
        return (lat,)
    if graph == "env_encoder":
        return (randn(B, F, ENV_CHANNELS, h, w),)
    sigma = torch.exp(torch.rand(B, generator=g) * (math.log(80.0) - math.log(0.002)) + math.log(0.002))
    c_noise = 0.25 * torch.log(sigma)
    x = randn(B, F, LATENT_CHANNELS, h, w)
    if graph == "inverse_unet":
        domain = torch.randint(0, len(GBUFFERS), (B,), generator=g, dtype=torch.int64)
        cfg = models["unet"].config  # a det. model with a pixel condition reads it after the RGB latent
        return x, c_noise, randn(B, F, cfg.cond_channels + cfg.pixel_channels, h, w), domain
    if graph == "forward_unet":
        env_ch = models["unet"].config.env_channels
        feats = tuple(randn(B, F, c, _level_size(h, lvl), _level_size(w, lvl)) for lvl, c in enumerate(env_ch))
        cond = randn(B, F, FORWARD_COND_CHANNELS, h, w)
        return (x, c_noise, cond) + feats
    raise ValueError(f"unknown graph '{graph}'")


def _n_levels(models: dict) -> int:
    if "unet" in models:
        return models["unet"].config.n_levels
    if "env_encoder" in models:
        return models["env_encoder"].config.n_levels
    return 1


# --------------------------------------------------------------------------- names and axes


def contract_names(graph: str, n_levels: int) -> tuple[list[str], list[str]]:
    """Input and output names of ``graph`` (an optional graph has its base graph's I/O)."""
    base = base_graph(graph)
    return graph_inputs(base, n_levels), graph_outputs(base, n_levels)


def dynamic_axes(graph: str, n_levels: int) -> dict[str, dict[int, str]]:
    """Symbolic dims: N, H, W for VAE images; B, F, h, w (and h_l, w_l per env level l ≥ 1) otherwise."""
    video = {0: "B", 1: "F", 3: "h", 4: "w"}
    graph = base_graph(graph)
    if graph == "vae_encoder":
        return {"image": {0: "N", 2: "H", 3: "W"}, "latent": {0: "N", 2: "h", 3: "w"}}
    if graph == "vae_decoder":
        return {"latent": {0: "N", 2: "h", 3: "w"}, "image": {0: "N", 2: "H", 3: "W"}}
    if graph == "gbuffer_decoder":
        return {"latents": {0: "N", 2: "h", 3: "w"}, "gbuffers": {0: "N", 2: "H", 3: "W"}}
    if graph == "guided_decoder":
        return {"latent": {0: "N", 2: "h", 3: "w"}, "guide": {0: "N", 2: "H", 3: "W"},
                "image": {0: "N", 2: "H", 3: "W"}}
    if graph == "guided_gbuffer_decoder":
        return {"latents": {0: "N", 2: "h", 3: "w"}, "guide": {0: "N", 2: "H", 3: "W"},
                "gbuffers": {0: "N", 2: "H", 3: "W"}}
    if graph == "material_head":
        return {"x": {0: "F", 2: "H", 3: "W"}, "materials": {0: "F", 2: "H", 3: "W"}}
    if graph == "pixel_inverse":
        return {"x": {0: "N", 2: "H", 3: "W"}, "raw": {0: "N", 2: "H", 3: "W"}}
    feats = {n: {0: "B", 1: "F", 3: "h" if k == 0 else f"h_{k}", 4: "w" if k == 0 else f"w_{k}"}
             for k, n in enumerate(env_feat_names(n_levels))}
    if graph == "env_encoder":
        return {"env": video, **feats}
    axes = {"x": video, "c_noise": {0: "B"}, "cond": video, "F_x": video}
    if graph == "inverse_unet":
        axes["domain"] = {0: "B"}
    elif graph == "forward_unet":
        axes.update(feats)
    else:
        raise ValueError(f"unknown graph '{graph}'")
    return axes


def graph_module(graph: str, models: dict) -> nn.Module:
    graph = base_graph(graph)
    if graph == "vae_encoder":
        return VAEEncoderGraph(models["vae"])
    if graph == "vae_decoder":
        return VAEDecoderGraph(models["vae"])
    if graph == "gbuffer_decoder":
        return GBufferDecoderGraph(models["gbuffer_decoder"])
    if graph == "guided_decoder":
        return models["guided_decoder"]  # forward(latent, guide) → image: the graph as it is
    if graph == "guided_gbuffer_decoder":
        return models["guided_gbuffer_decoder"]  # forward(latents, guide) → gbuffers
    if graph == "material_head":
        from diffren.train.material_head import MaterialHeadGraph

        return MaterialHeadGraph(models["material_head"])  # one clip: x [F, C, H, W] → materials
    if graph == "pixel_inverse":
        return models["pixel_inverse"]  # forward(x, frames) → raw
    if graph == "env_encoder":
        return EnvEncoderGraph(models["env_encoder"])
    if graph == "inverse_unet":
        return InverseUNetGraph(models["unet"])
    if graph == "forward_unet":
        return ForwardUNetGraph(models["unet"])
    raise ValueError(f"unknown graph '{graph}'")


# --------------------------------------------------------------------------- export + check


def export_graph(graph: str, models: dict, path, opset: int = DEFAULT_OPSET) -> Path:
    """Trace ``graph`` (built from ``models``) and write it to ``path`` with dynamic axes."""
    path = Path(path)
    module = graph_module(graph, models).eval()
    n_levels = _n_levels(models)
    inputs, outputs = contract_names(graph, n_levels)
    example = example_inputs(graph, models)
    with warnings.catch_warnings(), torch.no_grad():
        # the TorchScript exporter is deliberate (DESIGN §7); its deprecation notice is noise here
        warnings.filterwarnings("ignore", category=DeprecationWarning, message=".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.onnx")
        # F.group_norm's batch-size check (a Python bool on traced sizes) adds no graph ops
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning, module=r"torch\.nn\.functional")
        torch.onnx.export(
            module, example, str(path), input_names=inputs, output_names=outputs,
            dynamic_axes=dynamic_axes(graph, n_levels), opset_version=opset, dynamo=False, do_constant_folding=True,
        )
    return path


def run_torch(graph: str, models: dict, inputs) -> list[np.ndarray]:
    with torch.no_grad():
        out = graph_module(graph, models).eval()(*inputs)
    out = out if isinstance(out, (tuple, list)) else (out,)
    return [o.numpy() for o in out]


def run_onnx(path, graph: str, n_levels: int, inputs, session=None) -> list[np.ndarray]:
    import onnxruntime as ort

    if session is None:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    names, outs = contract_names(graph, n_levels)
    return session.run(outs, {n: t.numpy() for n, t in zip(names, inputs)})


def parity(path, graph: str, models: dict, shapes=((1, 2, None, None),), seed: int = 1) -> list[dict]:
    """Max |ORT − torch| per output for each (B, F, h, w) in ``shapes`` (None: the default size).

    Returns one record per shape: {"shape", "max_abs_err", "max_abs_ref", "rel_err"}.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    n_levels = _n_levels(models)
    g = torch.Generator().manual_seed(seed)
    records = []
    for B, F, h, w in shapes:
        inp = example_inputs(graph, models, B, F, h, w, generator=g)
        ref = run_torch(graph, models, inp)
        got = run_onnx(path, graph, n_levels, inp, session=sess)
        err = max(float(np.max(np.abs(a - b))) for a, b in zip(got, ref))
        for a, b in zip(got, ref):
            if a.shape != b.shape:
                raise AssertionError(f"{graph}: ONNX output shape {a.shape} ≠ torch {b.shape}")
        scale = max(float(np.max(np.abs(b))) for b in ref)
        records.append({"shape": [B, F, h, w], "max_abs_err": err, "max_abs_ref": scale,
                        "rel_err": err / max(scale, 1e-12)})
    return records
