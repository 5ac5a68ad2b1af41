"""The G-buffer decoder: the five buffers decoded in one pass (train/tiny_vae.py GBufferDecoder,
runtime/contract.py ``gbuffer_decoder``): layout, export, the runtime's use, training."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from diffren.runtime.contract import FORWARD_COND_CHANNELS, GBUFFER_DECODER_CHANNELS, LATENT_CHANNELS
from diffren.runtime.encodings import gbuffer_decode, pack_gbuffer_latents
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS

torch = pytest.importorskip("torch")

from diffren.export.bundle import export_bundle, make_tiny_checkpoints  # noqa: E402
from diffren.runtime.models.bundle import load_bundle  # noqa: E402
from diffren.runtime.pipelines.renderer import Renderer  # noqa: E402


def test_pack_layout_is_the_forward_condition():
    rng = np.random.default_rng(0)
    lat = {b: rng.standard_normal((3, LATENT_CHANNELS, 2, 5)).astype(np.float32) for b in ("normal", "metallic")}
    p = pack_gbuffer_latents(lat)
    assert p.shape == (3, FORWARD_COND_CHANNELS, 2, 5)
    C = LATENT_CHANNELS
    for k, b in enumerate(GBUFFERS):
        block, mask = p[:, k * (C + 1):k * (C + 1) + C], p[:, k * (C + 1) + C]
        if b in lat:
            np.testing.assert_array_equal(block, lat[b])
            assert np.all(mask == 1)
        else:
            assert not block.any() and not mask.any()
    keep = np.ones((3, len(GBUFFERS)), np.float32)
    keep[1, GBUFFERS.index("normal")] = 0
    q = pack_gbuffer_latents(lat, keep)
    k = GBUFFERS.index("normal")
    assert not q[1, k * (C + 1):(k + 1) * (C + 1)].any() and q[0, k * (C + 1) + C].all()
    with pytest.raises(ValueError):
        pack_gbuffer_latents({"rgb": lat["normal"]})


def test_model_shapes_and_clamp():
    from diffren.train.tiny_vae import GBufferDecoder, GBufferDecoderConfig

    dec = GBufferDecoder(GBufferDecoderConfig(channels=(8, 8, 8), blocks=(1, 1, 1))).eval()
    x = torch.randn(2, FORWARD_COND_CHANNELS, 3, 5)
    y = dec(x)
    assert y.shape == (2, sum(GBUFFER_DECODER_CHANNELS.values()), 24, 40)
    # latents beyond the clamp saturate; mask channels are passed through unclamped
    big = x.clone()
    big[:, 0] = 1e6
    huge = x.clone()
    huge[:, 0] = 1e9
    assert torch.allclose(dec(big), dec(huge))
    m = x.clone()
    m[:, LATENT_CHANNELS] = 50.0
    assert not torch.allclose(dec(m), dec(x.clone().index_fill_(1, torch.tensor([LATENT_CHANNELS]), 4.0)))
    with pytest.raises(ValueError, match="expects"):
        dec(torch.randn(2, 20, 3, 5))


@pytest.fixture(scope="module")
def joint_bundle(tmp_path_factory):
    base = tmp_path_factory.mktemp("gbdec")
    ckpt = make_tiny_checkpoints(base / "ckpt", seed=4, with_det=True, with_tiny_vae=True, with_gbuffer_decoder=True)
    out = base / "bundle"
    m = export_bundle(ckpt, out, verify=True, log=lambda *a, **k: None)
    assert m["export_parity"]["gbuffer_decoder"]["rel_err"] <= 1e-4
    return ckpt, out


def _rgb(F=3, H=40, W=24, seed=0):
    return (np.random.default_rng(seed).random((F, H, W, 3)) * 2).astype(np.float32)


def test_default_choice_and_errors(joint_bundle, bundle_dir):
    _, path = joint_bundle
    b = load_bundle(path)
    assert Renderer(b).gbuffer_decoder == "joint"
    assert Renderer(b, vae="full").gbuffer_decoder == "per-buffer"  # the quality setting stays per buffer
    assert Renderer(b, vae="full", gbuffer_decoder="joint").gbuffer_decoder == "joint"
    plain = load_bundle(bundle_dir)  # the shared tiny bundle has no gbuffer_decoder
    assert Renderer(plain).gbuffer_decoder == "per-buffer"
    with pytest.raises(DiffrenError, match="no gbuffer_decoder graph"):
        Renderer(plain, gbuffer_decoder="joint")
    with pytest.raises(DiffrenError, match="gbuffer_decoder must be one of"):
        Renderer(b, gbuffer_decoder="both")


def test_runtime_joint_decode_matches_torch(joint_bundle):
    """The runtime's joint decode of given latents = the torch model on the same packing,
    then gbuffer_decode; one graph run per VAE batch, no VAE decoder run."""
    from diffren.train.checkpoint import load_checkpoint

    ckpt, path = joint_bundle
    dec = load_checkpoint(ckpt, "gbuffer_decoder")[0].eval()
    r = Renderer(load_bundle(path), batch=2)
    rng = np.random.default_rng(1)
    F, h, w = 3, 5, 3
    lats = {b: rng.standard_normal((F, LATENT_CHANNELS, h, w)).astype(np.float32) for b in ("albedo", "depth", "metallic")}
    pads = (0, 0, 0, 0)
    out = r._decode_joint(lats, pads, (F, 8 * h, 8 * w), None)
    with torch.no_grad():
        ref = dec(torch.from_numpy(pack_gbuffer_latents(lats))).numpy().transpose(0, 2, 3, 1)
    offs = np.cumsum([0] + [GBUFFER_DECODER_CHANNELS[b] for b in GBUFFERS])
    for b in lats:
        k = GBUFFERS.index(b)
        want = gbuffer_decode(b, ref[..., offs[k]:offs[k + 1]])
        np.testing.assert_allclose(out[b], want, atol=2e-5)
    assert [name for name, _ in r.timings] == ["albedo+depth+metallic: joint decode"]


def test_decompose_joint_runs_one_decode_for_all_buffers(joint_bundle):
    _, path = joint_bundle
    b = load_bundle(path)
    rgb = _rgb()
    joint, per = Renderer(b), Renderer(b, gbuffer_decoder="per-buffer")
    a = joint.decompose(rgb, GBUFFERS, det=True)
    c = per.decompose(rgb, GBUFFERS, det=True)
    assert set(a) == set(c) == set(GBUFFERS) | {"alpha"}
    for k in GBUFFERS:
        assert a[k].shape == c[k].shape and np.isfinite(a[k]).all()
    stages = [name for name, _ in joint.timings]
    assert any("joint decode" in s for s in stages) and not any("vae decode" in s for s in stages)
    assert sum("vae decode" in s for s, _ in per.timings) == len(GBUFFERS)
    # the coverage is estimated from the joint decoder's normal as from the VAE's
    n = np.linalg.norm(a["normal"], axis=-1, keepdims=True)
    assert np.all((n > 0.5) == (a["alpha"] > 0.5))
    # same request, same bytes; a buffer subset decodes only that subset
    again = Renderer(b).decompose(rgb, GBUFFERS, det=True)
    assert all(np.array_equal(a[k], again[k]) for k in a)
    sub = Renderer(b).decompose(rgb, ["roughness"], det=True, alpha=a["alpha"])
    assert set(sub) == {"roughness", "alpha"}


def test_cli_flag_and_provenance(joint_bundle, tmp_path):
    from diffren.runtime.cli import main
    from diffren.runtime.io.formats import Camera, Clip, read_clip, write_clip

    _, path = joint_bundle
    clip = tmp_path / "clip"
    F = 2
    write_clip(clip, Clip({"rgb": _rgb(F)}, [Camera(40.0, np.eye(4)) for _ in range(F)]))
    for choice in ("joint", "per-buffer"):
        out = tmp_path / f"out_{choice}"
        assert main(["decompose", str(clip), "--out", str(out), "--bundle", str(path), "--quality", "fast",
                     "--gbuffer-decoder", choice]) == 0
        meta = read_clip(out).meta
        assert meta["diffren"]["gbuffer_decoder"] == choice


def test_trainer_checkpoints_resumes_and_reports(tmp_path):
    """`train gbuffer-decoder`: trains in the VAE's latent space, resumes, reports PSNR per
    buffer (joint, alone, the tiny VAE's decoder), and the loss falls."""
    import csv

    from tests.test_train import make_clip
    from diffren.runtime.io.formats import write_clip
    from diffren.train import data as D
    from diffren.train.cli import main as train_main

    data = tmp_path / "data"
    for i in range(2):
        write_clip(data / f"clip_{i:05d}", make_clip(i))
    cache = D.build_image_cache(data, tmp_path / "cache", progress=False)
    ck = tmp_path / "ckpt"
    make_tiny_checkpoints(ck, seed=0, with_tiny_vae=True)
    args = ["gbuffer-decoder", "--data", str(cache.path), "--out", str(ck), "--small", "--batch", "4", "--crop", "16",
            "--log-every", "1", "--no-progress", "--lr", "3e-3", "--eval-frames", "1"]
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert train_main(args + ["--steps", "40", "--ckpt-every", "20"]) == 0
        meta = json.loads((ck / "gbuffer_decoder.json").read_text())
        assert meta["class"] == "GBufferDecoder" and meta["extra"]["step"] == 40
        assert meta["extra"]["latent_id"] == D.vae_identity(ck)
        ev = json.loads((ck / "gbuffer_decoder.eval.json").read_text())["psnr"]
        assert set(ev) == set(GBUFFERS)
        assert all(math.isfinite(v[k]) for v in ev.values() for k in ("joint", "alone", "tiny"))
        with open(ck / "gbuffer_decoder.log.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        first = np.mean([float(r["loss"]) for r in rows[:5]])
        last = np.mean([float(r["loss"]) for r in rows[-5:]])
        assert last < first, (first, last)
        assert train_main(args + ["--steps", "42"]) == 0  # resume
        with open(ck / "gbuffer_decoder.log.csv", newline="") as f:
            assert [int(r["step"]) for r in csv.DictReader(f)] == list(range(1, 43))
        # the checkpoint exports with the others into a bundle
        m = export_bundle(ck, tmp_path / "bundle", verify=True, log=lambda *a, **k: None)
        assert "gbuffer_decoder" in m["graphs"]
    finally:
        torch.set_num_threads(n)


def test_int8_variant_is_calibrated_on_its_own_inputs(joint_bundle, tmp_path):
    """make_variants records the G-buffer decoder's real inputs (the det. model's latents through
    a joint decomposition) and writes its int8 variant; the int8 bundle decomposes through it."""
    import shutil

    from diffren.export.precision import make_variants
    from diffren.runtime.io.formats import write_clip
    from tests.test_train import make_clip

    _, path = joint_bundle
    b = tmp_path / "bundle"
    shutil.copytree(path, b)
    clip = write_clip(tmp_path / "clip", make_clip(0, frames=2))
    m = make_variants(b, ["int8"], [clip], calib_steps=2, log=lambda *a: None)
    v = m["graphs"]["gbuffer_decoder"]["variants"]["int8"]
    assert v["calibration"]["recorded_runs"] >= 1 and np.isfinite(v["max_abs_err_vs_fp32"])
    r = Renderer(load_bundle(b, precision="int8"))
    assert r.bundle.graph_precision("gbuffer_decoder") == "int8"
    out = r.decompose(_rgb(2, 32, 32), GBUFFERS, det=True)
    assert all(np.isfinite(out[k]).all() for k in GBUFFERS)
