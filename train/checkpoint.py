"""Checkpoints as plain weights + a JSON config (never pickled code).

``DIR/NAME.safetensors`` holds the state dict; ``DIR/NAME.json`` holds
{"format", "class", "config" (the frozen config dataclass as a dict), "extra" (provenance:
steps, seed, command, latent_scale, …), "n_parameters"}. Loading resolves the class from
the fixed registry below, not from an import path in the file.
"""
from __future__ import annotations

import dataclasses
import json
import os
import typing
from pathlib import Path

from safetensors.torch import load_file, save_file
from torch import nn

from .env_encoder import EnvEncoder, EnvEncoderConfig
from .guided_decoder import GuidedDecoder, GuidedDecoderConfig
from .material_head import MaterialHead, MaterialHeadConfig
from .pixel_inverse import PixelInverseConfig, PixelInverseNet
from .tiny_vae import GBufferDecoder, GBufferDecoderConfig, TinyVAE, TinyVAEConfig
from .unet import SpatioTemporalUNet, UNetConfig
from .vae import VAE, VAEConfig

CHECKPOINT_FORMAT = "diffren-checkpoint/1"

#: class name → (model class, config class): the only classes a checkpoint may name.
MODEL_CLASSES: dict[str, tuple[type[nn.Module], type]] = {
    "VAE": (VAE, VAEConfig),
    "TinyVAE": (TinyVAE, TinyVAEConfig),
    "SpatioTemporalUNet": (SpatioTemporalUNet, UNetConfig),
    "EnvEncoder": (EnvEncoder, EnvEncoderConfig),
    "GBufferDecoder": (GBufferDecoder, GBufferDecoderConfig),
    "GuidedDecoder": (GuidedDecoder, GuidedDecoderConfig),
    "MaterialHead": (MaterialHead, MaterialHeadConfig),
    "PixelInverseNet": (PixelInverseNet, PixelInverseConfig),
}


def _config_to_dict(config) -> dict:
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


def _config_from_dict(cls, d: dict):
    """Rebuild a frozen config; JSON lists become tuples where the field is a tuple."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config fields {sorted(unknown)}")
    kw = {}
    for k, v in d.items():
        if isinstance(v, list) and "tuple" in str(hints[k]):
            v = tuple(v)
        kw[k] = v
    return cls(**kw)


def checkpoint_paths(path_dir, name: str) -> tuple[Path, Path]:
    d = Path(path_dir)
    return d / f"{name}.safetensors", d / f"{name}.json"


def save_checkpoint(path_dir, name: str, model: nn.Module, config, extra: dict | None = None) -> Path:
    """Write ``name.safetensors`` + ``name.json`` into ``path_dir`` (atomically); returns the JSON path."""
    cls_name = type(model).__name__
    if cls_name not in MODEL_CLASSES or not isinstance(model, MODEL_CLASSES[cls_name][0]):
        raise TypeError(f"cannot checkpoint a {cls_name}; expected one of {sorted(MODEL_CLASSES)} "
                        "(save an EDMDenoiser's .net)")
    if not isinstance(config, MODEL_CLASSES[cls_name][1]):
        raise TypeError(f"{cls_name} needs a {MODEL_CLASSES[cls_name][1].__name__}, got {type(config).__name__}")
    d = Path(path_dir)
    d.mkdir(parents=True, exist_ok=True)
    st_path, js_path = checkpoint_paths(d, name)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "class": cls_name,
        "config": _config_to_dict(config),
        "extra": dict(extra or {}),
        "n_parameters": sum(p.numel() for p in model.parameters()),
    }
    text = json.dumps(meta, indent=1)  # fails early if extra is not JSON-serialisable
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    return write_pair(st_path, js_path, tensors, text, {"class": cls_name, "format": CHECKPOINT_FORMAT})


def write_pair(st_path: Path, js_path: Path, tensors: dict, text: str, metadata: dict) -> Path:
    """Write ``NAME.safetensors`` + ``NAME.json`` through temporary names, then rename both."""
    pid = os.getpid()
    tmp_st, tmp_js = st_path.with_name(f".{st_path.name}.tmp-{pid}"), js_path.with_name(f".{js_path.name}.tmp-{pid}")
    try:
        save_file(tensors, str(tmp_st), metadata=metadata)
        tmp_js.write_text(text)
        os.replace(tmp_st, st_path)
        os.replace(tmp_js, js_path)
    finally:
        for t in (tmp_st, tmp_js):
            if t.exists():
                t.unlink()
    return js_path


def read_checkpoint_meta(path_dir, name: str) -> dict:
    """The JSON side of a checkpoint (class, config dict, extra, n_parameters)."""
    _, js_path = checkpoint_paths(path_dir, name)
    if not js_path.is_file():
        raise FileNotFoundError(f"{js_path}: checkpoint config not found")
    meta = json.loads(js_path.read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{js_path}: format '{meta.get('format')}' is not '{CHECKPOINT_FORMAT}'")
    if meta.get("class") not in MODEL_CLASSES:
        raise ValueError(f"{js_path}: unknown model class '{meta.get('class')}'")
    return meta


def load_checkpoint(path_dir, name: str, map_location: str = "cpu"):
    """Rebuild the model from ``name.json`` and load ``name.safetensors``: (model, config, extra).

    The model is returned in eval mode. Missing or unexpected weights are an error.
    """
    meta = read_checkpoint_meta(path_dir, name)
    model_cls, cfg_cls = MODEL_CLASSES[meta["class"]]
    config = _config_from_dict(cfg_cls, meta["config"])
    model = model_cls(config)
    st_path, _ = checkpoint_paths(path_dir, name)
    if not st_path.is_file():
        raise FileNotFoundError(f"{st_path}: checkpoint weights not found")
    state = load_file(str(st_path), device=map_location)
    model.load_state_dict(state, strict=True)
    return model.eval(), config, meta["extra"]
