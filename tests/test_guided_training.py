"""The guided decoders' training side end to end on tiny data: cache the deployed paths'
latents (train/train_guided_decoder.py, train/train_guided_gbuffer.py), train a few steps,
export the checkpoints into a bundle that the runtime then uses by default."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("torch")

from diffren.runtime.io.formats import GBUFFERS  # noqa: E402
from test_precision import make_full_clip  # noqa: E402


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    d = tmp_path_factory.mktemp("gsplit")
    for i in range(3):
        make_full_clip(d / f"clip_{i:05d}", seed=10 + i, frames=2, height=32, width=32)
    return d


def test_cache_train_export_and_run(split, guided_bundles, tmp_path):
    from diffren.export import export_bundle
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.io.formats import read_clip
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.train import train_guided_decoder as TGD
    from diffren.train import train_guided_gbuffer as TGG

    bundle = guided_bundles["random"]
    info = TGD.build_cache(split, bundle, tmp_path / "gc", steps=1, extra_steps=2, extra_every=2, show_progress=False)
    assert info["exposure_reference"] == 0.5 and info["new"] == 3
    z = np.load(tmp_path / "gc" / "clip_00000.npz")
    assert z["latent"].shape == (2, 4, 4, 4) and z["guide"].shape[-1] == 22 and "latent_extra" in z.files
    again = TGD.build_cache(split, bundle, tmp_path / "gc", steps=1, show_progress=False)
    assert again["new"] == 0  # resumable: nothing redone

    # two shards fill one cache with what one process makes; hint qualities cycle over the clips
    from diffren.runtime.shading.hints import HintQuality

    qs = [HintQuality(2, 3), HintQuality(4, 5)]
    kw = dict(steps=1, extra_steps=0, show_progress=False, hint_qualities=qs)
    a = TGD.build_cache(split, bundle, tmp_path / "gq", shard=(1, 2), **kw)
    assert a["new"] == 1 and sorted(p.name for p in (tmp_path / "gq").glob("clip_*.npz")) == ["clip_00001.npz"]
    b = TGD.build_cache(split, bundle, tmp_path / "gq", shard=(0, 2), **kw)
    assert b["new"] == 2 and b["hint_qualities"] == ["2x3", "4x5"]
    one = TGD.build_cache(split, bundle, tmp_path / "gq1", **kw)
    for k in range(3):
        za, zb = np.load(tmp_path / "gq" / f"clip_{k:05d}.npz"), np.load(tmp_path / "gq1" / f"clip_{k:05d}.npz")
        assert (int(za["hint_lights"]), int(za["hint_steps"])) == (qs[k % 2].lights, qs[k % 2].steps)
        assert np.array_equal(za["guide"], zb["guide"]) and np.array_equal(za["latent"], zb["latent"])
    assert one["new"] == 3

    g_info = TGG.build_cache(split, bundle, tmp_path / "ggc", show_progress=False)
    assert g_info["rgb_exposure_reference"] == 0.25
    zg = np.load(tmp_path / "ggc" / "clip_00000.npz")
    assert zg["latents"].shape == (2, 25, 4, 4) and zg["target"].shape == (2, 32, 32, 9)

    ckpt = tmp_path / "ckpt"
    r1 = TGD.train_guided_decoder(TGD.GuidedDecoderTrainArgs(cache=str(tmp_path / "gc"), out=str(ckpt), steps=3,
                                                             small=True, crop=16, batch=2, progress=False))
    r2 = TGG.train_guided_gbuffer_decoder(TGG.GuidedGBufferTrainArgs(cache=str(tmp_path / "ggc"), out=str(ckpt),
                                                                     steps=3, small=True, crop=16, batch=2,
                                                                     progress=False))
    assert r1["step"] == 3 and r2["step"] == 3 and "composite" in r1["eval"] and "joint" in r2["eval"]
    # resume: more steps continue from the saved state
    r3 = TGD.train_guided_decoder(TGD.GuidedDecoderTrainArgs(cache=str(tmp_path / "gc"), out=str(ckpt), steps=4,
                                                             small=True, crop=16, batch=2, progress=False))
    assert r3["step"] == 4
    extra = json.loads((ckpt / "guided_decoder.json").read_text())["extra"]
    assert extra["exposure_reference"] == 0.5 and extra["step"] == 4
    # fine-tune: --init starts from a checkpoint's weights (the start's report equals it)
    import torch

    from diffren.train.checkpoint import load_checkpoint

    r4 = TGD.train_guided_decoder(TGD.GuidedDecoderTrainArgs(cache=str(tmp_path / "gc"), out=str(tmp_path / "ft"), steps=1,
                                                             init=str(ckpt), lr=0.0, warmup=1, crop=16, batch=2,
                                                             ema=0.0, progress=False))
    assert r4["step"] == 1 and r4["eval"] == r3["eval"]
    m0, m1 = load_checkpoint(ckpt, "guided_decoder")[0], load_checkpoint(tmp_path / "ft", "guided_decoder")[0]
    assert all(torch.equal(p, q) for p, q in zip(m0.parameters(), m1.parameters()))

    # a bundle with the new decoders: the tiny checkpoints they were cached with + these two
    base = tmp_path / "base"
    import diffren.export as export

    export.make_tiny_checkpoints(base, 3, with_det=True, with_tiny_vae=True, with_gbuffer_decoder=True)
    for n in ("guided_decoder", "guided_gbuffer_decoder"):
        for ext in (".json", ".safetensors"):
            shutil.copy(ckpt / f"{n}{ext}", base / f"{n}{ext}")
    manifest = export_bundle(base, tmp_path / "bundle", verify=False, log=lambda *a, **k: None)  # parity: guided_bundles
    assert manifest["exposure_reference"] == 0.5 and manifest["rgb_exposure_reference"] == 0.25
    r = Renderer(load_bundle(tmp_path / "bundle", threads=1))
    assert r.frame_decoder == "guided" and r.gbuffer_decoder == "guided"
    clip = read_clip(split / "clip_00000")
    gb = {b: clip.buffers[b] for b in (*GBUFFERS, "alpha")}
    out = r.render(gb, clip.env, clip.cameras, clip.env_to_world, steps=1)
    est = r.decompose(clip.buffers["rgb"], GBUFFERS, det=True)
    assert np.all(np.isfinite(out)) and all(np.all(np.isfinite(v)) for v in est.values())


def test_grow_latent_blocks_is_the_identity():
    """Blocks appended at H/8 start as the identity: the grown decoder gives the same output, and
    the new blocks get gradients (they are not dead)."""
    import torch

    from diffren.train.guided_decoder import GuidedDecoder, gbuffer_config, grow_latent_blocks

    torch.manual_seed(0)
    m = GuidedDecoder(gbuffer_config(widths=(4, 4, 8, 8), latent_blocks=1))
    for p in m.parameters():  # a trained-looking decoder: no zero weights anywhere
        torch.nn.init.normal_(p, std=0.2)
    g = grow_latent_blocks(m, 3)
    assert len(g.mid) == 3 and g.config.latent_blocks == 3
    lat, guide = torch.randn(2, 25, 2, 2), torch.rand(2, 15, 16, 16) * 2 - 1
    torch.testing.assert_close(g(lat, guide), m(lat, guide), rtol=0, atol=0)
    g(lat, guide).sum().backward()
    assert g.mid[2].b.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        grow_latent_blocks(g, 2)


def test_subcell_shift_crops_move_latent_guide_and_target_together(tmp_path):
    """A crop at a sub-cell offset: its guide and target start at that pixel, and its latent is the
    latent of content moved by that fraction of a cell. Content linear in x and y makes each
    resampled latent cell equal to the mean of the guide's pixels under it, for every offset."""
    from diffren.train.train_guided_decoder import CacheSampler, subcell_shift

    d, h, w, F = 8, 6, 7, 2
    yy, xx = np.mgrid[0:h * d, 0:w * d].astype(np.float64)
    img = (0.01 * xx + 0.02 * yy)  # full resolution, linear
    cells = img.reshape(h, d, w, d).mean((1, 3))  # the latent: cell means on the grid
    lat = np.repeat(np.stack([cells, -cells])[None], F, 0).astype(np.float32)  # [F, 2, h, w]
    # channels: the linear content, and each pixel's own x and y (exact in fp16)
    guide = np.repeat(np.stack([img, xx, yy], -1)[None], F, 0).astype(np.float16)
    np.savez(tmp_path / "clip_00000.npz", latent=lat, guide=guide, target=guide)

    shifted = subcell_shift(lat[0], 0.25, 0.5)
    np.testing.assert_allclose(shifted[0], img[2:2 + (h - 1) * d, 4:4 + (w - 1) * d]
                               .reshape(h - 1, d, w - 1, d).mean((1, 3)), atol=1e-5)
    np.testing.assert_allclose(subcell_shift(lat[0], 0.0, 0.0), lat[0, :, :-1, :-1])

    rng = np.random.default_rng(3)
    for share, expect_offgrid in ((0.0, False), (1.0, True)):
        s = CacheSampler([tmp_path / "clip_00000.npz"], shift=share)
        L, G, T = s.sample(16, rng, 32)
        assert L.shape == (16, 2, 4, 4) and G.shape == (16, 3, 32, 32)
        torch = pytest.importorskip("torch")
        assert torch.equal(G, T)
        # each latent cell is the mean of the guide pixels under it (to fp16 rounding of the guide)
        means = G[:, 0].reshape(16, 4, d, 4, d).mean((2, 4))
        torch.testing.assert_close(L[:, 0], means, atol=2e-3, rtol=0)
        # a crop's origin pixel (x0, y0): off the latent grid when either is not a multiple of d
        x0, y0 = G[:, 1, 0, 0].numpy().astype(int), G[:, 2, 0, 0].numpy().astype(int)
        assert np.any((x0 % d != 0) | (y0 % d != 0)) == expect_offgrid
    with pytest.raises(Exception):
        CacheSampler([tmp_path / "clip_00000.npz"], shift=1.5)


def test_a_replaced_guided_decoder_stays_out_of_int8(guided_bundles, tmp_path):
    """export/add_graph.py replacing the forward guided decoder (as a fine-tune ships) records that it has
    no int8 variant by design, as export does: ``--precision int8`` runs it as stored, without a note."""
    from diffren.export.add_graph import add_graph
    from diffren.export.precision import INT8_EXCLUDED
    from diffren.runtime.models.bundle import load_bundle

    src = guided_bundles["random"]
    ckpt = src.parent / "ckpt"
    manifest = add_graph(src, ckpt, "guided_decoder", tmp_path / "b", log=lambda *a: None)
    assert manifest["graphs"]["guided_decoder"]["int8_excluded"] == INT8_EXCLUDED["guided_decoder"]
    b = load_bundle(tmp_path / "b", precision="int8")
    assert not any("graph 'guided_decoder'" in n for n in b.notes)
