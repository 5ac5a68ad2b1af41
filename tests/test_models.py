"""train/: VAE, spatio-temporal UNet, env encoder, EDM (torch vs runtime/edm.py), checkpoints."""
import dataclasses

import numpy as np
import pytest
import torch

import diffren.runtime.diffusion.edm as redm
from diffren.export.bundle import TINY_ENV, TINY_UNET, TINY_VAE, randomize_
from diffren.runtime.contract import FORWARD_COND_CHANNELS
from diffren.train import edm as tedm
from diffren.train.checkpoint import load_checkpoint, save_checkpoint
from diffren.train.env_encoder import EnvEncoder, EnvEncoderConfig
from diffren.train.unet import SpatioTemporalUNet, UNetConfig
from diffren.train.vae import VAE, VAEConfig

torch.set_num_threads(1)


def n_params(m):
    return sum(p.numel() for p in m.parameters())


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


def tiny_unet(kind, gen):
    cfg = UNetConfig.inverse(**TINY_UNET) if kind == "inverse" else UNetConfig.forward(env_channels=TINY_ENV.channels, **TINY_UNET)
    return randomize_(SpatioTemporalUNet(cfg), gen).eval()


def unet_inputs(net, B, F, h, w, gen):
    cfg = net.config
    x = torch.randn((B, F, 4, h, w), generator=gen)
    c_noise = torch.randn((B,), generator=gen)
    cond = torch.randn((B, F, cfg.cond_channels, h, w), generator=gen)
    domain = torch.randint(0, cfg.n_domains, (B,), generator=gen) if cfg.n_domains else None
    env = None
    if cfg.env_channels:
        env = []
        for lvl, c in enumerate(cfg.env_channels):
            hl, wl = h, w
            for _ in range(lvl):
                hl, wl = -(-hl // 2), -(-wl // 2)
            env.append(torch.randn((B, F, c, hl, wl), generator=gen))
    return x, c_noise, cond, domain, env


# --------------------------------------------------------------------------- 1. VAE


def test_vae_default_size_and_shapes():
    vae = VAE().eval()
    assert n_params(vae) <= 2.05e6, n_params(vae)
    with torch.no_grad():
        for H, W in [(16, 24), (40, 32)]:
            x = torch.rand(2, 3, H, W) * 2 - 1
            recon, mean, logvar = vae(x)
            assert mean.shape == logvar.shape == (2, 4, H // 8, W // 8)
            assert recon.shape == x.shape
            assert torch.equal(vae.decode(mean), recon)  # eval: decodes the mean


def test_vae_rejects_bad_input_and_config():
    with pytest.raises(ValueError, match="downsampling"):
        VAEConfig(channel_mult=(1, 2))
    with pytest.raises(ValueError, match=r"\[N, 3, H, W\]"):
        VAE(TINY_VAE).encode(torch.zeros(1, 4, 8, 8))


def test_vae_kl_and_sampling(gen):
    mean, logvar = torch.zeros(2, 4, 3, 3), torch.zeros(2, 4, 3, 3)
    assert torch.allclose(VAE.kl(mean, logvar), torch.zeros(2))
    z = VAE.sample(mean + 1.0, logvar - 2.0, gen)
    assert z.shape == mean.shape and not torch.equal(z, mean + 1.0)


# --------------------------------------------------------------------------- 2. UNet + env encoder


@pytest.mark.parametrize("kind", ["inverse", "forward"])
def test_unet_default_size(kind):
    cfg = UNetConfig.inverse() if kind == "inverse" else UNetConfig.forward()
    net = SpatioTemporalUNet(cfg)
    assert 3e6 <= n_params(net) <= 5e6, n_params(net)
    assert cfg.cond_channels == (4 if kind == "inverse" else FORWARD_COND_CHANNELS)


@pytest.mark.parametrize("kind", ["inverse", "forward"])
@pytest.mark.parametrize("shape", [(1, 1, 4, 4), (2, 3, 6, 10), (1, 2, 10, 6)])
def test_unet_shapes(kind, shape, gen):
    net = tiny_unet(kind, gen)
    B, F, h, w = shape
    with torch.no_grad():
        out = net(*unet_inputs(net, B, F, h, w, gen))
    assert out.shape == (B, F, 4, h, w)
    assert torch.isfinite(out).all()


def test_unet_zero_output_at_init():
    """conv_out is zero-initialised: F_θ = 0, so D(x) = c_skip·x before training."""
    net = SpatioTemporalUNet(UNetConfig.inverse(**TINY_UNET))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        out = net(*unet_inputs(net, 1, 2, 4, 4, g))
    assert torch.equal(out, torch.zeros_like(out))


def test_unet_domain_temporal_and_env_dependence(gen):
    inv = tiny_unet("inverse", gen)
    x, c, cond, dom, _ = unet_inputs(inv, 1, 3, 4, 6, gen)
    with torch.no_grad():
        a = inv(x, c, cond, torch.tensor([0]))
        b = inv(x, c, cond, torch.tensor([3]))
        assert (a - b).abs().max() > 1e-3  # the domain embedding selects the buffer
        x2 = x.clone()
        x2[:, 2] += 1.0  # change frame 2 only
        d = inv(x2, c, cond, torch.tensor([0]))
        assert (d[:, 0] - a[:, 0]).abs().max() > 1e-4  # temporal attention carries it to frame 0
        # frame order: the network is equivariant to permuting frames
        perm = torch.tensor([2, 0, 1])
        p = inv(x[:, perm], c, cond[:, perm], torch.tensor([0]))
        assert torch.allclose(p, a[:, perm], atol=1e-5)
    fwd = tiny_unet("forward", gen)
    x, c, cond, _, env = unet_inputs(fwd, 1, 2, 4, 4, gen)
    with torch.no_grad():
        a = fwd(x, c, cond, env_feats=env)
        for lvl in range(len(env)):
            env2 = [e.clone() for e in env]
            env2[lvl] = env2[lvl] + torch.randn(env2[lvl].shape, generator=gen)  # (a constant shift is normalised away)
            assert (fwd(x, c, cond, env_feats=env2) - a).abs().max() > 1e-4, lvl  # cross-attn at every level


def test_unet_checks_inputs(gen):
    inv, fwd = tiny_unet("inverse", gen), tiny_unet("forward", gen)
    x, c, cond, dom, _ = unet_inputs(inv, 1, 2, 4, 4, gen)
    with pytest.raises(ValueError, match="domain is required"):
        inv(x, c, cond)
    with pytest.raises(ValueError, match="int64"):
        inv(x, c, cond, dom.to(torch.int32))
    with pytest.raises(ValueError, match="cond must be"):
        inv(x, c, cond[:, :1], dom)
    with pytest.raises(ValueError, match="env_feats is required"):
        fwd(x, c, torch.zeros(1, 2, 25, 4, 4))


@pytest.mark.parametrize("shape", [(1, 1, 16, 16), (2, 3, 6, 10)])
def test_env_encoder_levels(shape, gen):
    enc = randomize_(EnvEncoder(TINY_ENV), gen).eval()
    B, F, h, w = shape
    with torch.no_grad():
        feats = enc(torch.randn((B, F, 12, h, w), generator=gen))
    sizes = [(h, w), (-(-h // 2), -(-w // 2)), (-(-h // 4), -(-w // 4))]
    assert [tuple(f.shape) for f in feats] == [(B, F, c, *s) for c, s in zip(TINY_ENV.channels, sizes)]
    assert EnvEncoderConfig().channels == UNetConfig.forward().env_channels  # defaults fit together


# --------------------------------------------------------------------------- 3. EDM


def test_precondition_matches_runtime():
    sigma = np.geomspace(0.002, 700.0, 257)
    ours = tedm.precondition(torch.from_numpy(sigma))
    ref = redm.precondition(sigma)
    for name, a, b in zip(("c_skip", "c_out", "c_in", "c_noise"), ours, ref):
        assert a.dtype == torch.float64
        np.testing.assert_allclose(a.numpy(), b, rtol=1e-15, atol=0, err_msg=name)
    with pytest.raises(ValueError, match="σ must be"):
        tedm.precondition(torch.tensor([0.0]))


def test_denoiser_combines_in_float64(gen):
    net = tiny_unet("inverse", gen)
    den = tedm.EDMDenoiser(net)
    x, _, cond, dom, _ = unet_inputs(net, 2, 2, 4, 4, gen)
    x = x * 10
    sigma = torch.tensor([0.01, 30.0], dtype=torch.float64)
    with torch.no_grad():
        D = den(x, sigma, cond, dom)
        c_skip, c_out, c_in, c_noise = redm.precondition(sigma.numpy())
        x_in = (c_in[:, None, None, None, None] * x.numpy().astype(np.float64)).astype(np.float32)
        F_x = net(torch.from_numpy(x_in), torch.from_numpy(c_noise.astype(np.float32)), cond, dom).numpy()
    ref = c_skip[:, None, None, None, None] * x.numpy() + c_out[:, None, None, None, None] * F_x
    np.testing.assert_allclose(D.numpy(), ref.astype(np.float32), rtol=1e-6, atol=1e-6)
    with torch.no_grad():  # a Python float σ is broadcast to the batch
        assert torch.equal(den(x, 30.0, cond, dom)[1], D[1])


def test_edm_loss_matches_definition(gen):
    net = tiny_unet("inverse", gen)
    den = tedm.EDMDenoiser(net)
    x0, _, cond, dom, _ = unet_inputs(net, 3, 2, 4, 4, gen)
    loss = tedm.edm_loss(den, x0, cond, dom, generator=torch.Generator().manual_seed(7), reduce=False)
    g = torch.Generator().manual_seed(7)  # replay the same draws: σ first, then the noise
    sigma = torch.exp(redm.P_MEAN + redm.P_STD * torch.randn(3, generator=g, dtype=torch.float64))
    noise = torch.randn(x0.shape, generator=g)
    D = den(x0 + sigma.float()[:, None, None, None, None] * noise, sigma, cond, dom)
    lam = (sigma**2 + 0.25) / (sigma * 0.5) ** 2
    ref = lam.float() * ((D - x0) ** 2).flatten(1).mean(1)
    torch.testing.assert_close(loss, ref)
    total = tedm.edm_loss(den, x0, cond, dom, generator=torch.Generator().manual_seed(7))
    total.backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
    fixed = tedm.edm_loss(den, x0, cond, dom, generator=gen, sigma=redm.SIGMA_DET, reduce=False)
    assert fixed.shape == (3,)


def _toy_np(x, sigma):
    """Exact denoiser of data ~ N(0, σ_d²): D = x·σ_d²/(σ² + σ_d²), in float64 from float32 x."""
    return x.astype(np.float64) * (0.25 / (sigma**2 + 0.25))


def _toy_torch(x, sigma):
    return x.to(torch.float64) * (0.25 / (sigma**2 + 0.25))


@pytest.mark.parametrize("name", ["euler", "heun"])
@pytest.mark.parametrize("steps", [1, 7])
def test_torch_samplers_match_numpy(name, steps):
    sigmas = redm.karras_sigmas(steps)
    x_T = redm.initial_noise((2, 3, 4, 5, 6), float(sigmas[0]), seed=3)
    ref = redm.SAMPLERS[name](_toy_np, x_T, sigmas)
    seen = []
    ours = tedm.SAMPLERS[name](_toy_torch, torch.from_numpy(x_T), sigmas, callback=lambda i, s, d: seen.append(s))
    assert ours.dtype == torch.float32 and ref.dtype == np.float32
    np.testing.assert_allclose(ours.numpy(), ref, rtol=0, atol=1e-10)
    assert seen == [float(s) for s in sigmas[:-1]]


def test_torch_heun_converges_on_gaussian_data():
    """With the exact denoiser of N(0, σ_d²) the ODE maps σ_max·ε to ≈ σ_d·ε (std → 0.5)."""
    sigmas = redm.karras_sigmas(50)
    x = tedm.sample_heun(_toy_torch, torch.from_numpy(redm.initial_noise((20000,), float(sigmas[0]), seed=1)), sigmas)
    assert abs(float(x.std()) - 0.5 * 80 / np.hypot(80, 0.5)) < 0.01


# --------------------------------------------------------------------------- 4. checkpoints


@pytest.mark.parametrize("which", ["vae", "env", "forward"])
def test_checkpoint_round_trip(which, tmp_path, gen):
    if which == "vae":
        model, cfg = randomize_(VAE(TINY_VAE), gen), TINY_VAE
        inp = (torch.rand(1, 3, 16, 16) * 2 - 1,)
    elif which == "env":
        model, cfg = randomize_(EnvEncoder(TINY_ENV), gen), TINY_ENV
        inp = (torch.randn(1, 2, 12, 4, 4),)
    else:
        model = tiny_unet("forward", gen)
        cfg = model.config
        inp = unet_inputs(model, 1, 2, 4, 4, gen)
    extra = {"steps": 10, "seed": 5, "command": "pytest", "latent_scale": 0.9}
    save_checkpoint(tmp_path, "m", model, cfg, extra)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.safetensors"]
    loaded, cfg2, extra2 = load_checkpoint(tmp_path, "m")
    assert cfg2 == cfg and type(cfg2) is type(cfg) and extra2 == extra
    assert not loaded.training
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    model.eval()
    with torch.no_grad():
        a, b = model(*inp), loaded(*inp)
    for u, v in zip(a if isinstance(a, (list, tuple)) else [a], b if isinstance(b, (list, tuple)) else [b]):
        assert torch.equal(u, v)


def test_checkpoint_refuses_unknown(tmp_path, gen):
    with pytest.raises(TypeError, match="cannot checkpoint"):
        save_checkpoint(tmp_path, "d", tedm.EDMDenoiser(tiny_unet("inverse", gen)), UNetConfig(), {})
    with pytest.raises(TypeError, match="needs a VAEConfig"):
        save_checkpoint(tmp_path, "v", VAE(TINY_VAE), TINY_ENV, {})
    with pytest.raises(FileNotFoundError, match="not found"):
        load_checkpoint(tmp_path, "absent")
    cfg = dataclasses.replace(TINY_VAE, base_channels=4)
    save_checkpoint(tmp_path, "v", VAE(cfg), cfg, {})
    (tmp_path / "v.json").write_text((tmp_path / "v.json").read_text().replace('"VAE"', '"os.system"'))
    with pytest.raises(ValueError, match="unknown model class"):
        load_checkpoint(tmp_path, "v")
