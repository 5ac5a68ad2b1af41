"""Training side: caches, VAE / denoiser trainers, checkpoints, resume, a tiny overfit.

Tiny clips (32×32, 4 frames) and tiny model configs (``--small``) keep this fast on 2 CPU cores.
"""
import csv
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from diffren.runtime.contract import ENV_CHANNELS, FORWARD_COND_CHANNELS, LATENT_CHANNELS  # noqa: E402
from diffren.runtime.encodings import depth_range, env_encodings, gbuffer_encode, rgb_encode, rotation_y  # noqa: E402
from diffren.runtime.io.formats import GBUFFERS, Camera, Clip, write_clip  # noqa: E402
from diffren.train import data as D  # noqa: E402
from diffren.train.cli import main as train_main  # noqa: E402

F, H, W = 4, 32, 32


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_clip(seed: int, frames: int = F, with_env: bool = True) -> Clip:
    """Random but valid buffers: coverage mask, premultiplied G-buffers, unit normals, HDR env."""
    rng = np.random.default_rng(seed)
    A = (rng.random((frames, H, W, 1)) > 0.3).astype(np.float32)
    n = rng.normal(size=(frames, H, W, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    cams = []
    for f in range(frames):
        m = np.eye(4)
        m[:3, :3] = rotation_y(0.1 * f + seed)
        m[:3, 3] = [0.0, 0.5, 3.0]
        cams.append(Camera(40.0, m))
    return Clip(
        {
            "rgb": (rng.random((frames, H, W, 3)) * 4).astype(np.float32),
            "alpha": A,
            "albedo": (rng.random((frames, H, W, 3)) * A).astype(np.float32),
            "normal": (n * A).astype(np.float32),
            "depth": ((rng.random((frames, H, W, 1)) * 3 + 2) * A).astype(np.float32),
            "roughness": (rng.random((frames, H, W, 1)) * A).astype(np.float32),
            "metallic": ((rng.random((frames, H, W, 1)) > 0.7) * A).astype(np.float32),
        },
        cams,
        env=(rng.random((16, 32, 3)) ** 4 * 50).astype(np.float32) if with_env else None,
        env_to_world=np.stack([rotation_y(0.3 * f) for f in range(frames)]) if with_env else None,
    )


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    for i in range(2):
        write_clip(d / f"clip_{i:05d}", make_clip(i))
    return d


@pytest.fixture(scope="module")
def image_cache(data_dir):
    return D.build_image_cache(data_dir, data_dir.parent / "cache", progress=False)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory, image_cache):
    """A tiny trained VAE (shared by the latent-cache and denoiser tests)."""
    out = tmp_path_factory.mktemp("ckpt")
    rc = train_main(["vae", "--data", str(image_cache.path), "--out", str(out), "--steps", "4", "--small",
                     "--batch", "4", "--crop", "16", "--ckpt-every", "2", "--log-every", "1", "--no-progress"])
    assert rc == 0
    return out


def _log_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --------------------------------------------------------------------------- caches


def test_image_cache_holds_the_runtime_encodings(data_dir, image_cache):
    from diffren.runtime.io.formats import read_clip

    assert len(image_cache) == 2
    assert set(image_cache.kinds) == set(D.KINDS) | {"alpha"}
    c = image_cache.clips[0]
    assert c.frames == F and set(c.kinds) == set(image_cache.kinds)
    clip = read_clip(data_dir / c.name)
    got = {k: np.asarray(image_cache.rows(k, 0), np.float32) for k in D.KINDS}
    for k, a in got.items():
        assert a.shape == (F, 3, H, W) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0 + 1e-3), k
    np.testing.assert_allclose(got["rgb"], np.moveaxis(rgb_encode(clip.buffers["rgb"]), -1, 1), atol=2e-3)
    nf = depth_range(clip.buffers["depth"], clip.buffers["alpha"])
    assert c.meta["depth_near_far"] == pytest.approx(list(nf))
    np.testing.assert_allclose(got["depth"], np.moveaxis(gbuffer_encode("depth", clip.buffers["depth"], nf), -1, 1),
                               atol=2e-3)
    enc = env_encodings(clip.env, H, W, clip.cameras[2].cam_to_world, clip.env_rotation(2))
    for e in ("ldr", "log", "dir"):
        np.testing.assert_allclose(got[f"env_{e}"][2], np.moveaxis(enc[e], -1, 0), atol=2e-3)
    # the VAE sampler draws from every kind; crops are square and inside the frame
    s = D.VAEImageSampler(image_cache)
    imgs, kinds = s.sample(64, np.random.default_rng(0), crop=16)
    assert imgs.shape == (64, 3, 16, 16) and set(kinds) == set(D.KINDS)


def test_image_cache_is_incremental_and_skips_bad_clips(tmp_path, capsys):
    d = tmp_path / "data"
    write_clip(d / "clip_00000", make_clip(5))
    write_clip(d / "clip_00001", make_clip(6, with_env=False))
    s1 = D.build_image_cache(d, tmp_path / "c", progress=False)
    assert len(s1) == 2 and "env_ldr" not in s1.clips[1].kinds and s1.has(1, "albedo")
    first = np.asarray(s1.rows("rgb", 0)).copy()
    write_clip(d / "clip_00002", make_clip(7))
    (d / "clip_00003").mkdir()  # a clip whose frames are missing
    (d / "clip_00003" / "clip.json").write_text(json.dumps(
        {"format": "diffren-clip/1", "width": W, "height": H, "frames": 2, "cameras": []}))
    capsys.readouterr()
    s2 = D.build_image_cache(d, tmp_path / "c", progress=False)
    err = capsys.readouterr().err
    assert "2 clips reused, 2 to encode" in err and "skipping clip clip_00003" in err and "frame_0000.exr" in err
    assert [c.name for c in s2.clips] == ["clip_00000", "clip_00001", "clip_00002"]
    np.testing.assert_array_equal(np.asarray(s2.rows("rgb", 0)), first)
    # the env-less clip cannot feed the forward model, the others can
    assert D.ClipBatcher(s2, F, ("rgb",) + D.ENV_KINDS).ids == [0, 2]


def test_forward_cond_layout_and_env_input():
    rng = np.random.default_rng(0)
    lat = {k: rng.normal(size=(2, 3, 4, 2, 2)).astype(np.float32) for k in D.KINDS}
    keep = np.array([[1, 0, 1, 1, 1], [1, 1, 1, 1, 0]], bool)
    cond = D.forward_cond(lat, keep)
    assert cond.shape == (2, 3, FORWARD_COND_CHANNELS, 2, 2)
    C = LATENT_CHANNELS
    for b in range(2):
        for j, g in enumerate(GBUFFERS):
            blk = cond[b, :, j * (C + 1):(j + 1) * (C + 1)]
            np.testing.assert_array_equal(blk[:, :C], lat[g][b] if keep[b, j] else 0.0)
            np.testing.assert_array_equal(blk[:, C], float(keep[b, j]))
    env = D.env_input(lat)
    assert env.shape[2] == ENV_CHANNELS
    np.testing.assert_array_equal(env[:, :, 8:12], lat["env_dir"])


# --------------------------------------------------------------------------- VAE


def test_vae_checkpoints_and_resume(ckpt, image_cache):
    meta = json.loads((ckpt / "vae.json").read_text())
    ex = meta["extra"]
    assert ex["step"] == 4 and ex["steps"] == 4 and ex["seed"] == 0 and ex["command"][:3] == ["diffren", "train", "vae"]
    assert ex["data"] == str(image_cache.path.resolve())
    assert math.isfinite(ex["latent_scale"]) and ex["latent_scale"] > 0
    assert set(ex["eval_psnr"]) == set(D.KINDS) and all(math.isfinite(v) for v in ex["eval_psnr"].values())
    assert (ckpt / "vae.safetensors").is_file() and (ckpt / "vae.state.pt").is_file()
    rows = _log_rows(ckpt / "vae.log.csv")
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4] and all(math.isfinite(float(r["loss"])) for r in rows)

    # resume in a copy: continues the step count, the log keeps each step once
    import shutil

    out2 = ckpt.parent / "vae_resume"
    shutil.copytree(ckpt, out2)
    rc = train_main(["vae", "--data", str(image_cache.path), "--out", str(out2), "--steps", "6", "--small",
                     "--batch", "4", "--crop", "16", "--log-every", "1", "--no-progress"])
    assert rc == 0
    assert json.loads((out2 / "vae.json").read_text())["extra"]["step"] == 6
    assert [int(r["step"]) for r in _log_rows(out2 / "vae.log.csv")] == [1, 2, 3, 4, 5, 6]
    st = torch.load(out2 / "vae.state.pt", weights_only=True)
    assert st["step"] == 6 and st["optimizer"]["state"]  # Adam moments travel with the run


def test_latent_cache_is_posterior_mean_times_scale(ckpt, image_cache):
    from diffren.train.train_vae import build_latents, load_vae

    lat = build_latents(image_cache, ckpt, progress=False)
    vae, scale, vid = load_vae(ckpt)
    assert lat.index["vae_id"] == vid and lat.index["latent_scale"] == pytest.approx(scale)
    assert lat.arrays["rgb"].shape == (2 * F, LATENT_CHANNELS, H // 8, W // 8)
    x = torch.from_numpy(np.asarray(image_cache.rows("normal", 1), np.float32))
    with torch.no_grad():
        mean, _ = vae.encode(x)
    np.testing.assert_allclose(lat.rows("normal", 1), mean.numpy() * scale, rtol=1e-4, atol=1e-5)
    # a second build with nothing changed reuses the cache as is
    again = build_latents(image_cache, ckpt, progress=False)
    assert again.path == lat.path and again.index["created"] == lat.index["created"]


# --------------------------------------------------------------------------- denoisers


@pytest.mark.parametrize("mode,name", [("inverse", "inverse"), ("forward", "forward")])
def test_denoiser_trains_checkpoints_and_resumes(ckpt, image_cache, mode, name):
    base = ["--data", str(image_cache.path), "--out", str(ckpt), "--small", "--frames", "3", "--batch", "2",
            "--log-every", "1", "--no-progress"]
    assert train_main([mode, *base, "--steps", "3", "--ckpt-every", "2"]) == 0
    meta = json.loads((ckpt / f"{name}.json").read_text())
    ex = meta["extra"]
    assert meta["class"] == "SpatioTemporalUNet" and ex["step"] == 3 and ex["seed"] == 0
    assert ex["vae_id"] and ex["latent_scale"] > 0 and ex["command"][2] == mode
    rows = _log_rows(ckpt / f"{name}.log.csv")
    assert [int(r["step"]) for r in rows] == [1, 2, 3] and all(math.isfinite(float(r["loss"])) for r in rows)
    if mode == "forward":
        env_meta = json.loads((ckpt / "env_encoder.json").read_text())
        assert env_meta["class"] == "EnvEncoder" and env_meta["extra"]["step"] == 3
    assert train_main([mode, *base, "--steps", "5"]) == 0
    assert json.loads((ckpt / f"{name}.json").read_text())["extra"]["step"] == 5
    assert [int(r["step"]) for r in _log_rows(ckpt / f"{name}.log.csv")] == [1, 2, 3, 4, 5]
    # the checkpoint holds the EMA, the state file the raw weights: they differ after training
    from diffren.train.checkpoint import load_checkpoint

    ema, _, _ = load_checkpoint(ckpt, name)
    raw = torch.load(ckpt / f"{name}.state.pt", weights_only=True)["model"]
    diff = max((raw[k] - v).abs().max().item() for k, v in ema.state_dict().items() if v.dtype.is_floating_point)
    assert diff > 0


def test_inverse_det_starts_from_inverse(ckpt, image_cache):
    base = ["--data", str(image_cache.path), "--out", str(ckpt), "--small", "--frames", "3", "--no-progress"]
    if not (ckpt / "inverse.json").is_file():
        assert train_main(["inverse", *base, "--steps", "2"]) == 0
    assert train_main(["inverse-det", *base, "--steps", "2"]) == 0
    ex = json.loads((ckpt / "inverse_det.json").read_text())["extra"]
    assert ex["step"] == 2 and ex["sigma_det"] == 80.0 and ex["det_input"] == "zeros"
    assert ex["init"].endswith("inverse")
    assert train_main(["inverse-det", *base, "--steps", "3"]) == 0
    assert json.loads((ckpt / "inverse_det.json").read_text())["extra"]["step"] == 3


def test_missing_vae_is_one_clear_error(image_cache, tmp_path, capsys):
    rc = train_main(["inverse", "--data", str(image_cache.path), "--out", str(tmp_path / "none"), "--steps", "1",
                     "--small", "--no-progress"])
    assert rc == 1
    assert "VAE checkpoint not found" in capsys.readouterr().err


# --------------------------------------------------------------------------- overfit


def test_tiny_models_overfit_a_fixed_batch(image_cache):
    """Same batch, same noise and σ every step: the loss must fall well below its start."""
    from diffren.train.edm import EDMDenoiser, edm_loss
    from diffren.train.train_denoiser import small_unet_config
    from diffren.train.train_vae import small_vae_config
    from diffren.train.unet import SpatioTemporalUNet
    from diffren.train.vae import VAE

    torch.manual_seed(0)
    # the env encodings are smooth images (the random G-buffers are per-pixel noise, which no
    # 48× bottleneck reconstructs): a VAE must fit four of them quickly
    smooth = D.VAEImageSampler(image_cache, kinds=D.ENV_KINDS)
    x = torch.from_numpy(smooth.sample(4, np.random.default_rng(0), crop=16)[0])
    vae = VAE(small_vae_config())
    opt = torch.optim.Adam(vae.parameters(), lr=2e-3)
    losses = []
    for _ in range(30):
        rec, mean, logvar = vae(x, generator=torch.Generator().manual_seed(0))
        loss = (rec - x).abs().sum(dim=(1, 2, 3)).mean() + 1e-6 * vae.kl(mean, logvar).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses) and losses[-1] < 0.5 * losses[0], losses
    assert np.mean(losses[-5:]) < np.mean(losses[5:10]) < np.mean(losses[:5]), losses

    rng = np.random.default_rng(0)
    x0 = torch.from_numpy(rng.normal(size=(2, 3, 4, 4, 4)).astype(np.float32) * 0.5)
    cond = torch.from_numpy(rng.normal(size=(2, 3, 4, 4, 4)).astype(np.float32))
    dom = torch.tensor([0, 3])
    net = EDMDenoiser(SpatioTemporalUNet(small_unet_config("inverse")))
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    losses = []
    for _ in range(30):
        loss = edm_loss(net, x0, cond, domain=dom, generator=torch.Generator().manual_seed(1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses) and losses[-1] < 0.6 * losses[0], losses


# --------------------------------------------------------------------------- decoder fine-tune, tiny VAE


def test_decoder_only_finetune_keeps_the_latent_space(ckpt, image_cache, tmp_path):
    """`train vae --decoder-from`: encoder weights bit-identical, decoder changed, the
    latent identity and scale of the source VAE kept, so its latent cache is reused."""
    from diffren.train.checkpoint import load_checkpoint
    from diffren.train.train_vae import build_latents

    out = tmp_path / "dec"
    rc = train_main(["vae", "--data", str(image_cache.path), "--out", str(out), "--steps", "3", "--small",
                     "--batch", "4", "--crop", "16", "--log-every", "1", "--no-progress", "--decoder-from", str(ckpt)])
    assert rc == 0
    src, _, src_extra = load_checkpoint(ckpt, "vae")
    new, _, extra = load_checkpoint(out, "vae")
    for (k, a), (_, b) in zip(src.encoder.state_dict().items(), new.encoder.state_dict().items()):
        assert torch.equal(a, b), k
    assert any(not torch.equal(a, b) for a, b in zip(src.decoder.state_dict().values(), new.decoder.state_dict().values()))
    assert extra["latent_id"] == D.vae_identity(ckpt) == D.vae_identity(out)
    assert extra["latent_scale"] == src_extra["latent_scale"]
    assert build_latents(image_cache, out, progress=False).path == build_latents(image_cache, ckpt, progress=False).path
    # a full VAE run in the same dir is refused rather than mixed in
    with pytest.raises(Exception, match="already holds a full VAE run"):
        from diffren.train.train_vae import VAETrainArgs, train_vae

        train_vae(VAETrainArgs(data=str(image_cache.path), out=str(ckpt), steps=5, small=True, batch=2, crop=16,
                               decoder_from=str(out), progress=False))


def test_tiny_vae_distils_into_the_vae_latent_space(ckpt, image_cache, tmp_path):
    """`train vae-tiny`: checkpoints, resumes, records the latent space it was distilled
    into, reports held-out PSNRs; and the loss falls on a fixed budget."""
    out = tmp_path / "tiny"
    args = ["vae-tiny", "--data", str(image_cache.path), "--out", str(out), "--vae", str(ckpt), "--small",
            "--batch", "4", "--crop", "16", "--log-every", "1", "--no-progress", "--lr", "3e-3"]
    assert train_main(args + ["--steps", "40", "--ckpt-every", "20"]) == 0
    meta = json.loads((out / "vae_tiny.json").read_text())
    ex = meta["extra"]
    assert meta["class"] == "TinyVAE" and ex["step"] == 40
    assert ex["latent_id"] == D.vae_identity(ckpt)
    assert ex["latent_scale"] == json.loads((ckpt / "vae.json").read_text())["extra"]["latent_scale"]
    ev = json.loads((out / "vae_tiny.eval.json").read_text())["psnr"]
    assert ev and all(math.isfinite(v[k]) for v in ev.values() for k in ("full", "tiny_decoder", "tiny", "latent_rmse"))
    rows = _log_rows(out / "vae_tiny.log.csv")
    first = np.mean([float(r["loss"]) for r in rows[:5]])
    last = np.mean([float(r["loss"]) for r in rows[-5:]])
    assert last < first, (first, last)
    assert train_main(args + ["--steps", "42"]) == 0  # resume
    assert [int(r["step"]) for r in _log_rows(out / "vae_tiny.log.csv")] == list(range(1, 43))
    with pytest.raises(Exception, match="multiple of 8"):
        from diffren.train.train_tiny_vae import TinyVAETrainArgs, train_tiny_vae

        train_tiny_vae(TinyVAETrainArgs(data=str(image_cache.path), out=str(tmp_path / "t2"), vae=str(ckpt), crop=12,
                                        small=True, progress=False))


# --------------------------------------------------------------------------- window mix, bf16, device (issue 11 part 5)


def test_frames_mix_absent_is_the_single_length_run(ckpt, image_cache, tmp_path):
    """No --frames-mix and --frames-mix set to --frames are the same run, step for step."""
    from safetensors.torch import load_file

    runs = {}
    for tag, extra in (("default", []), ("mix3", ["--frames-mix", "3"])):
        out = tmp_path / tag
        assert train_main(["forward", "--data", str(image_cache.path), "--out", str(out), "--vae", str(ckpt), "--small",
                           "--frames", "3", "--batch", "2", "--steps", "3", "--log-every", "1", "--no-progress",
                           *extra]) == 0
        runs[tag] = ([r["loss"] for r in _log_rows(out / "forward.log.csv")], load_file(str(out / "forward.safetensors")))
    assert runs["default"][0] == runs["mix3"][0] and len(runs["default"][0]) == 3
    for k, v in runs["default"][1].items():
        assert torch.equal(v, runs["mix3"][1][k]), k


def test_window_mix_keeps_the_frames_per_step():
    from diffren.runtime.errors import DiffrenError
    from diffren.train.train_denoiser import WindowMix, parse_frames_mix

    assert parse_frames_mix(None, 8) == [(8, 1.0)]
    assert parse_frames_mix("1:1, 8:3", 8) == [(1, 0.25), (8, 0.75)]
    for bad in ("0,8", "a", "1:-1", "4:0"):
        with pytest.raises(DiffrenError, match="--frames-mix"):
            parse_frames_mix(bad, 8)
    m = WindowMix("1,2,4,8", batch=2, frames=8, seed=0)
    draws = [m.at(s) for s in range(400)]
    assert draws == [WindowMix("1,2,4,8", 2, 8, 0).at(s) for s in range(400)]  # a function of (seed, step)
    assert {f for f, _ in draws} == {1, 2, 4, 8} and all(f * b == 16 for f, b in draws)
    assert abs(np.mean([f == 1 for f, _ in draws]) - 0.25) < 0.08
    assert WindowMix("3", 5, 3, 0).at(7) == (3, 5) and WindowMix(None, 5, 3, 0).at(7) == (3, 5)
    assert WindowMix("3", 2, 8, 0).at(0) == (3, 5)  # round(16 / 3)


def test_frames_mix_bf16_run_and_device_check(ckpt, image_cache, tmp_path, capsys):
    """Mixed windows (1, 2 and 4 frames of the 4-frame clips) under bf16 autocast: finite
    losses, fp32 checkpoints that record both; --device cuda without CUDA is one clear error."""
    from safetensors.torch import load_file

    out = tmp_path / "mix"
    base = ["--data", str(image_cache.path), "--out", str(out), "--vae", str(ckpt), "--small", "--batch", "2",
            "--frames", "4", "--log-every", "1", "--no-progress"]
    assert train_main(["inverse", *base, "--steps", "4", "--frames-mix", "1,2:2,4", "--precision", "bf16"]) == 0
    rows = _log_rows(out / "inverse.log.csv")
    assert len(rows) == 4 and all(math.isfinite(float(r["loss"])) for r in rows)
    ex = json.loads((out / "inverse.json").read_text())["extra"]
    assert ex["precision"] == "bf16" and ex["frames_mix"] == [[1, 0.25], [2, 0.5], [4, 0.25]]
    assert all(v.dtype == torch.float32 for v in load_file(str(out / "inverse.safetensors")).values())
    if not torch.cuda.is_available():
        capsys.readouterr()
        assert train_main(["inverse", *base, "--steps", "5", "--device", "cuda"]) == 1
        assert "--device cuda: torch.cuda is unavailable" in capsys.readouterr().err
