"""The graph contract between export/ (torch → ONNX) and the runtime (ONNX → numpy).

One definition of every deployed graph's input and output names and layouts. Shapes use
``B`` clips, ``F`` frames, ``N`` = B·F images, ``H×W`` pixels, ``h×w`` = H/8 × W/8 latents.

vae_encoder   image  [N, 3, H, W] float32 in [−1, 1]          → latent [N, 4, h, w] (posterior mean, *unscaled*)
vae_decoder   latent [N, 4, h, w] (*unscaled*)                  → image  [N, 3, H, W]
env_encoder   env    [B, F, 12, h, w] (scaled latents of ldr‖log‖dir)
                                                               → env_feat_0 [B, F, C0, h, w], env_feat_1 [B, F, C1, h/2, w/2], …
inverse_unet  x [B, F, 4, h, w] (= c_in·x_σ), c_noise [B], cond [B, F, 4, h, w] (scaled RGB latent),
              domain [B] int64 (index into GBUFFERS)            → F_x [B, F, 4, h, w]
              (inverse_unet_det, manifest det_pixel_channels > 0: cond [B, F, 4 + DET_PIXEL_CHANNELS, h, w],
              the RGB latent then the exposure-normalised frames space-to-depth, runtime/guided.py det_pixel_cond)
forward_unet  x [B, F, 4, h, w] (= c_in·x_σ), c_noise [B], cond [B, F, 5·(4+1), h, w]
              (per G-buffer in GBUFFERS order: its 4 scaled latent channels then its mask),
              env_feat_0 … env_feat_{L−1}                        → F_x [B, F, 4, h, w]

Optional: gbuffer_decoder (train/tiny_vae.py GBufferDecoder: the five G-buffers decoded in one
pass) latents [N, 5·(4+1), h, w] (scaled latents + masks, the forward cond layout; a buffer
with mask 0 is zeros and not decoded) → gbuffers [N, 9, H, W] (per buffer in GBUFFERS order
its BUFFER_CHANNELS images in [−1, 1]: albedo 3, normal 3, depth 1, roughness 1, metallic 1,
each as runtime/encodings.py gbuffer_encode would give them, the scalars not repeated).

Optional: guided_decoder (train/guided_decoder.py: the forward renderer's full-resolution
decoder) latent [N, 4, h, w] (the denoised *scaled* latent), guide [N, GUIDE_CHANNELS, H, W]
(radiance hints and G-buffers, runtime/hints.py GUIDE_LAYOUT, of the exposure-normalised env
map) → image [N, 3, H, W] in the tone-mapped display space [0, 1] (runtime/encodings.py
tonemap), at the normalised exposure.

Optional: guided_gbuffer_decoder (train/guided_decoder.py gbuffer_config: the inverse
renderer's full-resolution decoder) latents [N, 5·(4+1), h, w] (as gbuffer_decoder's),
guide [N, GBUFFER_GUIDE_CHANNELS, H, W] (runtime/guided.py GBUFFER_GUIDE_LAYOUT: gbuffer_decoder's
output codes, then the exposure-normalised input frames) → gbuffers [N, 9, H, W] (as gbuffer_decoder's).

Optional: material_head (train/material_head.py; runtime/materials.py) x [F, MATERIAL_HEAD_CHANNELS, H, W]
(one clip: the exposure-normalised frames' encodings, the coverage and the networks' estimate,
runtime/materials.py head_inputs; H, W multiples of runtime/materials.py MULTIPLE) → materials
[F, 5, H, W] (albedo as its sRGB code, roughness, metallic, in [0, 1]; a head without the albedo
residual: [F, 2, H, W], roughness and metallic; runtime/materials.py head_outputs).

Optional: pixel_inverse (train/pixel_inverse.py: the full-resolution video inverse network) x [N, INPUT_CHANNELS, H, W]
(N = B·F images of B clips of F frames; runtime/pixel_inverse.py network_inputs; H, W multiples of its MULTIPLE),
frames [1] int64 (F) → raw [N, OUTPUT_CHANNELS, H, W] (runtime/pixel_inverse.py decode_outputs).

The UNet graphs are the raw network F_θ; the EDM preconditioning
D(x; σ) = c_skip·x + c_out·F_θ(c_in·x; c_noise) is applied by the caller in float64
(runtime/edm.py), never inside a graph. "Scaled latent" = latent × latent_scale (manifest).
"""
from __future__ import annotations

from diffren.runtime.io.formats import BUFFER_CHANNELS, GBUFFERS

LATENT_CHANNELS = 4
VAE_DOWNSAMPLE = 8
#: Per G-buffer condition of the forward model: latent channels + 1 mask channel.
FORWARD_COND_CHANNELS = len(GBUFFERS) * (LATENT_CHANNELS + 1)
#: The det. inverse UNet's optional full-resolution pixel condition after the RGB latent in its
#: ``cond`` (manifest ``det_pixel_channels``): the frames' two 3-channel encodings space-to-depth
#: onto the latent grid (runtime/guided.py det_pixel_cond).
DET_PIXEL_CHANNELS = 2 * 3 * VAE_DOWNSAMPLE ** 2
ENV_CHANNELS = 3 * LATENT_CHANNELS  # ldr ‖ log ‖ dir latents
BUNDLE_FORMAT = "diffren-bundle/1"

GRAPH_NAMES = ("vae_encoder", "vae_decoder", "env_encoder", "inverse_unet", "forward_unet")
#: Channels of the G-buffer decoder's output, per buffer in GBUFFERS order.
GBUFFER_DECODER_CHANNELS: dict[str, int] = {b: len(BUFFER_CHANNELS[b]) for b in GBUFFERS}
#: Where each buffer sits in the G-buffer decoder's output channels.
GBUFFER_DECODER_SLICES: dict[str, slice] = {}
for _b in GBUFFERS:
    _o = sum(GBUFFER_DECODER_CHANNELS[x] for x in GBUFFER_DECODER_SLICES)
    GBUFFER_DECODER_SLICES[_b] = slice(_o, _o + GBUFFER_DECODER_CHANNELS[_b])
del _b, _o
#: Optional graphs → the graph whose inputs and outputs they have: the deterministic one-step
#: inverse model ("det." in the paper's tables), the tiny VAE (train/tiny_vae.py: the same
#: latent space at a fraction of the cost), and the G-buffer decoder (its own I/O).
OPTIONAL_GRAPHS: dict[str, str] = {
    "inverse_unet_det": "inverse_unet",
    "vae_encoder_tiny": "vae_encoder",
    "vae_decoder_tiny": "vae_decoder",
    "gbuffer_decoder": "gbuffer_decoder",
    "guided_decoder": "guided_decoder",
    "guided_gbuffer_decoder": "guided_gbuffer_decoder",
    "material_head": "material_head",
    "pixel_inverse": "pixel_inverse",
}


def base_graph(name: str) -> str:
    """The required graph whose inputs and outputs ``name`` has (itself for a required one)."""
    return OPTIONAL_GRAPHS.get(name, name)

GRAPH_IO: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "vae_encoder": (("image",), ("latent",)),
    "vae_decoder": (("latent",), ("image",)),
    # env_encoder / forward_unet list env_feat_{k} for k < n_levels (manifest "env_levels")
    "env_encoder": (("env",), ("env_feat_*",)),
    "inverse_unet": (("x", "c_noise", "cond", "domain"), ("F_x",)),
    "forward_unet": (("x", "c_noise", "cond", "env_feat_*"), ("F_x",)),
    "gbuffer_decoder": (("latents",), ("gbuffers",)),
    "guided_decoder": (("latent", "guide"), ("image",)),
    "guided_gbuffer_decoder": (("latents", "guide"), ("gbuffers",)),
    "material_head": (("x",), ("materials",)),
    "pixel_inverse": (("x", "frames"), ("raw",)),
}


def env_feat_names(n_levels: int) -> list[str]:
    return [f"env_feat_{k}" for k in range(n_levels)]


def graph_inputs(name: str, n_levels: int) -> list[str]:
    return _expand(GRAPH_IO[base_graph(name)][0], n_levels)


def graph_outputs(name: str, n_levels: int) -> list[str]:
    return _expand(GRAPH_IO[base_graph(name)][1], n_levels)


def _expand(names, n_levels):
    out = []
    for n in names:
        out.extend(env_feat_names(n_levels) if n == "env_feat_*" else [n])
    return out
