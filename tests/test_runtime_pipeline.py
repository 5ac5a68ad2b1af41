"""The array API (runtime/pipeline.py): encode-once, only-what-is-asked, seeds, padding, finiteness."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffren.runtime import contract
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.encodings import rotation_y
from diffren.runtime.errors import BundleError, DiffrenError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.pipelines.renderer import Renderer
from diffren.runtime.diffusion.windows import crop_frames, pad_frames
from diffren.runtime.diffusion.denoiser import stream_seed
from conftest import _handmade_bundle

ROOT = Path(__file__).resolve().parents[1]
F, H, W = 2, 40, 24  # neither 40 nor 24 is a multiple of 32


@pytest.fixture(scope="module")
def shared_bundle(bundle_dir, ort_cache_dir):
    return load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir)


@pytest.fixture
def renderer(shared_bundle):
    shared_bundle.reset_stats()  # sessions are shared across the module's tests, counts are not
    return Renderer(shared_bundle)


def _rgb(seed=0, f=F, h=H, w=W):
    return (np.random.default_rng(seed).random((f, h, w, 3)) * 4).astype(np.float32)


def _env(seed=1):
    return (np.random.default_rng(seed).random((16, 32, 3)) * 5).astype(np.float32)


def _domains(bundle, graph="inverse_unet"):
    return bundle.stats[graph].runs


# --------------------------------------------------------------------------- decompose


def test_decompose_computes_only_requested_buffers(renderer):
    b = renderer.bundle
    out = renderer.decompose(_rgb(), ["depth", "normal"], steps=4, sampler="euler", seed=3)
    assert set(out) == {"depth", "normal", "alpha"}  # alpha estimated from the normal
    assert b.stats["inverse_unet"].items == 2 * 4  # Euler: one evaluation per step, two buffers
    assert b.stats["inverse_unet"].runs == 4  # the two buffers sampled as one batch
    assert {s["domain"] for s in b.stats["inverse_unet"].shapes} == {(2,)}
    assert b.stats[renderer.vae_encoder_graph].runs == 1  # the RGB latent, once for both buffers
    assert b.stats[renderer.vae_decoder_graph].runs == 2  # one decode per buffer
    assert out["depth"].shape == (F, H, W, 1) and out["normal"].shape == (F, H, W, 3)


@pytest.mark.parametrize("vae, graphs", [("tiny", ("vae_encoder_tiny", "vae_decoder_tiny")),
                                         ("tiny-decoder", ("vae_encoder", "vae_decoder_tiny"))])
def test_tiny_vae_choices_run_their_graphs(shared_bundle, vae, graphs):
    """--vae tiny / tiny-decoder: the same pipeline through the tiny graphs only, same shapes,
    finite; the result differs from the full VAE's (other weights) but is as deterministic."""
    if not shared_bundle.has_graph("vae_decoder_tiny"):
        pytest.skip("hand-built bundle (no training extras): no tiny VAE graphs")
    rgb, env = _rgb(), _env()
    shared_bundle.reset_stats()
    r = Renderer(shared_bundle, vae=vae)
    out = r.relight(rgb, env, None, None, steps=2, seed=1)[0]
    enc, dec = graphs
    other = {"vae_encoder", "vae_decoder", "vae_encoder_tiny", "vae_decoder_tiny"} - {enc, dec}
    assert shared_bundle.stats[enc].runs > 0 and shared_bundle.stats[dec].runs > 0
    assert all(shared_bundle.stats[g].runs == 0 for g in other if g in shared_bundle.stats)
    assert out.shape == (F, H, W, 3) and np.all(np.isfinite(out))
    full = Renderer(shared_bundle, vae="full").relight(rgb, env, None, None, steps=2, seed=1)[0]
    assert not np.allclose(out, full)
    assert np.array_equal(out, Renderer(shared_bundle, vae=vae).relight(rgb, env, None, None, steps=2, seed=1)[0])


def test_default_vae_is_tiny_when_the_bundle_has_it(shared_bundle, tmp_path):
    if shared_bundle.has_graph("vae_decoder_tiny"):
        assert Renderer(shared_bundle).vae == "tiny"
    assert Renderer(load_bundle(_handmade_bundle(tmp_path / "plain"), threads=1)).vae == "full"


def test_tiny_vae_missing_or_unknown_is_one_clear_error(tmp_path):
    b = load_bundle(_handmade_bundle(tmp_path / "plain"), threads=1)
    with pytest.raises(DiffrenError, match="vae_encoder_tiny / vae_decoder_tiny.*--vae tiny"):
        Renderer(b, vae="tiny")
    with pytest.raises(DiffrenError, match="vae must be one of"):
        Renderer(b, vae="small")


def test_rgb_latent_encoded_once_across_steps_and_buffers(renderer):
    b = renderer.bundle
    renderer.decompose(_rgb(), GBUFFERS, steps=4, sampler="heun", seed=0)
    assert b.stats[renderer.vae_encoder_graph].runs == 1
    assert b.stats["inverse_unet"].items == len(GBUFFERS) * (2 * 4 - 1)  # Heun: 2 evals/step, Euler last
    conds = {s["cond"] for s in b.stats["inverse_unet"].shapes}
    assert len(conds) == 1


def test_buffer_result_independent_of_other_buffers(renderer):
    """A buffer's result is the one it gets alone: exactly with ``buffer_batch=1``, up to the
    graph's float rounding across batch sizes when the buffers are sampled as one batch. As decoded
    (``refine="none"``): the edge refinement weighs pixels by the coverage, which is estimated only
    when the normal is asked for."""
    rgb = _rgb()
    alone = renderer.decompose(rgb, ["roughness"], steps=3, seed=5, refine="none")["roughness"]
    full = renderer.decompose(rgb, GBUFFERS, steps=3, seed=5, refine="none")
    one_by_one = Renderer(renderer.bundle, buffer_batch=1).decompose(rgb, GBUFFERS, steps=3, seed=5, refine="none")
    # coverage differs (estimated from the normal only in the second run): compare where covered
    covered = full["alpha"][..., 0] > 0
    np.testing.assert_array_equal(alone[covered], one_by_one["roughness"][covered])
    np.testing.assert_allclose(full["roughness"], one_by_one["roughness"], rtol=0, atol=1e-5)
    for b in GBUFFERS:
        np.testing.assert_allclose(full[b], one_by_one[b], rtol=0, atol=1e-5, err_msg=b)


def test_buffer_batch_bounds_the_denoiser_batch(renderer):
    b = renderer.bundle
    b.reset_stats()
    Renderer(b, buffer_batch=2).decompose(_rgb(), GBUFFERS, steps=2, seed=0)
    assert [s["x"][0] for s in b.stats["inverse_unet"].shapes] == [2, 2, 2, 2, 1, 1]
    r1, r5 = Renderer(b, buffer_batch=1), Renderer(b)
    assert r5.working_set_bytes(8, 128, 128) > r1.working_set_bytes(8, 128, 128)


def test_seeds_reproducible(renderer):
    rgb = _rgb()
    a = renderer.decompose(rgb, ["albedo", "depth"], steps=3, seed=11)
    b = renderer.decompose(rgb, ["albedo", "depth"], steps=3, seed=11)
    c = renderer.decompose(rgb, ["albedo", "depth"], steps=3, seed=12)
    for k in a:
        assert a[k].tobytes() == b[k].tobytes()
    assert a["albedo"].tobytes() != c["albedo"].tobytes()
    env = _env()
    r1 = renderer.render(a, env, None, None, steps=3, seed=11)
    r2 = renderer.render(b, env, None, None, steps=3, seed=11)
    r3 = renderer.render(b, env, None, None, steps=3, seed=12)
    assert r1.tobytes() == r2.tobytes() and r1.tobytes() != r3.tobytes()
    assert stream_seed(11, 0, 1) != stream_seed(11, 0, 2) != stream_seed(11, 1)


def test_det_one_step(bundle_dir):
    bundle = load_bundle(bundle_dir, threads=1)
    if not bundle.has_graph("inverse_unet_det"):
        pytest.skip("bundle has no deterministic model")
    r = Renderer(bundle)
    a = r.decompose(_rgb(), ["albedo", "metallic"], seed=1, det=True)
    b = r.decompose(_rgb(), ["albedo", "metallic"], seed=2, det=True)
    assert bundle.stats["inverse_unet_det"].items == 4 and bundle.stats["inverse_unet"].runs == 0
    assert bundle.stats["inverse_unet_det"].runs == 2  # both buffers in one call
    assert a["albedo"].tobytes() == b["albedo"].tobytes()  # no noise: seed-independent


def test_det_noise_input_follows_the_manifest(shared_bundle):
    import copy

    from diffren.runtime.models.bundle import Bundle

    if not shared_bundle.has_graph("inverse_unet_det"):
        pytest.skip("bundle has no deterministic model")
    m = copy.deepcopy(shared_bundle.manifest)
    m.setdefault("training", {}).setdefault("inverse_det", {})["det_input"] = "noise"
    r = Renderer(Bundle(shared_bundle.path, m, threads=1))
    assert r.det_input == "noise"
    a = r.decompose(_rgb(), ["albedo"], seed=1, det=True)["albedo"]
    b = r.decompose(_rgb(), ["albedo"], seed=2, det=True)["albedo"]
    assert a.tobytes() != b.tobytes()


def test_given_alpha_is_applied(renderer):
    alpha = np.zeros((F, H, W, 1), np.float32)
    alpha[:, 5:30, 3:20] = 1.0
    alpha[:, 30, 3:20] = 0.5
    out = renderer.decompose(_rgb(), ["normal", "depth", "albedo"], steps=2, alpha=alpha)
    assert np.array_equal(out["alpha"], alpha)
    bg = alpha[..., 0] == 0
    assert np.all(out["normal"][bg] == 0) and np.all(out["depth"][bg] == 0) and np.all(out["albedo"][bg] == 0)
    z = out["depth"][..., 0][alpha[..., 0] == 1]
    assert z.min() >= 1.0 and z.max() <= 2.0  # relative depth
    n = np.linalg.norm(out["normal"], axis=-1)
    np.testing.assert_allclose(n[alpha[..., 0] == 0.5], 0.5, atol=1e-5)  # premultiplied by coverage


def test_constant_buffers_are_premultiplied_by_fractional_coverage(renderer):
    """DESIGN §3.2: at 0 < A < 1 every buffer is premultiplied by A, constants included
    (roughness 0.25 at A = 0.5 reads 0.125; it read 0.25)."""
    alpha = np.ones((F, H, W, 1), np.float32)
    alpha[:, :6] = 0.0
    alpha[:, 10:14] = 0.5
    alpha[:, 20, :7] = 0.25
    consts = {"roughness": 0.25, "albedo": (0.8, 0.4, 0.2), "metallic": 1.0}
    out = renderer.decompose(_rgb(), ["normal"], steps=1, alpha=alpha, constants=consts)
    for b, v in consts.items():
        want = np.float32(v) * alpha  # [F, H, W, 1] × [C] → [F, H, W, C]
        np.testing.assert_array_equal(out[b], want, err_msg=b)
    assert out["roughness"][0, 11, 0, 0] == np.float32(0.125)


def test_every_decoded_buffer_is_premultiplied_by_the_given_coverage(renderer):
    """Decoded albedo / roughness / metallic (surface values) × A where 0 < A < 1, like normal
    and depth; where A ∈ {0, 1} the values are the network's, untouched (as decoded: the edge
    refinement, which weighs pixels by the coverage, is off here)."""
    rgb = _rgb()
    full = np.ones((F, H, W, 1), np.float32)
    alpha = full.copy()
    alpha[:, :4] = 0.0
    alpha[:, 10:14] = 0.5
    a = renderer.decompose(rgb, GBUFFERS, steps=2, seed=1, alpha=full, refine="none")
    b = renderer.decompose(rgb, GBUFFERS, steps=2, seed=1, alpha=alpha, refine="none")
    part, one = alpha[..., 0] == 0.5, alpha[..., 0] == 1
    for k in GBUFFERS:
        np.testing.assert_array_equal(b[k][part], a[k][part] * np.float32(0.5), err_msg=k)
        np.testing.assert_array_equal(b[k][one], a[k][one], err_msg=k)
        assert np.all(b[k][alpha[..., 0] == 0] == 0), k


# --------------------------------------------------------------------------- render


def test_render_encodes_once_per_clip(renderer):
    """G-buffer latents, env encodings and env features are computed once, whatever the steps."""
    b = renderer.bundle
    gb = {"albedo": np.full((F, H, W, 3), 0.5, np.float32), "roughness": np.full((F, H, W, 1), 0.3, np.float32)}
    counts = {}
    for steps in (1, 4):
        b.reset_stats()
        rgb = renderer.render(gb, _env(), None, rotation_y(0.3), steps=steps, sampler="euler", seed=0)
        assert rgb.shape == (F, H, W, 3) and np.all(np.isfinite(rgb))
        enc, dec = renderer.vae_encoder_graph, renderer.vae_decoder_graph
        counts[steps] = {g: b.stats[g].runs for g in (enc, "env_encoder", "forward_unet", dec)}
    assert counts[4]["forward_unet"] == 4 and counts[1]["forward_unet"] == 1
    for g in (enc, "env_encoder", dec):
        assert counts[1][g] == counts[4][g], g
    assert counts[4]["env_encoder"] == 1
    # 2 buffers × F frames, then one static view × 3 encodings: ceil(4/8) + ceil(3/8) VAE runs
    assert counts[4][enc] == 2


def test_env_encodings_once_per_distinct_view(renderer):
    b = renderer.bundle
    env = _env()
    renderer.encode_env(env, 32, 32, None, None, frames=4)  # static camera, static light
    assert b.stats[renderer.vae_encoder_graph].shapes[-1]["image"][0] == 3  # one view × (ldr, log, dir)
    rots = np.stack([rotation_y(0.4 * f) for f in range(4)])
    before = len(b.stats[renderer.vae_encoder_graph].shapes)
    feats = renderer.encode_env(env, 32, 32, None, rots, frames=4)  # rotating light, fixed camera
    # ldr and log follow the light (4 of each), dir the camera (one): 9 images, not 4 × 3
    assert sum(s["image"][0] for s in b.stats[renderer.vae_encoder_graph].shapes[before:]) == 9
    assert len(feats) == b.env_levels and feats[0].shape[:2] == (1, 4)
    cams = np.stack([np.eye(4)] * 4)
    cams[:, :3, :3] = rots  # a turning camera under a fixed light: 2 + 4 images
    before = len(b.stats[renderer.vae_encoder_graph].shapes)
    moving = renderer.encode_env(env, 32, 32, cams, None, frames=4)
    assert sum(s["image"][0] for s in b.stats[renderer.vae_encoder_graph].shapes[before:]) == 6
    # shared encodings change nothing: each frame alone gives the same features
    for f in range(4):
        alone = renderer.encode_env(env, 32, 32, cams[f:f + 1], None, frames=1)
        for lvl, got in zip(alone, moving):
            np.testing.assert_allclose(got[:, f:f + 1], lvl, atol=1e-5)
        alone = renderer.encode_env(env, 32, 32, None, rots[f], frames=1)
        for lvl, got in zip(alone, feats):
            np.testing.assert_allclose(got[:, f:f + 1], lvl, atol=1e-5)


def test_repeated_gbuffer_frames_encoded_once(renderer):
    """A frame equal to the one before it (a constant buffer; a fixed camera) is not encoded again,
    and the condition is the one of encoding every frame alone."""
    b = renderer.bundle
    rng = np.random.default_rng(7)
    n = rng.normal(size=(4, H, W, 3)).astype(np.float32)
    gb = {"normal": n / np.linalg.norm(n, axis=-1, keepdims=True),
          "metallic": np.zeros((4, H, W, 1), np.float32),  # no metal: one image for 4 frames
          "roughness": np.repeat(rng.random((1, H, W, 1)).astype(np.float32), 4, axis=0)}
    before = len(b.stats[renderer.vae_encoder_graph].shapes)
    cond, _, _ = renderer.encode_gbuffers(gb)
    assert sum(s["image"][0] for s in b.stats[renderer.vae_encoder_graph].shapes[before:]) == 4 + 1 + 1
    for f in range(4):
        alone, _, _ = renderer.encode_gbuffers({k: v[f:f + 1] for k, v in gb.items()})
        np.testing.assert_allclose(cond[:, f:f + 1], alone, atol=1e-5)


def test_missing_gbuffers_fed_as_zero_latent_and_mask(renderer):
    gb = {"normal": np.tile(np.array([0, 0, 1], np.float32), (F, H, W, 1)),
          "depth": np.full((F, H, W, 1), 2.0, np.float32)}
    cond, pads, shape = renderer.encode_gbuffers(gb)
    C = contract.LATENT_CHANNELS
    assert cond.shape[2] == contract.FORWARD_COND_CHANNELS and shape == (F, H, W)
    for k, name in enumerate(GBUFFERS):
        lat, mask = cond[0, :, k * (C + 1):k * (C + 1) + C], cond[0, :, k * (C + 1) + C]
        if name in gb:
            assert np.all(mask == 1) and np.any(lat != 0)
        else:
            assert np.all(mask == 0) and np.all(lat == 0)
    with pytest.raises(DiffrenError, match="at least one G-buffer"):
        renderer.encode_gbuffers({})


def test_relight_is_decompose_then_render(renderer):
    rgb, env = _rgb(), _env()
    relit, gb = renderer.relight(rgb, env, None, None, steps=2, seed=4)
    ref = renderer.render(renderer.decompose(rgb, GBUFFERS, 2, seed=4), env, None, None, 2, seed=4)
    assert relit.tobytes() == ref.tobytes() and set(gb) == set(GBUFFERS) | {"alpha"}


# --------------------------------------------------------------------------- padding, finiteness


@pytest.mark.parametrize("h, w", [(40, 24), (32, 32), (8, 72), (33, 1)])
def test_pad_crop_round_trip(h, w):
    x = np.random.default_rng(0).random((2, h, w, 3)).astype(np.float32)
    p, pads = pad_frames(x, 32)
    assert p.shape[1] % 32 == 0 and p.shape[2] % 32 == 0
    assert np.array_equal(crop_frames(p, pads), x)


def test_padding_reaches_the_graph_multiple(renderer):
    """Frames of 40×24 are padded to multiples of 8·2^(levels−1) for the graphs and cropped back."""
    b = renderer.bundle
    m = b.pad_multiple
    assert m == 8 * 2 ** (b.env_levels - 1)
    out = renderer.decompose(_rgb(), ["albedo"], steps=1)
    assert out["albedo"].shape == (F, H, W, 3)
    assert b.stats[renderer.vae_encoder_graph].shapes[0]["image"][-2:] == (-(-H // m) * m, -(-W // m) * m)
    hh, ww = b.stats["inverse_unet"].shapes[0]["x"][-2:]
    assert (hh * 8) % m == 0 and (ww * 8) % m == 0
    gb = {"albedo": out["albedo"]}
    rgb = renderer.render(gb, _env(), None, None, steps=1)
    assert rgb.shape == (F, H, W, 3)


def test_padding_needed_by_a_strict_unet(tmp_path):
    """With hand-built graphs that, like a UNet without internal padding, need latents divisible by
    2^(levels−1): unpadded latents fail in onnxruntime, the padded pipeline runs."""
    r = Renderer(load_bundle(_handmade_bundle(tmp_path / "strict"), threads=1))
    x = np.zeros((1, F, 4, H // 8, W // 8), np.float32)
    with pytest.raises(BundleError, match="inverse_unet"):
        r.bundle.run("inverse_unet", {"x": x, "c_noise": np.zeros(1, np.float32), "cond": x,
                                      "domain": np.zeros(1, np.int64)})
    out = r.relight(_rgb(), _env(), None, None, steps=1)[0]
    assert out.shape == (F, H, W, 3) and np.all(np.isfinite(out))


def test_nonfinite_model_output_is_an_error(tmp_path):
    r = Renderer(load_bundle(_handmade_bundle(tmp_path / "nan", nan_decoder=True), threads=1))
    with pytest.raises(DiffrenError, match="NaN/Inf"):
        r.decompose(_rgb(), ["albedo"], steps=1)


def test_bad_inputs(renderer):
    rgb = _rgb()
    rgb[0, 3, 4, 1] = np.nan
    with pytest.raises(DiffrenError, match="NaN"):
        renderer.decompose(rgb, ["albedo"], steps=1)
    with pytest.raises(DiffrenError, match="unknown G-buffer"):
        renderer.decompose(_rgb(), ["specular"], steps=1)
    with pytest.raises(DiffrenError, match="sampler"):
        renderer.decompose(_rgb(), ["albedo"], steps=1, sampler="ddim")
    with pytest.raises(DiffrenError, match="shape"):
        renderer.decompose(_rgb()[0], ["albedo"], steps=1)


# --------------------------------------------------------------------------- import hygiene


def test_runtime_never_imports_torch_or_mitsuba():
    """… nor OpenVINO unless --engine asks for it (a default bundle load included)."""
    code = ("import diffren.runtime.cli, diffren.runtime.pipelines.renderer, diffren.runtime.models.bundle, "
            "diffren.runtime.outputs.preview, diffren, sys; "
            "diffren.runtime.models.bundle.load_bundle(); "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'mitsuba', 'drjit', 'openvino')); "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


# --------------------------------------------------------------------------- Heun with churn


def test_heun_churn_is_seeded_and_stochastic(shared_bundle):
    """S_churn > 0: fresh noise every step, from the seed (same seed ⇒ same bytes; another seed
    or churn 0 ⇒ another result); a buffer's churn noise is its own (batch-independent)."""
    rgb = _rgb()
    r = Renderer(shared_bundle, churn=10.0)
    a = r.decompose(rgb, ["albedo", "depth"], steps=4, sampler="heun", seed=3)
    b = r.decompose(rgb, ["albedo", "depth"], steps=4, sampler="heun", seed=3)
    c = r.decompose(rgb, ["albedo", "depth"], steps=4, sampler="heun", seed=4)
    plain = Renderer(shared_bundle).decompose(rgb, ["albedo", "depth"], steps=4, sampler="heun", seed=3)
    assert a["albedo"].tobytes() == b["albedo"].tobytes()
    assert not np.array_equal(a["albedo"], c["albedo"]) and not np.array_equal(a["albedo"], plain["albedo"])
    one = Renderer(shared_bundle, churn=10.0, buffer_batch=1).decompose(rgb, ["albedo", "depth"], steps=4,
                                                                         sampler="heun", seed=3)
    np.testing.assert_allclose(a["depth"], one["depth"], rtol=0, atol=1e-5)
    out = r.render(a, _env(), None, None, steps=3, sampler="heun", seed=1)
    assert np.all(np.isfinite(out))


def test_churn_needs_heun_and_a_valid_value(shared_bundle):
    with pytest.raises(DiffrenError, match="heun sampler only"):
        Renderer(shared_bundle, churn=1.0).decompose(_rgb(), ["albedo"], steps=2, sampler="euler")
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(DiffrenError, match="churn must be"):
            Renderer(shared_bundle, churn=bad)


def test_stacked_rng_draws_per_item():
    from diffren.runtime.diffusion.edm import StackedRNG

    gens = lambda: [np.random.Generator(np.random.PCG64(s)) for s in (1, 2)]  # noqa: E731
    both = StackedRNG(gens()).standard_normal((2, 3, 4))
    alone = np.random.Generator(np.random.PCG64(2)).standard_normal((1, 3, 4))
    np.testing.assert_array_equal(both[1:], alone)
    with pytest.raises(ValueError, match="batch 3"):
        StackedRNG(gens()).standard_normal((3, 4))
