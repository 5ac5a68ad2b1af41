"""The material head (runtime/materials.py, train/material_head.py): its inputs, its start at the estimate,
its video context, ONNX parity, padding, and its place in decompose (default with the det. model only)."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.encodings import srgb_decode, srgb_encode
from diffren.runtime.errors import DiffrenError
from diffren.runtime.models.materials import (HEAD_BUFFERS, HEAD_OUTPUTS, HEAD_READS, MATERIAL_HEAD_CHANNELS, MULTIPLE, head_inputs, input_channel, pad_to)


def _estimate(rng, F=3, H=40, W=24) -> dict:
    n = rng.normal(size=(F, H, W, 3))
    return {"albedo": rng.random((F, H, W, 3)).astype(np.float32),
            "normal": (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32),
            "depth": (1 + rng.random((F, H, W, 1))).astype(np.float32),
            "roughness": rng.random((F, H, W, 1)).astype(np.float32),
            "metallic": rng.random((F, H, W, 1)).astype(np.float32)}


def test_head_inputs_layout_and_range():
    rng = np.random.default_rng(0)
    est = _estimate(rng)
    rgb = (rng.random((3, 40, 24, 3)) * 1e4).astype(np.float32)  # far past the encodings' knee
    x = head_inputs(rgb, np.ones((3, 40, 24, 1), np.float32), est)
    assert x.shape == (3, MATERIAL_HEAD_CHANNELS, 40, 24) and x.dtype == np.float32
    assert np.all(np.isfinite(x)) and x.min() >= -1.0 - 1e-6 and x.max() <= 1.0 + 1e-6
    for b in ("roughness", "metallic"):  # the channels the head adds its residual to hold the estimate's 2x − 1
        np.testing.assert_allclose((x[:, input_channel(b)] + 1) / 2, est[b][..., 0], atol=1e-6)
    a0 = input_channel("albedo")  # the albedo's as its sRGB code
    np.testing.assert_allclose((x[:, a0:a0 + 3] + 1) / 2, srgb_encode(est["albedo"]).transpose(0, 3, 1, 2), atol=1e-6)
    np.testing.assert_allclose(x[:, input_channel("normal"):input_channel("normal") + 3],
                               est["normal"].transpose(0, 3, 1, 2), atol=1e-6)
    assert input_channel(HEAD_READS[-1][0]) + HEAD_READS[-1][1] == MATERIAL_HEAD_CHANNELS


def test_head_inputs_need_the_whole_estimate():
    rng = np.random.default_rng(1)
    est = _estimate(rng)
    del est["albedo"]
    with pytest.raises(DiffrenError, match="albedo"):
        head_inputs(np.ones((3, 40, 24, 3), np.float32), None, est)


def test_pad_to_multiple():
    x = np.arange(2 * 1 * 37 * 53, dtype=np.float32).reshape(2, 1, 37, 53)
    y, (H, W) = pad_to(x)
    assert (H, W) == (37, 53) and y.shape[-2] % MULTIPLE == 0 and y.shape[-1] % MULTIPLE == 0
    np.testing.assert_array_equal(y[..., :37, :53], x)
    np.testing.assert_array_equal(y[..., 40, :53], x[..., 36, :])  # edge-padded


torch = pytest.importorskip("torch")


def _torch_head(seed=0, randomise=True):
    from diffren.train.material_head import MaterialHead, small_config

    head = MaterialHead(small_config())
    if randomise:
        from diffren.export.bundle import randomize_

        randomize_(head, torch.Generator().manual_seed(seed))
    return head.eval()


def test_untrained_head_returns_the_estimate():
    """Zero-initialised last layer (and context): the head's output is the estimate."""
    head = _torch_head(randomise=False)
    rng = np.random.default_rng(2)
    x = head_inputs(rng.random((4, 32, 64, 3)).astype(np.float32), None, _estimate(rng, 4, 32, 64))
    with torch.no_grad():
        y = head(torch.from_numpy(x)[None])[0].numpy()
    est = np.concatenate([(x[:, input_channel(b):input_channel(b) + c] + 1) / 2 for b, c in HEAD_OUTPUTS], 1)
    assert y.shape == (4, 5, 32, 64)
    np.testing.assert_allclose(y, est, atol=1e-6)


def test_context_reads_the_other_frames():
    """The pooled context: changing frame 2 changes frame 0's output; with one frame the head still runs."""
    head = _torch_head(3)
    rng = np.random.default_rng(3)
    x = torch.from_numpy(head_inputs(rng.random((3, 32, 32, 3)).astype(np.float32), None, _estimate(rng, 3, 32, 32)))
    with torch.no_grad():
        y = head(x[None])[0]
        x2 = x.clone()
        x2[2] = -x2[2]
        y2 = head(x2[None])[0]
        one = head(x[:1][None])[0]
    assert float((y[0] - y2[0]).abs().max()) > 1e-4
    assert one.shape == (1, 5, 32, 32) and torch.isfinite(one).all()
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0  # the graph clips to the range


def test_batch_of_clips_is_clips_alone():
    """Clips in one batch do not see each other (the pooling is per clip)."""
    head = _torch_head(4)
    rng = np.random.default_rng(4)
    xs = [torch.from_numpy(head_inputs(rng.random((2, 32, 32, 3)).astype(np.float32), None, _estimate(rng, 2, 32, 32)))
          for _ in range(2)]
    with torch.no_grad():
        both = head(torch.stack(xs))
        alone = [head(x[None])[0] for x in xs]
    for k in range(2):
        np.testing.assert_allclose(both[k].numpy(), alone[k].numpy(), atol=1e-5)


def _renderer(bundle):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    return Renderer(load_bundle(bundle))


def test_graph_matches_torch_at_odd_sizes(head_bundle):
    """The runtime's head (padding to MULTIPLE, the ONNX graph, cropping) against the torch checkpoint."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.models.materials import MaterialHead
    from diffren.train.checkpoint import load_checkpoint

    bundle = load_bundle(head_bundle)
    model, _, _ = load_checkpoint(head_bundle.parent / "ckpt", "material_head")
    rng = np.random.default_rng(5)
    est = _estimate(rng, 3, 37, 53)
    rgb = (rng.random((3, 37, 53, 3)) * 2).astype(np.float32)
    got = MaterialHead(bundle)(est, rgb, None)
    xp, _ = pad_to(head_inputs(rgb, None, est))
    with torch.no_grad():
        ref = model.eval()(torch.from_numpy(xp)[None])[0, :, :, :37, :53].numpy()
    np.testing.assert_allclose(got["albedo"], srgb_decode(ref[:, 0:3].transpose(0, 2, 3, 1)), atol=1e-5)
    for j, b in ((3, "roughness"), (4, "metallic")):
        assert got[b].shape == (3, 37, 53, 1)
        np.testing.assert_allclose(got[b][..., 0], ref[:, j], atol=1e-5)
    for b in ("normal", "depth"):
        assert got[b] is est[b]  # the head changes albedo, roughness and metallic only


def test_decompose_uses_the_head_with_the_det_model_only(head_bundle):
    rng = np.random.default_rng(6)
    rgb = (rng.random((2, 40, 24, 3)) * 2).astype(np.float32)
    with_head = _renderer(head_bundle)
    kw = dict(det=True, refine="none", static_scene="off")
    on = with_head.decompose(rgb, **kw)
    assert with_head.decomposer.head_ran
    off = with_head.decompose(rgb, materials="none", **kw)
    assert not with_head.decomposer.head_ran
    for b in ("normal", "depth"):
        np.testing.assert_array_equal(on[b], off[b])
    assert max(float(np.abs(on[b] - off[b]).max()) for b in HEAD_BUFFERS) > 1e-3
    with_head.decompose(rgb, steps=2, refine="none", static_scene="off")  # sampled model: auto leaves it out
    assert not with_head.decomposer.head_ran
    with_head.decompose(rgb, steps=2, refine="none", static_scene="off", materials="head")
    assert with_head.decomposer.head_ran


def test_head_mode_refusals(head_bundle, bundle_dir):
    rgb = np.ones((2, 40, 24, 3), np.float32)
    without = _renderer(bundle_dir)  # no head in the bundle: auto runs without it, head is refused
    without.decompose(rgb, det=True)
    assert not without.decomposer.head_ran
    with pytest.raises(DiffrenError, match="no material head"):
        without.decompose(rgb, det=True, materials="head")
    r = _renderer(head_bundle)
    with pytest.raises(DiffrenError, match="every buffer"):
        r.decompose(rgb, ["roughness", "metallic"], det=True, materials="head")
    with pytest.raises(DiffrenError, match="materials must be"):
        r.decompose(rgb, det=True, materials="yes")
    r.decompose(rgb, ["roughness", "metallic"], det=True)  # auto: a partial decomposition runs without it
    assert not r.decomposer.head_ran
    r.decompose(rgb, det=True, constants={"metallic": 0.0})  # a declared constant still wins
    out = r.decompose(rgb, det=True, constants={"metallic": 0.0})
    assert float(np.abs(out["metallic"]).max()) == 0.0


def test_head_keeps_exposure_invariance(head_bundle):
    """The head reads the exposure-normalised frames: decompose(k·V) = decompose(V) with it too."""
    rng = np.random.default_rng(8)
    rgb = (rng.random((2, 40, 24, 3)) * 2).astype(np.float32)
    r = _renderer(head_bundle)
    ref = r.decompose(rgb, det=True)
    for k in (1 / 64, 64.0):
        got = r.decompose(rgb * np.float32(k), det=True)
        for b in HEAD_BUFFERS:
            np.testing.assert_allclose(got[b], ref[b], atol=2e-4)


def test_trainer_learns_and_resumes(tmp_path, head_bundle, bundle_dir):
    """material-cache on tiny clips, a few steps of material-head, resume to more steps; the report
    gives the estimate's and the head's RMSE."""
    from conftest import make_clip

    from diffren.train.train_material_head import MaterialHeadTrainArgs, build_cache, train_material_head

    from diffren.runtime.io.formats import read_clip, write_clip

    data = tmp_path / "clips"
    for k in range(3):  # random clips with true roughness 0.3 and metallic 0.9 everywhere
        c = read_clip(make_clip(data / f"clip_{k:05d}", seed=k, alpha=True, height=32, width=32))
        c.buffers["roughness"] = np.full(c.buffers["depth"].shape, 0.3, np.float32)
        c.buffers["metallic"] = np.full(c.buffers["depth"].shape, 0.9, np.float32)
        write_clip(data / f"clip_{k:05d}", c)
    info = build_cache(data, bundle_dir, tmp_path / "cache", show_progress=False)
    assert info["new"] == 3
    a = MaterialHeadTrainArgs(cache=str(tmp_path / "cache"), out=str(tmp_path / "ckpt"), steps=40, small=True,
                              lr=3e-3, holdout=1, ckpt_every=20, progress=False, warmup=5)
    r1 = train_material_head(a)
    ev = r1["eval"]
    for b in ("roughness", "metallic"):  # constant targets: the head must get closer than the random estimate
        assert ev[f"{b}_head_rmse"] < ev[f"{b}_estimate_rmse"]
    assert np.isfinite(ev["albedo_head_psnr"]) and np.isfinite(ev["albedo_estimate_psnr"])
    a.steps = 50
    r2 = train_material_head(a)
    assert r2["step"] == 50
    assert (tmp_path / "ckpt" / "material_head.eval.json").is_file()
