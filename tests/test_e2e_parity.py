"""End-to-end parity: a full sampling run through torch (models + torch sampler) and
through the runtime (onnxruntime graphs + numpy sampler) from the same noise must give the
same decoded video (PSNR ≥ 50 dB; DESIGN / issue 2 item 7).

Both sides share only the conventions (encodings, σ schedule, seeds); every network
evaluation runs once in torch and once in onnxruntime.
"""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from diffren.runtime.models.bundle import load_bundle  # noqa: E402
from diffren.runtime.diffusion.edm import initial_noise, karras_sigmas  # noqa: E402
from diffren.runtime.encodings import env_encodings, gbuffer_decode, gbuffer_encode, rgb_decode, rgb_encode  # noqa: E402
from diffren.runtime.io.formats import GBUFFERS  # noqa: E402
from diffren.runtime.eval.metrics import psnr  # noqa: E402
from diffren.runtime.pipelines.renderer import Renderer
from diffren.runtime.diffusion.denoiser import stream_seed  # noqa: E402

F, H, W = 3, 32, 32  # a multiple of the pad size, so neither side pads
STEPS, SEED = 6, 11


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    import diffren.export as export
    from diffren.train.checkpoint import load_checkpoint

    base = tmp_path_factory.mktemp("e2e")
    export.make_tiny_checkpoints(base / "ckpt", seed=5)
    export.export_bundle(base / "ckpt", base / "bundle", verify=False, log=lambda *a: None)
    nets = {n: load_checkpoint(base / "ckpt", n)[0].eval() for n in ("vae", "inverse", "forward", "env_encoder")}
    extra = load_checkpoint(base / "ckpt", "vae")[2]
    return nets, float(extra["latent_scale"]), Renderer(load_bundle(base / "bundle", threads=1))


def _torch_encode(vae, imgs, scale):  # imgs [N, H, W, 3] in [−1, 1] → scaled latents
    with torch.no_grad():
        mean, _ = vae.encode(torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2))).float())
    return mean * scale


def _torch_decode(vae, lat, scale):  # [N, 4, h, w] scaled → images [N, H, W, 3]
    with torch.no_grad():
        return vae.decode(lat.float() / scale).numpy().transpose(0, 2, 3, 1)


def _torch_sample(denoiser, shape, seed, sigmas, **cond):
    from diffren.train.edm import sample_euler

    x = torch.from_numpy(initial_noise(shape, sigmas[0], seed))
    with torch.no_grad():
        return sample_euler(lambda x, s: denoiser(x, s, **cond), x, sigmas)


def test_inverse_sampling_torch_vs_runtime(models):
    from diffren.train.edm import EDMDenoiser

    nets, scale, renderer = models
    rgb = (np.random.default_rng(0).random((F, H, W, 3)) * 3).astype(np.float32)
    k = GBUFFERS.index("albedo")
    # the networks' path (the edge refinement after it has tests of its own: tests/test_refine.py)
    ours = renderer.decompose(rgb, ["albedo"], steps=STEPS, sampler="euler", seed=SEED, refine="none")["albedo"]

    cond = _torch_encode(nets["vae"], rgb_encode(rgb), scale)[None]  # [1, F, 4, h, w]
    b = renderer.bundle
    sigmas = karras_sigmas(STEPS, b.sigma_min, b.sigma_max, b.rho)
    lat = _torch_sample(EDMDenoiser(nets["inverse"]), tuple(cond.shape), stream_seed(SEED, 0, k), sigmas,
                        cond=cond, domain=torch.tensor([k]))
    ref = gbuffer_decode("albedo", _torch_decode(nets["vae"], lat[0], scale))
    assert np.isfinite(ours).all()
    value = psnr(ours, ref)
    print(f"torch vs runtime decompose (albedo): {value:.1f} dB")
    assert value >= 50.0, f"torch vs runtime decompose: {value:.1f} dB"


def test_forward_sampling_torch_vs_runtime(models):
    from diffren.train.edm import EDMDenoiser

    nets, scale, renderer = models
    rng = np.random.default_rng(1)
    n = rng.normal(size=(F, H, W, 3))
    gb = {
        "albedo": rng.random((F, H, W, 3)).astype(np.float32),
        "normal": (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32),
        "depth": (rng.random((F, H, W, 1)) + 1).astype(np.float32),
        "roughness": rng.random((F, H, W, 1)).astype(np.float32),
    }  # metallic absent: zeros + mask 0 on both sides
    env = (rng.random((16, 32, 3)) * 20).astype(np.float32)
    cams = np.stack([np.eye(4)] * F)
    ours = renderer.render(gb, env, cams, None, steps=STEPS, sampler="euler", seed=SEED)

    C = 4
    cond = torch.zeros((1, F, 5 * (C + 1), H // 8, W // 8))
    for b in gb:
        k = GBUFFERS.index(b)
        nf = (float(gb["depth"].min()), float(gb["depth"].max())) if b == "depth" else None
        cond[0, :, k * (C + 1):k * (C + 1) + C] = _torch_encode(nets["vae"], gbuffer_encode(b, gb[b], nf), scale)
        cond[0, :, k * (C + 1) + C] = 1.0
    env_imgs = []
    for f in range(F):
        enc = env_encodings(env, H, W, cams[f], None)
        env_imgs.extend(enc[e] for e in ("ldr", "log", "dir"))
    env_lat = _torch_encode(nets["vae"], np.stack(env_imgs), scale).reshape(1, F, 12, H // 8, W // 8)
    with torch.no_grad():
        feats = nets["env_encoder"](env_lat)
    b = renderer.bundle
    sigmas = karras_sigmas(STEPS, b.sigma_min, b.sigma_max, b.rho)
    lat = _torch_sample(EDMDenoiser(nets["forward"]), (1, F, C, H // 8, W // 8), stream_seed(SEED, 1), sigmas,
                        cond=cond, env_feats=feats)
    ref = rgb_decode(_torch_decode(nets["vae"], lat[0], scale))
    from diffren.runtime.encodings import tonemap

    value = psnr(tonemap(ours), tonemap(ref))
    print(f"torch vs runtime render: {value:.1f} dB")
    assert value >= 50.0, f"torch vs runtime render: {value:.1f} dB"
