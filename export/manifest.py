"""The bundle manifest (DESIGN §3.4, contract): manifest.json beside the ONNX graphs.

Everything the runtime needs to drive the graphs: format versions, latent scale, σ range
and σ_data, buffer and env encodings, training resolution, and per graph its file,
sha256, precision and the input/output names, shapes (ints or symbolic strings) and dtypes
read back from the written ONNX file.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import diffren.runtime as runtime
from diffren.runtime.contract import BUNDLE_FORMAT, FORWARD_COND_CHANNELS, LATENT_CHANNELS
from diffren.runtime.diffusion.edm import RHO, SIGMA_DATA, SIGMA_DET, SIGMA_MAX, SIGMA_MIN
from diffren.runtime.encodings import ENV_ENCODINGS
from diffren.runtime.io.formats import CLIP_FORMAT, GBUFFERS

MANIFEST_NAME = "manifest.json"

#: Short descriptions of every encoding the graphs assume (runtime/encodings.py is the code).
ENCODINGS: dict[str, str] = {
    "rgb": "HDR radiance -> 2*sRGB(x/(1+x)) - 1 (runtime.encodings.rgb_encode)",
    "albedo": "2*sRGB(clip(albedo,0,1)) - 1",
    "normal": "camera-space unit normal xyz (OpenGL, +Z to viewer), clipped to [-1,1]",
    "depth": "per-clip (z-near)/(far-near) over covered pixels -> [-1,1], background +1, repeated to 3 channels",
    "roughness": "2*roughness - 1, repeated to 3 channels",
    "metallic": "2*metallic - 1, repeated to 3 channels",
    "env_ldr": "2*sRGB(clip(reinhard(E),0,1)) - 1, reinhard(x)=x(1+x/256)/(1+x)",
    "env_log": "2*clip(sRGB(log1p(E)/log1p(10000)),0,1) - 1",
    "env_dir": "texel direction in the frame's OpenGL camera frame, [-1,1]",
    "env_input": "env_encoder input = scaled VAE latents of ldr || log || dir, [B,F,12,h,w]",
    "latent": "vae_encoder returns the posterior mean, unscaled; UNet graphs use latent*latent_scale",
    "forward_cond": f"per G-buffer in gbuffers order: its {LATENT_CHANNELS} scaled latent channels then a "
                    f"mask (1 present, 0 absent with zero latent); {FORWARD_COND_CHANNELS} channels",
    "inverse_domain": "int64 index into gbuffers",
    "unet_io": "x = c_in*x_sigma, c_noise = ln(sigma)/4 per clip; output F_x, D = c_skip*x_sigma + c_out*F_x (float64, caller)",
    "env_levels": "env_feat_k has spatial size h_k = ceil(h/2^k), w_k = ceil(w/2^k)",
}


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _value_infos(values) -> list[dict]:
    import onnx

    out = []
    for v in values:
        t = v.type.tensor_type
        shape = [d.dim_param if d.dim_param else int(d.dim_value) for d in t.shape.dim]
        out.append({"name": v.name, "shape": shape,
                    "dtype": onnx.helper.tensor_dtype_to_np_dtype(t.elem_type).name})
    return out


def graph_entry(path, precision: str = "fp32") -> dict:
    """Manifest record of one ONNX file: file name, sha256, precision, inputs and outputs."""
    import onnx

    path = Path(path)
    model = onnx.load(str(path), load_external_data=False)
    return {
        "file": path.name,
        "sha256": sha256_file(path),
        "precision": precision,
        "inputs": _value_infos(model.graph.input),
        "outputs": _value_infos(model.graph.output),
    }


def build_manifest(graphs: dict[str, dict], *, latent_scale: float, env_levels: int, training: dict,
                   train_resolution=(128, 128), train_frames: int = 8) -> dict:
    return {
        "format": BUNDLE_FORMAT,
        "clip_format": CLIP_FORMAT,
        "diffren_version": runtime.__version__,
        "latent_scale": float(latent_scale),
        "sigma_data": SIGMA_DATA,
        "sigma_min": SIGMA_MIN,
        "sigma_max": SIGMA_MAX,
        "rho": RHO,
        "sigma_det": SIGMA_DET,
        "train_resolution": [int(v) for v in train_resolution],
        "train_frames": int(train_frames),
        "gbuffers": list(GBUFFERS),
        "env_encodings": list(ENV_ENCODINGS),
        "env_levels": int(env_levels),
        "encodings": dict(ENCODINGS),
        "graphs": graphs,
        "training": training,
    }


def write_manifest(out_dir, manifest: dict) -> Path:
    path = Path(out_dir) / MANIFEST_NAME
    path.write_text(json.dumps(manifest, indent=1))
    return path
