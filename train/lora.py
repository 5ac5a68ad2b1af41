"""LoRA adapters for the forward UNet (the paper's real-domain LoRA, §4.4; DESIGN §4 "Real domain").

Low-rank adaptation (Hu et al. 2021, arXiv 2106.09685): a frozen-shape layer y = W x + b
gets a parallel low-rank update, y = W x + b + s·(α/r)·B A x, with A [r, fan_in] random
(Kaiming-uniform, as the reference implementation and peft) and B [fan_out, r] = 0, so
the adapted model starts *equal* to the base. For a conv layer A is a conv with the
base's kernel / stride / padding and r output channels and B a 1×1 conv (peft's Conv2d
LoRA), so B·A reshaped is a kernel of the base's shape and merging is exact.

The paper adds the LoRA to the forward renderer and makes it "only active when
training on real data". Here the adapters live *beside* the network, not inside it:

* :class:`LoRAAdapters` holds only the A/B parameters, keyed by the target layer's
  module path (``down_blocks.1.res.conv1``). The UNet's own state dict is untouched, so
  the base is saved / loaded / exported with train/checkpoint.py as before.
* :func:`attach` registers a forward hook on every target layer and returns a
  :class:`LoRAHooks` with the per-forward switch ``active`` (and a ``scale``): when off,
  the hook returns None and the layer's output is the base's, bit for bit; when on,
  it adds s·(α/r)·B(A(x)). ``with hooks.enabled(is_real): loss = …`` switches it per
  batch; autograd keeps whichever branch a forward took.
* :func:`merge_lora` folds the adapters into a plain network, W ← W + s·(α/r)·B·A
  (reshaped for convs), which is what export does with a chosen scale s.

Targets (``LoRAConfig.targets``): ``attn`` = every Attention's to_q, to_kv, proj
(spatial self-, env cross- and temporal attention); ``res`` = every ResBlock's conv1,
conv2; ``emb`` = the ResBlocks' time-embedding projections; ``skip`` = 1×1 skip convs;
``io`` = conv_in, conv_out and the down/up-sampling convs.
"""
from __future__ import annotations

import json
import math
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Attention, Downsample, ResBlock, Upsample

LORA_FORMAT = "diffren-lora/1"
LORA_NAME = "forward_lora"
TARGET_KINDS = ("attn", "res", "emb", "skip", "io")


@dataclass(frozen=True)
class LoRAConfig:
    rank: int = 4
    alpha: float = 4.0  # update scaling α/r (α = r: scaling 1)
    targets: tuple[str, ...] = ("attn", "res")

    def __post_init__(self):
        if int(self.rank) < 1:
            raise ValueError(f"LoRA rank must be ≥ 1, got {self.rank}")
        if not math.isfinite(float(self.alpha)) or float(self.alpha) <= 0:
            raise ValueError(f"LoRA alpha must be finite and > 0, got {self.alpha}")
        bad = [t for t in self.targets if t not in TARGET_KINDS]
        if bad or not self.targets:
            raise ValueError(f"LoRA targets {list(self.targets)}: choose from {', '.join(TARGET_KINDS)}")

    @property
    def scaling(self) -> float:
        return float(self.alpha) / int(self.rank)

    def to_dict(self) -> dict:
        return {"rank": int(self.rank), "alpha": float(self.alpha), "targets": list(self.targets)}

    @classmethod
    def from_dict(cls, d: dict) -> "LoRAConfig":
        return cls(rank=int(d["rank"]), alpha=float(d["alpha"]), targets=tuple(d["targets"]))


# --------------------------------------------------------------------------- target layers


def target_layers(net: nn.Module, targets=("attn", "res")) -> dict[str, nn.Module]:
    """Module path → layer (nn.Linear / nn.Conv2d) of every LoRA target of ``net``, in a fixed order."""
    out: dict[str, nn.Module] = {}
    mods = dict(net.named_modules())
    for name, m in net.named_modules():
        pre = f"{name}." if name else ""
        if isinstance(m, Attention) and "attn" in targets:
            for sub in ("to_q", "to_kv", "proj"):
                out[pre + sub] = getattr(m, sub)
        elif isinstance(m, ResBlock):
            if "res" in targets:
                out[pre + "conv1"], out[pre + "conv2"] = m.conv1, m.conv2
            if "emb" in targets and m.emb is not None:
                out[pre + "emb"] = m.emb
            if "skip" in targets and isinstance(m.skip, nn.Conv2d):
                out[pre + "skip"] = m.skip
        elif isinstance(m, (Downsample, Upsample)) and "io" in targets:
            out[pre + "conv"] = m.conv
    if "io" in targets:
        for n in ("conv_in", "conv_out"):
            if n in mods:
                out[n] = mods[n]
    for name, layer in out.items():
        if not isinstance(layer, (nn.Linear, nn.Conv2d)):
            raise TypeError(f"LoRA target {name} is a {type(layer).__name__}, not Linear/Conv2d")
        if isinstance(layer, nn.Conv2d) and layer.groups != 1:
            raise TypeError(f"LoRA target {name}: grouped convs are not supported")
    return out


class LoRALayer(nn.Module):
    """A, B of one target layer. ``delta(x)`` = B(A(x)) (without the α/r scaling)."""

    def __init__(self, base: nn.Module, rank: int):
        super().__init__()
        if isinstance(base, nn.Linear):
            self.kind = "linear"
            fan_in, fan_out = base.in_features, base.out_features
            self.conv_args = None
        else:
            self.kind = "conv"
            kh, kw = base.kernel_size
            fan_in, fan_out = base.in_channels * kh * kw, base.out_channels
            self.in_channels, self.kernel = base.in_channels, (kh, kw)
            self.conv_args = dict(stride=base.stride, padding=base.padding, dilation=base.dilation)
        self.A = nn.Parameter(torch.empty(rank, fan_in))
        self.B = nn.Parameter(torch.zeros(fan_out, rank))
        nn.init.kaiming_uniform_(self.A, a=math.sqrt(5))  # as loralib / peft

    def delta(self, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "linear":
            return F.linear(F.linear(x, self.A), self.B)
        r = self.A.shape[0]
        a = self.A.reshape(r, self.in_channels, *self.kernel)
        h = F.conv2d(x, a, None, **self.conv_args)  # [N, r, h', w']
        return F.conv2d(h, self.B[:, :, None, None])

    def weight_delta(self, like: torch.Tensor) -> torch.Tensor:
        """B·A shaped like the base weight ``like`` (Linear [out, in], Conv [out, in, kh, kw])."""
        return (self.B @ self.A).reshape(like.shape)


def _key(path: str) -> str:
    return path.replace(".", "-")  # ModuleDict keys may not contain dots


class LoRAAdapters(nn.Module):
    """The LoRA parameters for every target layer of one network (no reference to the network)."""

    def __init__(self, net: nn.Module, cfg: LoRAConfig):
        super().__init__()
        self.config = cfg
        self.paths = list(target_layers(net, cfg.targets))
        layers = target_layers(net, cfg.targets)
        self.layers = nn.ModuleDict({_key(p): LoRALayer(layers[p], cfg.rank) for p in self.paths})

    def layer(self, path: str) -> LoRALayer:
        return self.layers[_key(path)]

    def lora_state(self) -> dict[str, torch.Tensor]:
        """``{"<path>.lora_A": A, "<path>.lora_B": B}`` (CPU, contiguous): what checkpoints store."""
        out = {}
        for p in self.paths:
            lay = self.layer(p)
            out[f"{p}.lora_A"] = lay.A.detach().to("cpu").contiguous()
            out[f"{p}.lora_B"] = lay.B.detach().to("cpu").contiguous()
        return out

    @torch.no_grad()
    def load_lora_state(self, tensors: dict[str, torch.Tensor]) -> "LoRAAdapters":
        want = {f"{p}.lora_{x}" for p in self.paths for x in "AB"}
        if set(tensors) != want:
            missing, extra = sorted(want - set(tensors)), sorted(set(tensors) - want)
            raise ValueError(f"LoRA tensors do not fit this network: missing {missing[:3]}, unexpected {extra[:3]}")
        for p in self.paths:
            lay = self.layer(p)
            for x in "AB":
                t = tensors[f"{p}.lora_{x}"]
                dst = getattr(lay, x)
                if t.shape != dst.shape:
                    raise ValueError(f"LoRA {p}.lora_{x}: shape {tuple(t.shape)}, expected {tuple(dst.shape)}")
                dst.copy_(t)
        return self


class LoRAHooks:
    """Forward hooks adding the adapters to a network; ``active`` is the per-forward switch."""

    def __init__(self, net: nn.Module, adapters: LoRAAdapters, active: bool = False, scale: float = 1.0):
        self.adapters = adapters
        self.active = bool(active)
        self.scale = float(scale)
        layers = target_layers(net, adapters.config.targets)
        if list(layers) != adapters.paths:
            raise ValueError("LoRA adapters were built for a network with other target layers")
        self._handles = [layers[p].register_forward_hook(self._hook(adapters.layer(p))) for p in adapters.paths]

    def _hook(self, lay: LoRALayer):
        def hook(module, args, out):
            if not self.active:
                return None  # output untouched: exactly the base layer
            return out + (self.scale * self.adapters.config.scaling) * lay.delta(args[0])

        return hook

    @contextmanager
    def enabled(self, on: bool = True):
        """``with hooks.enabled(is_real_batch): …``: the LoRA takes part in these forwards only if ``on``."""
        prev, self.active = self.active, bool(on)
        try:
            yield self
        finally:
            self.active = prev

    def detach(self) -> None:
        for h in self._handles:
            h.remove()
        self._handles = []


def attach(net: nn.Module, adapters: LoRAAdapters, active: bool = False, scale: float = 1.0) -> LoRAHooks:
    """Hook ``adapters`` into ``net`` (off by default); returns the switch."""
    return LoRAHooks(net, adapters, active, scale)


# --------------------------------------------------------------------------- merge


@torch.no_grad()
def merge_lora(forward_net: nn.Module, lora_state, scale: float = 1.0) -> nn.Module:
    """Fold a LoRA into ``forward_net`` in place: W ← W + scale·(α/r)·B·A per target layer.

    ``lora_state``: a :class:`LoRAAdapters`, or a dict ``{"config": LoRAConfig | dict,
    "tensors": {"<path>.lora_A"/"lora_B": tensor}}`` (what :func:`load_forward_lora`
    returns). For a conv target B·A [out, in·kh·kw] is reshaped to [out, in, kh, kw];
    biases are unchanged. Returns ``forward_net``.
    """
    if isinstance(lora_state, LoRAAdapters):
        cfg, tensors = lora_state.config, lora_state.lora_state()
    else:
        cfg = lora_state["config"]
        cfg = cfg if isinstance(cfg, LoRAConfig) else LoRAConfig.from_dict(cfg)
        tensors = lora_state["tensors"]
    scale = float(scale)
    if not math.isfinite(scale):
        raise ValueError(f"LoRA scale must be finite, got {scale}")
    layers = target_layers(forward_net, cfg.targets)
    want = {f"{p}.lora_{x}" for p in layers for x in "AB"}
    if set(tensors) != want:
        raise ValueError(f"LoRA tensors do not fit this network ({len(tensors)} tensors, "
                         f"{len(want)} expected for targets {list(cfg.targets)})")
    k = scale * cfg.scaling
    for p, layer in layers.items():
        A = tensors[f"{p}.lora_A"].to(torch.float64)
        B = tensors[f"{p}.lora_B"].to(torch.float64)
        if B.shape[0] != layer.weight.shape[0] or A.shape[1] != layer.weight[0].numel():
            raise ValueError(f"LoRA {p}: A {tuple(A.shape)}, B {tuple(B.shape)} do not fit weight "
                             f"{tuple(layer.weight.shape)}")
        dW = (B @ A).reshape(layer.weight.shape)
        layer.weight.copy_((layer.weight.to(torch.float64) + k * dW).to(layer.weight.dtype))
    return forward_net


# --------------------------------------------------------------------------- checkpoint


def lora_paths(ckpt_dir, name: str = LORA_NAME) -> tuple[Path, Path]:
    d = Path(ckpt_dir)
    return d / f"{name}.safetensors", d / f"{name}.json"


def save_forward_lora(ckpt_dir, adapters: LoRAAdapters, extra: dict, base_net: nn.Module | None = None,
                      env_encoder: nn.Module | None = None, name: str = LORA_NAME) -> Path:
    """Write ``name.safetensors`` + ``name.json`` atomically.

    The tensors file holds ``lora.<path>.lora_A/B`` and, when the base was trained with
    the LoRA (train/train_lora.py's default), the co-trained forward UNet (``base.*``)
    and env encoder (``env.*``), so the synthetic-only ``forward`` checkpoint stays as it was.
    """
    from .checkpoint import _config_to_dict, write_pair

    st_path, js_path = lora_paths(ckpt_dir, name)
    st_path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {f"lora.{k}": v for k, v in adapters.lora_state().items()}
    meta = {"format": LORA_FORMAT, "class": "LoRA", "config": adapters.config.to_dict(),
            "targets": adapters.paths, "n_parameters": sum(p.numel() for p in adapters.parameters()),
            "base_trained": base_net is not None, "extra": dict(extra)}
    if base_net is not None:
        tensors.update({f"base.{k}": v.detach().to("cpu").contiguous() for k, v in base_net.state_dict().items()})
        meta["base_config"] = _config_to_dict(base_net.config)
    if env_encoder is not None:
        tensors.update({f"env.{k}": v.detach().to("cpu").contiguous() for k, v in env_encoder.state_dict().items()})
        meta["env_config"] = _config_to_dict(env_encoder.config)
    text = json.dumps(meta, indent=1)
    return write_pair(st_path, js_path, tensors, text, {"format": LORA_FORMAT})


def has_forward_lora(ckpt_dir, name: str = LORA_NAME) -> bool:
    return lora_paths(ckpt_dir, name)[1].is_file()


def load_forward_lora(ckpt_dir, name: str = LORA_NAME) -> dict:
    """{"config": LoRAConfig, "tensors": {path.lora_A/B}, "base": state dict | None,
    "env": state dict | None, "base_config"/"env_config": dict | None, "extra": dict, "meta": dict}."""
    from safetensors.torch import load_file

    st_path, js_path = lora_paths(ckpt_dir, name)
    if not js_path.is_file():
        raise FileNotFoundError(f"{js_path}: LoRA checkpoint config not found")
    meta = json.loads(js_path.read_text())
    if meta.get("format") != LORA_FORMAT:
        raise ValueError(f"{js_path}: format '{meta.get('format')}' is not '{LORA_FORMAT}'")
    if not st_path.is_file():
        raise FileNotFoundError(f"{st_path}: LoRA checkpoint weights not found")
    raw = load_file(str(st_path))
    part = lambda pre: {k[len(pre):]: v for k, v in raw.items() if k.startswith(pre)}  # noqa: E731
    return {"config": LoRAConfig.from_dict(meta["config"]), "tensors": part("lora."),
            "base": part("base.") or None, "env": part("env.") or None,
            "base_config": meta.get("base_config"), "env_config": meta.get("env_config"),
            "extra": meta.get("extra", {}), "meta": meta}


def apply_forward_lora(ckpts: dict, ckpt_dir, scale: float | None) -> dict | None:
    """Export hook: merge ``ckpt_dir``'s forward_lora into ``ckpts["forward"]`` (in place).

    ``ckpts`` is export.bundle.load_models' {name: (model, config, extra)}. With a LoRA
    checkpoint present, its co-trained base / env encoder (if it has them) replace the
    loaded ``forward`` / ``env_encoder`` weights, then the LoRA is merged at ``scale``
    (None → 1.0; 0 → the co-trained base alone). Without one: None, and a ``scale`` other
    than None/0 is an error. Returns the provenance recorded in the manifest.
    """
    from .checkpoint import _config_to_dict

    def same(saved: dict | None, cfg) -> bool:  # JSON holds lists where configs hold tuples
        return saved == json.loads(json.dumps(_config_to_dict(cfg)))

    if not has_forward_lora(ckpt_dir):
        if scale not in (None, 0, 0.0):
            raise ValueError(f"{lora_paths(ckpt_dir)[1]}: --lora-scale {scale} given but the checkpoint dir holds "
                             f"no forward_lora (train it with `diffren train forward-lora`)")
        return None
    s = 1.0 if scale is None else float(scale)
    if not math.isfinite(s):
        raise ValueError(f"LoRA scale must be finite, got {scale}")
    lo = load_forward_lora(ckpt_dir)
    fwd, fcfg, _ = ckpts["forward"]
    env, ecfg, _ = ckpts["env_encoder"]
    if lo["base"] is not None:
        if not same(lo["base_config"], fcfg):
            raise ValueError(f"{lora_paths(ckpt_dir)[1]}: its base UNet config differs from forward.json's")
        fwd.load_state_dict(lo["base"], strict=True)
    if lo["env"] is not None:
        if not same(lo["env_config"], ecfg):
            raise ValueError(f"{lora_paths(ckpt_dir)[1]}: its env encoder config differs from env_encoder.json's")
        env.load_state_dict(lo["env"], strict=True)
    merge_lora(fwd, lo, s)
    fwd.eval()
    extra = {k: v for k, v in lo["extra"].items() if k != "args"}
    return {"class": "LoRA", "merged_into": "forward_unet", "lora_scale": s, "config": lo["config"].to_dict(),
            "base_trained": lo["base"] is not None, "env_trained": lo["env"] is not None,
            "n_target_layers": len(lo["meta"].get("targets", [])), **extra}


__all__ = ["LoRAConfig", "LoRAAdapters", "LoRAHooks", "attach", "merge_lora", "target_layers", "save_forward_lora",
           "load_forward_lora", "has_forward_lora", "apply_forward_lora", "LORA_NAME", "LORA_FORMAT"]
