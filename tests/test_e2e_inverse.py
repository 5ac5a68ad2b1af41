"""End-to-end fine-tuning of the det. inverse path (train/e2e_inverse.py): the torch chain it
trains is the deployed decompose path (same numbers as the bundle's graphs), its invariant
losses are invariant, and a short run trains, resumes and exports into a bundle the runtime uses."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

import torch  # noqa: E402

from diffren.runtime.errors import DiffrenError  # noqa: E402

from test_precision import make_full_clip  # noqa: E402


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2esplit")
    for i in range(3):
        make_full_clip(d / f"clip_{i:05d}", seed=40 + i, frames=2, height=32, width=32)
    return d


@pytest.fixture(scope="module")
def ggcache(split, guided_bundles, tmp_path_factory):
    from diffren.train import train_guided_gbuffer as TGG

    c = tmp_path_factory.mktemp("e2e_ggc")
    TGG.build_cache(split, guided_bundles["random"], c, show_progress=False)
    return c


def test_pack_latents_is_the_runtime_layout():
    from diffren.runtime.encodings import pack_gbuffer_latents
    from diffren.runtime.io.formats import GBUFFERS
    from diffren.train.e2e_inverse import pack_latents

    lat = np.random.default_rng(0).normal(size=(2, 5, 3, 4, 2, 2)).astype(np.float32)  # [B, K, n, 4, h, w]
    ours = pack_latents(torch.from_numpy(lat)).numpy()
    for b in range(2):
        ref = pack_gbuffer_latents({g: lat[b, k] for k, g in enumerate(GBUFFERS)})
        np.testing.assert_array_equal(ours[b * 3:(b + 1) * 3], ref)


def test_invariant_losses():
    from diffren.runtime.contract import GBUFFER_DECODER_SLICES as S
    from diffren.train.e2e_inverse import si_albedo_loss, ssi_depth_loss

    g = torch.Generator().manual_seed(0)
    t = torch.rand(2, 9, 8, 8, generator=g) * 2 - 1
    cov = (torch.rand(2, 1, 8, 8, generator=g) > 0.3).float()
    p = t.clone()
    p[:, S["depth"]] = 0.3 * t[:, S["depth"]] - 0.2  # depth up to scale and shift
    a01 = (t[:, S["albedo"]] + 1) / 2
    p[:, S["albedo"]] = 2 * a01 * torch.tensor([0.5, 0.8, 0.6]).view(1, 3, 1, 1) - 1  # albedo up to a per-channel scale
    assert ssi_depth_loss(p, t, cov).item() < 1e-5
    assert si_albedo_loss(p, t, cov).item() < 1e-5
    q = p.clone()
    q[:, S["depth"]] = torch.rand(2, 1, 8, 8, generator=g)
    q[:, S["albedo"]] = torch.rand(2, 3, 8, 8, generator=g)
    assert ssi_depth_loss(q, t, cov).item() > 0.01 and si_albedo_loss(q, t, cov).item() > 0.01


def test_normal_angle_loss():
    """The angle term is the angle between the normals (against arccos of the normalised dot
    product, away from where arccos is ill-conditioned), its gradient is finite where the normals
    agree or oppose, and the options add what they say to the guided decoder's loss."""
    from diffren.runtime.contract import GBUFFER_DECODER_SLICES as S
    from diffren.train.train_guided_gbuffer import loss_fn, normal_angle, scalar_mse

    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(2, 3, 6, 6, generator=g), torch.randn(2, 3, 6, 6, generator=g)
    ref = torch.arccos(torch.nn.functional.cosine_similarity(a, b, dim=1).clamp(-1, 1)).unsqueeze(1)
    torch.testing.assert_close(normal_angle(a, b), ref, atol=1e-5, rtol=1e-5)
    for other, expected in ((a.clone(), 0.0), (-2.0 * a, np.pi)):  # equal, opposite
        x = a.clone().requires_grad_(True)
        theta = normal_angle(x, other)
        theta.sum().backward()
        assert torch.isfinite(x.grad).all()
        assert float((theta - expected).abs().max()) < 1e-3
    t = torch.rand(2, 9, 8, 8, generator=g) * 2 - 1
    p = t + 0.1 * torch.randn(2, 9, 8, 8, generator=g)
    alpha = torch.ones(2, 1, 8, 8)
    cov = (alpha > 0.5).float()
    base = loss_fn(p, t, alpha)
    pn, tn = p[:, S["normal"]], t[:, S["normal"]]
    cos = torch.nn.functional.cosine_similarity(pn, tn, dim=1).mean()
    torch.testing.assert_close(loss_fn(p, t, alpha, angle=True) - base, normal_angle(pn, tn).mean() - (1 - cos))
    torch.testing.assert_close(loss_fn(p, t, alpha, scalar_l2=2.0) - base, 2.0 * scalar_mse(p, t, cov))
    l1 = sum((p[:, S[k]] - t[:, S[k]]).abs().mean() for k in ("roughness", "metallic"))
    torch.testing.assert_close(base - loss_fn(p, t, alpha, scalar_l1=0.0), l1)  # the scalars' L1 alone removed


def _deployed_codes(bundle, npz) -> tuple[np.ndarray, np.ndarray]:
    """(joint codes, guided codes) ``[F, 9, H, W]`` of a cached clip as the runtime computes them:
    its encoder, Decompose.condition, the det. graph, the joint then the guided decoder."""
    from diffren.runtime.encodings import pack_gbuffer_latents
    from diffren.runtime.io.formats import GBUFFERS
    from diffren.runtime.models.gbuffer_decoders import GUIDED_GBUFFER_GRAPH, gbuffer_guide
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(bundle)
    rgb = np.clip(np.asarray(np.load(npz)["rgb"], np.float32), 0, 65504)
    cond = r.decomposer.condition(r.codec.encode_rgb(rgb)[0], rgb, det=True)
    lat = r.decomposer._sample_group(list(GBUFFERS), cond, rgb.shape[0], "inverse_unet_det", 1, "euler", 0, True)
    packed = pack_gbuffer_latents({b: lat[j] for j, b in enumerate(GBUFFERS)})
    base = np.asarray(bundle.run("gbuffer_decoder", {"latents": packed})["gbuffers"], np.float32)
    guide = gbuffer_guide(base.transpose(0, 2, 3, 1), rgb).transpose(0, 3, 1, 2)
    return base, np.asarray(bundle.run(GUIDED_GBUFFER_GRAPH, {"latents": packed, "guide": np.ascontiguousarray(guide)})
                            ["gbuffers"], np.float32)


def _checkpoints_with_tuned(src, tuned, dst):
    """``dst``: the checkpoints of ``src`` with inverse_det and guided_gbuffer_decoder from ``tuned``."""
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    for name in ("inverse_det", "guided_gbuffer_decoder"):
        for ext in (".json", ".safetensors"):
            (dst / f"{name}{ext}").write_bytes((tuned / f"{name}{ext}").read_bytes())
    return dst


def test_chain_is_the_deployed_path(ggcache, guided_bundles):
    """At step 0 the torch chain gives the codes the bundle's graphs give (encoder → det. →
    joint → guided), so what E2E optimises is what `diffren decompose` runs."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.train import e2e_inverse as E

    bundle_dir = guided_bundles["random"]
    a = E.E2EArgs(cache=str(ggcache), bundle=str(bundle_dir), ckpt=str(bundle_dir.parent / "ckpt"), out="unused")
    unet, joint, guided, *_ = E._load_models(a, bundle_dir.parent / "no_state_here")
    clips = E.E2EClips(sorted(ggcache.glob("clip_*.npz"))[:1], str(bundle_dir), show_progress=False)
    bundle = load_bundle(bundle_dir)
    chain = E.E2EChain(unet.eval(), joint, guided.eval(), bundle.sigma_det)
    c = clips.clips[0]
    with torch.no_grad():
        base, codes = chain(torch.from_numpy(c["cond"])[None],
                            torch.from_numpy(clips.frames(c)).permute(0, 3, 1, 2))

    ref_base, ref = _deployed_codes(bundle, sorted(ggcache.glob("clip_*.npz"))[0])
    # float32 through a few dozen layers: relative differences of order 1e-6; 1e-4 of the code range (2)
    assert np.abs(base.numpy() - ref_base).max() <= 2e-4
    assert np.abs(codes.numpy() - ref).max() <= 2e-4


def test_train_resume_export(split, ggcache, guided_bundles, tmp_path):
    from diffren.export import export_bundle
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.io.formats import read_clip
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.train import e2e_inverse as E

    bundle_dir = guided_bundles["random"]
    src = bundle_dir.parent / "ckpt"
    out = tmp_path / "e2e"
    args = dict(cache=str(ggcache), bundle=str(bundle_dir), ckpt=str(src), out=str(out), eval_cache=str(ggcache),
                frames_per_step=2, frames_mix="2:0.5,1:0.5", crop=16, progress=False, ckpt_every=2,
                lr_unet=1e-3, lr_decoder=1e-3, warmup=1)
    r = E.train_inverse_e2e(E.E2EArgs(steps=3, **args))
    assert r["step"] == 3 and set(r["eval"]) == {"start", "end"}
    assert set(r["eval"]["end"]) == {"guided", "joint"}
    before = json.loads((out / "inverse_det.json").read_text())["extra"]
    assert before["e2e"] and before["step"] == 3 and before["trainer"] == "inverse-e2e"
    r2 = E.train_inverse_e2e(E.E2EArgs(steps=4, **args))  # resumes from the saved state
    assert r2["step"] == 4
    log = (out / "inverse_e2e.log.csv").read_text().strip().splitlines()
    assert [int(x.split(",")[0]) for x in log[1:]][-1] == 4
    # the fine-tuned weights moved, the frozen joint decoder did not get written
    from diffren.train.checkpoint import load_checkpoint

    u0, _, _ = load_checkpoint(src, "inverse_det")
    u1, _, _ = load_checkpoint(out, "inverse_det")
    assert any(not torch.equal(p, q) for p, q in zip(u0.parameters(), u1.parameters()))
    assert not (out / "gbuffer_decoder.json").exists()
    # export: the tuned det. model and guided decoder with the rest of the checkpoints
    ck = _checkpoints_with_tuned(src, out, tmp_path / "ck")
    export_bundle(ck, tmp_path / "bundle", verify=True, log=lambda *a, **k: None)
    # anchored buffers: their targets are the anchor chain's outputs, the others stay the truth;
    # a chain anchored to itself has no roughness/metallic error, against the truth it has
    chain = E.E2EChain(u0, load_checkpoint(src, "gbuffer_decoder")[0], load_checkpoint(src, "guided_gbuffer_decoder")[0],
                       load_bundle(bundle_dir).sigma_det).eval()
    b = E.E2EClips(sorted(ggcache.glob("clip_*.npz"))[:1], str(bundle_dir), show_progress=False).sample(
        np.random.default_rng(0), 2, 1, 16)
    with torch.no_grad():
        _, codes = chain(b["cond"], b["frames"], b["crops"])
    t = E.anchored_target(b["target"], codes, ("roughness", "metallic"))
    S = E._S
    assert torch.equal(t[:, S["metallic"]], codes[:, S["metallic"]]) and torch.equal(t[:, S["normal"]],
                                                                                       b["target"][:, S["normal"]])
    cov = (b["alpha"] > 0.5).float()
    assert float(E.scalar_mse(codes, t, cov)) == 0.0 and float(E.scalar_mse(codes, b["target"], cov)) > 0.0
    with pytest.raises(DiffrenError):
        E.parse_anchor_buffers("roughness,gloss")
    r3 = E.train_inverse_e2e(E.E2EArgs(steps=2, anchor=str(src), anchor_latent=1.0,
                                       **{**args, "out": str(tmp_path / "e2e_anchor")}))
    assert r3["step"] == 2 and json.loads((tmp_path / "e2e_anchor" / "inverse_det.json").read_text())["extra"]["anchor"]
    rgb = read_clip(split / "clip_00000", load_env=False).buffers["rgb"]
    res = Renderer(load_bundle(tmp_path / "bundle")).decompose(rgb, det=True)
    assert all(np.isfinite(np.asarray(res[b])).all() for b in ("albedo", "normal", "roughness"))


def test_pixel_stem_starts_as_the_model_and_learns():
    """grow_pixel_stem: the grown det. UNet gives the old output for any pixel condition (its stem's
    last conv is zero), the stem gets gradients, and space_to_depth is torch's pixel_unshuffle."""
    from diffren.runtime.contract import DET_PIXEL_CHANNELS, VAE_DOWNSAMPLE
    from diffren.runtime.models.det_condition import det_pixel_cond, space_to_depth
    from diffren.runtime.encodings import frame_encodings
    from diffren.runtime.diffusion.windows import pad_frames
    from diffren.train.unet import SpatioTemporalUNet, UNetConfig, grow_pixel_stem

    torch.manual_seed(0)
    u = SpatioTemporalUNet(UNetConfig.inverse(channels=(16, 16, 32), head_channels=8, emb_channels=32,
                                             fourier_channels=16)).eval()
    for p in u.parameters():  # a trained-looking model: no zero weights
        torch.nn.init.normal_(p, std=0.1)
    g = grow_pixel_stem(u, DET_PIXEL_CHANNELS, 8).eval()
    x, c = torch.randn(2, 3, 4, 4, 6), torch.randn(2, 3, 4, 4, 6)
    pix = torch.randn(2, 3, DET_PIXEL_CHANNELS, 4, 6)
    cn, dom = torch.tensor([-0.5, 0.3]), torch.tensor([0, 4])
    torch.testing.assert_close(g(x, cn, torch.cat([c, pix], 2), domain=dom), u(x, cn, c, domain=dom), rtol=0, atol=0)
    g(x, cn, torch.cat([c, pix], 2), domain=dom).square().sum().backward()
    assert g.pixel_stem[2].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        g(x, cn, c, domain=dom)  # the pixel channels are required
    with pytest.raises(ValueError):
        grow_pixel_stem(g, DET_PIXEL_CHANNELS)
    im = np.random.default_rng(0).random((2, 16, 24, 6), dtype=np.float32)
    ref = torch.nn.functional.pixel_unshuffle(torch.from_numpy(im).permute(0, 3, 1, 2), VAE_DOWNSAMPLE).numpy()
    assert np.array_equal(space_to_depth(im, VAE_DOWNSAMPLE), ref)
    rgb = np.random.default_rng(1).random((2, 20, 24, 3), dtype=np.float32) * 4
    cond = det_pixel_cond(rgb, 16)  # padded as the RGB latent's frames: 20 → 32 rows
    assert cond.shape == (1, 2, DET_PIXEL_CHANNELS, 4, 4)
    padded, pads = pad_frames(frame_encodings(rgb), 16)
    assert pads == (6, 6, 4, 4) and np.array_equal(cond[0], space_to_depth(padded, VAE_DOWNSAMPLE))
    # latent cell (1, 1) holds pixels 8…15 of the padded frame: frame rows 2…9, columns 4…11
    assert np.array_equal(cond[0, :, :, 1, 1].reshape(2, 6, 8, 8).transpose(0, 2, 3, 1),
                          frame_encodings(rgb)[:, 2:10, 4:12])


def test_pixel_cond_trains_exports_and_is_the_deployed_path(split, ggcache, guided_bundles, tmp_path):
    """--pixel-cond: E2E grows the det. UNet's stem and trains it; the exported bundle records it
    (manifest det_pixel_channels), passes parity, and its decompose path (Decompose.condition)
    gives the torch chain's codes: the runtime's pixel layout is the one trained."""
    from diffren.export import export_bundle
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.contract import DET_PIXEL_CHANNELS
    from diffren.runtime.io.formats import GBUFFERS
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.train import e2e_inverse as E
    from diffren.train.checkpoint import load_checkpoint

    bundle_dir = guided_bundles["random"]
    src = bundle_dir.parent / "ckpt"
    out = tmp_path / "e2e_px"
    args = dict(cache=str(ggcache), bundle=str(bundle_dir), ckpt=str(src), out=str(out), eval_cache=str(ggcache),
                frames_per_step=2, frames_mix="2:0.5,1:0.5", crop=16, progress=False, ckpt_every=2,
                lr_unet=1e-3, lr_decoder=1e-3, lr_pixel=1e-2, warmup=1, pixel_cond=True, pixel_width=8)
    r = E.train_inverse_e2e(E.E2EArgs(steps=3, **args))
    assert r["step"] == 3
    # the start is the model grown from: its report equals the run without the stem
    start = json.loads((out / "inverse_e2e.start_eval.json").read_text())
    plain = E.train_inverse_e2e(E.E2EArgs(steps=1, **{**args, "pixel_cond": False, "out": str(tmp_path / "plain"),
                                                      "lr_unet": 0.0, "lr_decoder": 0.0}))
    assert plain["eval"]["start"] == start
    assert E.train_inverse_e2e(E.E2EArgs(steps=4, **args))["step"] == 4  # resumes, stem and all
    u = load_checkpoint(out, "inverse_det")[0].eval()
    assert u.config.pixel_channels == DET_PIXEL_CHANNELS and u.pixel_stem[2].weight.abs().sum() > 0

    ck = _checkpoints_with_tuned(src, out, tmp_path / "ck")
    with pytest.raises(DiffrenError, match="pixel-cond"):  # a grown model is not silently fed the latent alone
        E._load_models(E.E2EArgs(**{**args, "pixel_cond": False, "ckpt": str(ck)}), tmp_path / "nothing")
    manifest = export_bundle(ck, tmp_path / "bundle", verify=True, log=lambda *a, **k: None)  # parity per graph
    assert manifest["det_pixel_channels"] == DET_PIXEL_CHANNELS
    bundle = load_bundle(tmp_path / "bundle")
    assert bundle.det_pixel_channels == DET_PIXEL_CHANNELS and load_bundle(bundle_dir).det_pixel_channels == 0
    from diffren.train.recover import recover_checkpoints  # the stem comes back out of the shipped graph, exactly

    recover_checkpoints(tmp_path / "bundle", tmp_path / "rec", names=["inverse_det"], log=lambda *a, **k: None)
    ur = load_checkpoint(tmp_path / "rec", "inverse_det")[0]
    assert all(torch.equal(p, q) for p, q in zip(ur.state_dict().values(), u.state_dict().values()))

    clips = E.E2EClips(sorted(ggcache.glob("clip_*.npz"))[:1], str(bundle_dir), show_progress=False, pixel=True)
    chain = E.E2EChain(u, load_checkpoint(ck, "gbuffer_decoder")[0].eval(),
                       load_checkpoint(ck, "guided_gbuffer_decoder")[0].eval(), bundle.sigma_det)
    c = clips.clips[0]
    with torch.no_grad():
        base, codes = chain(torch.from_numpy(clips.cond(c, 0, c["cond"].shape[0]))[None],
                            torch.from_numpy(clips.frames(c)).permute(0, 3, 1, 2))
    rd = Renderer(bundle)
    rgb = np.clip(np.asarray(np.load(sorted(ggcache.glob("clip_*.npz"))[0])["rgb"], np.float32), 0, 65504)
    cond = rd.decomposer.condition(rd.codec.encode_rgb(rgb)[0], rgb, det=True)
    assert cond.shape[2] == 4 + DET_PIXEL_CHANNELS and rd.decomposer.condition(cond[:, :, :4], rgb, False).shape[2] == 4
    ref_base, ref = _deployed_codes(bundle, sorted(ggcache.glob("clip_*.npz"))[0])
    # as test_chain_is_the_deployed_path: float32 noise, 1e-4 of the code range
    assert np.abs(base.numpy() - ref_base).max() <= 2e-4 and np.abs(codes.numpy() - ref).max() <= 2e-4
    res = rd.decompose(rgb, det=True)
    assert all(np.isfinite(np.asarray(res[b])).all() for b in GBUFFERS)
    for k in (1 / 64, 64):  # the pixel condition is made of the normalised frames: exposure-invariant too
        got = rd.decompose(rgb * np.float32(k), det=True)
        for b in GBUFFERS:  # as tests/test_guided_decompose.py test_decompose_is_exposure_invariant
            np.testing.assert_allclose(got[b], res[b], atol=1e-4, err_msg=f"{b} at k = {k}")


def _depth_normal_x_correlation(target: np.ndarray, alpha: np.ndarray) -> float:
    """Correlation of ∂depth/∂column with the normal's x over interior covered pixels: positive in
    OpenGL camera space (x right), where a surface receding to the right faces right."""
    from diffren.train.e2e_inverse import _S

    d, nx = target[..., _S["depth"].start], target[..., _S["normal"].start]
    a = alpha[..., 0] > 0.99
    m = a[..., 2:] & a[..., :-2] & a[..., 1:-1]
    return float(np.corrcoef((d[..., 2:] - d[..., :-2])[m], nx[..., 1:-1][m])[0, 1])


def test_augmentation_is_another_valid_clip(ggcache, guided_bundles):
    """A mirrored window is the clip of a mirrored scene: its condition is the encoder's latent of the
    mirrored frames, its buffers are mirrored with the normal's x negated (the depth/normal relation
    of camera space holds again; left as it was it would flip sign), mirroring twice is the identity;
    both kinds of window are drawn. Without ``augment`` nothing changes."""
    from diffren.runtime.models.codec import LatentCodec
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.contract import VAE_DOWNSAMPLE
    from diffren.runtime.encodings import frame_encodings
    from diffren.runtime.models.det_condition import space_to_depth
    from diffren.train import e2e_inverse as E

    bundle_dir = guided_bundles["random"]
    files = sorted(ggcache.glob("clip_*.npz"))[:1]
    z = np.load(files[0])
    t, a = np.asarray(z["target"], np.float32), np.asarray(z["alpha"], np.float32)
    assert _depth_normal_x_correlation(t, a) > 0.2
    m = E.mirror_target(t)
    assert _depth_normal_x_correlation(m, a[:, :, ::-1]) > 0.2
    unfixed = np.array(t[:, :, ::-1])
    assert _depth_normal_x_correlation(unfixed, a[:, :, ::-1]) < -0.2
    assert np.array_equal(E.mirror_target(m), t)

    clips = E.E2EClips(files, str(bundle_dir), show_progress=False, pixel=True, augment=True)
    rgb = np.clip(np.asarray(z["rgb"], np.float32), 0.0, 65504.0)
    cond_m = LatentCodec(load_bundle(bundle_dir)).encode_rgb(np.ascontiguousarray(rgb[:, :, ::-1]))[0][0]
    rng, seen = np.random.default_rng(0), set()
    F = rgb.shape[0]
    while len(seen) < 2:
        b = clips.sample(rng, F, 1, 0)
        mirror = b["augment"][0]
        seen.add(mirror)
        lat = cond_m if mirror else clips.clips[0]["cond"]
        enc = frame_encodings(rgb[:, :, ::-1] if mirror else rgb)
        want_t = E.mirror_target(t) if mirror else t
        got = b["cond"][0].numpy()
        np.testing.assert_allclose(got[:, :4], lat, atol=1e-6)
        np.testing.assert_allclose(got[:, 4:], space_to_depth(enc, VAE_DOWNSAMPLE), atol=1e-6)
        np.testing.assert_allclose(b["frames"].permute(0, 2, 3, 1).numpy(), enc, atol=1e-6)
        np.testing.assert_allclose(b["target"].permute(0, 2, 3, 1).numpy(), want_t, atol=1e-6)
        assert _depth_normal_x_correlation(b["target"].permute(0, 2, 3, 1).numpy(),
                                           b["alpha"].permute(0, 2, 3, 1).numpy()) > 0.2
    plain = E.E2EClips(files, str(bundle_dir), show_progress=False)
    assert all(plain.sample(rng, F, 1, 0)["augment"] == [False] for _ in range(8))


def test_chain_is_frame_order_equivariant(ggcache, guided_bundles):
    """Permuting a window's frames permutes the chain's output and nothing else (no frame-position
    encoding; every layer but temporal attention is per frame): why training does not reverse windows
    (E2EClips). A check that can fail: the UNet must see the window, so one frame's output changes
    when the others change."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.train import e2e_inverse as E

    bundle_dir = guided_bundles["random"]
    a = E.E2EArgs(cache=str(ggcache), bundle=str(bundle_dir), ckpt=str(bundle_dir.parent / "ckpt"), out="unused")
    unet, joint, guided, *_ = E._load_models(a, bundle_dir.parent / "no_state_here")
    clips = E.E2EClips(sorted(ggcache.glob("clip_*.npz"))[:2], str(bundle_dir), show_progress=False)
    chain = E.E2EChain(unet.eval(), joint, guided.eval(), load_bundle(bundle_dir).sigma_det)
    c, other = clips.clips
    cond = torch.from_numpy(c["cond"])[None]
    frames = torch.from_numpy(clips.frames(c)).permute(0, 3, 1, 2)
    perm = torch.randperm(cond.shape[1], generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        _, codes, lat = chain(cond, frames, return_latents=True)
        _, codes_p, lat_p = chain(cond[:, perm], frames[perm], return_latents=True)
        mixed = cond.clone()
        mixed[:, 1:] = torch.from_numpy(other["cond"])[None, 1:]
        lat_mixed = chain.latents(mixed)
    scale = lat.abs().max()
    assert (lat_p - lat[:, :, perm]).abs().max() <= 1e-5 * scale
    assert (codes_p - codes[perm]).abs().max() <= 1e-4
    assert (lat_mixed[:, :, 0] - lat[:, :, 0]).abs().max() > 1e-3 * scale  # frame 0 sees its window
