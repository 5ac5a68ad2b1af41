"""diffren training side (torch): VAE, spatio-temporal UNet, env encoder, EDM, checkpoints.

Model modules (``vae``, ``unet``, ``env_encoder``, ``edm``, ``checkpoint``) import only
torch, safetensors and ``runtime`` conventions; the runtime never imports this package.
"""
