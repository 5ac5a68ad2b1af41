"""The pipeline's parts on their own (runtime/windows.py, denoiser.py, codec.py, decoders.py,
decompose.py, render.py): each is usable without a Renderer, and assembling them by hand
gives the Renderer's bytes."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.models.codec import LatentCodec
from diffren.runtime.models.gbuffer_decoders import JointGBufferDecoder, PerBufferDecoder, make_gbuffer_decoder
from diffren.runtime.models.frame_decoders import VAEFrameDecoder
from diffren.runtime.pipelines.decompose import Decompose
from diffren.runtime.diffusion.denoiser import Denoiser, Sampling, stream_seed
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.pipelines.renderer import Renderer
from diffren.runtime.pipelines.render import EnvEncoder, Render
from diffren.runtime.timing import StageTimer
from diffren.runtime.diffusion.windows import temporal_windows, window_weights

F, H, W = 3, 40, 24  # neither 40 nor 24 is a multiple of the bundle's padding


@pytest.fixture(scope="module")
def bundle(bundle_dir, ort_cache_dir):
    return load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir)


def _rgb(seed=0, f=F):
    return (np.random.default_rng(seed).random((f, H, W, 3)) * 4).astype(np.float32)


def _gbuffers(seed=2, f=F):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(f, H, W, 3))
    return {"albedo": rng.random((f, H, W, 3)).astype(np.float32),
            "normal": (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32),
            "depth": (rng.random((f, H, W, 1)) + 1).astype(np.float32)}


def _env(seed=1):
    return (np.random.default_rng(seed).random((16, 32, 3)) * 5).astype(np.float32)


def test_denoiser_and_sampling_by_hand_match_decompose(bundle):
    """Codec → Denoiser on inverse_unet → Sampling.sample → per-buffer VAE decode, written out
    by hand, is the Renderer's decomposition of one buffer as decoded (``refine="none"``), byte for byte."""
    r = Renderer(bundle, gbuffer_decoder="per-buffer")
    rgb = _rgb()
    want = r.decompose(rgb, ["albedo"], steps=3, sampler="euler", seed=5, refine="none", temporal="off")

    codec = LatentCodec(bundle, r.vae, batch=8)
    cond, pads = codec.encode_rgb(rgb)  # [1, F, 4, h, w]
    k = GBUFFERS.index("albedo")
    denoise = Denoiser(bundle, "inverse_unet", {"cond": cond, "domain": np.asarray([k], np.int64)}, F,
                       window=r.window, overlap=r.overlap)
    sampling = Sampling(bundle, r.window, r.overlap)
    lat = sampling.sample(denoise, cond.shape, 3, "euler", [stream_seed(5, 0, k)])
    got = PerBufferDecoder(codec).decode({"albedo": lat[0]}, pads, (F, H, W))["albedo"]
    assert got.tobytes() == want["albedo"].tobytes()
    # a Denoiser is a pure function of (x, σ)
    x = np.random.default_rng(0).standard_normal(cond.shape).astype(np.float32)
    assert denoise(x, 2.0).tobytes() == denoise(x, 2.0).tobytes()


def test_denoiser_blends_windows_with_their_weights(bundle):
    """Over several windows, F_θ is the per-frame weighted sum of the windows' raw outputs."""
    frames = 7
    codec = LatentCodec(bundle, batch=4)
    cond, _ = codec.encode_rgb(_rgb(3, frames))
    feeds = {"cond": cond, "domain": np.asarray([0], np.int64)}
    d = Denoiser(bundle, "inverse_unet", feeds, frames, window=4, overlap=2)
    assert d.windows == temporal_windows(frames, 4, 2) and len(d.windows) > 1
    x = np.random.default_rng(1).standard_normal(cond.shape).astype(np.float32)
    sigma = 1.5
    from diffren.runtime.diffusion.edm import precondition

    c_skip, c_out, c_in, c_noise = precondition(sigma)
    x_in = (c_in * x.astype(np.float64)).astype(np.float32)
    F_x = np.zeros(x.shape)
    for (s, e), w in zip(d.windows, window_weights(d.windows)):
        F_x[:, s:e] += w[None, :, None, None, None] * d.raw(x_in, c_noise, s, e)
    np.testing.assert_array_equal(d(x, sigma), c_skip * x.astype(np.float64) + c_out * F_x)


def test_codec_streams_like_one_batch_call(bundle):
    codec = LatentCodec(bundle, batch=3)
    imgs = np.random.default_rng(4).uniform(-1, 1, (7, 32, 32, 3)).astype(np.float32)
    whole = codec.encode_images(imgs)
    streamed = codec.encode_stream([imgs[:2], imgs[2:3], imgs[3:7]])
    assert streamed.tobytes() == whole.tobytes()
    assert codec.decode_latents(whole).shape == (7, 32, 32, 3)
    with pytest.raises(DiffrenError, match="multiples"):
        codec.encode_images(imgs[:, :30])


def test_decompose_stage_takes_any_gbuffer_decoder(bundle):
    """A G-buffer decoder is any object with ``joint`` and ``decode``; a joint one gets every
    sampled latent at once and the stage's full-resolution inputs (the guide)."""
    timer = StageTimer()
    codec = LatentCodec(bundle, batch=8, timer=timer)
    sampling = Sampling(bundle, 8, 4)
    per = PerBufferDecoder(codec)
    seen = {}

    class Recording:
        joint, name = True, "recording"

        def decode(self, lats, pads, size, alpha_out=None, guide=None):
            seen.update(names=sorted(lats), guide=guide)
            return {b: per.decode({b: lat}, pads, size, alpha_out)[b] for b, lat in lats.items()}

    rgb = _rgb(6)
    stage = Decompose(bundle, codec, sampling, Recording(), timer=timer)
    out = stage(rgb, ["depth", "albedo"], steps=2, seed=1)
    assert seen["names"] == ["albedo", "depth"] and seen["guide"]["rgb"] is not None
    np.testing.assert_array_equal(seen["guide"]["rgb"], rgb)
    ref = Renderer(bundle, gbuffer_decoder="per-buffer").decompose(rgb, ["depth", "albedo"], steps=2, seed=1)
    for b in ("albedo", "depth"):
        assert out[b].tobytes() == ref[b].tobytes()
    assert [s for s, _ in timer.records][:2] == ["encode rgb", "albedo+depth: sampling"]


def test_render_stage_conditions_and_frame_decoder(bundle):
    """Render on its own = Renderer.render; an extra condition's feeds reach the graph, and the
    frame decoder sees the full-resolution G-buffers."""
    gb, env = _gbuffers(), _env()
    r = Renderer(bundle)
    want = r.render(gb, env, None, None, steps=2, seed=3)

    codec = LatentCodec(bundle, r.vae, batch=8)
    sampling = Sampling(bundle, r.window, r.overlap)
    stage = Render(bundle, codec, sampling, EnvEncoder(bundle, codec, sampling), VAEFrameDecoder(codec))
    assert stage(gb, env, steps=2, seed=3).tobytes() == want.tobytes()

    seen = {}

    class Hints:  # a condition part (e.g. shading hints); feeding nothing keeps the graph's inputs
        def feeds(self, guide, pads, size):
            seen["hint"] = (sorted(guide["gbuffers"]), pads, size)
            return {}

    class Decoder(VAEFrameDecoder):
        def decode(self, lat, pads, size, guide=None):
            seen["decoder"] = guide["gbuffers"]["albedo"].shape
            return super().decode(lat, pads, size, guide)

    stage = Render(bundle, codec, sampling, decoder=Decoder(codec), conditions=[Hints()])
    assert stage(gb, env, steps=2, seed=3).tobytes() == want.tobytes()
    assert seen["hint"][0] == ["albedo", "depth", "normal"] and seen["hint"][2] == (F, H, W)
    assert seen["decoder"] == (F, H, W, 3)


def test_renderer_parts_follow_its_settings(bundle):
    """The façade's settings live in its parts (one source of truth)."""
    r = Renderer(bundle, batch=2, window=4, overlap=1, buffer_batch=2, gbuffer_decoder="per-buffer")
    assert (r.codec.batch, r.sampling.window, r.sampling.overlap, r.decomposer.buffer_batch) == (2, 4, 1, 2)
    r.batch, r.window, r.overlap, r.buffer_batch = 3, 6, 2, 1
    assert (r.codec.batch, r.sampling.window, r.sampling.overlap, r.decomposer.buffer_batch) == (3, 6, 2, 1)
    assert r.vae_encoder_graph == r.codec.encoder_graph and r.vae_decoder_graph == r.codec.decoder_graph
    assert r.gbuffer_decoder == "per-buffer" and isinstance(r.decomposer.decoder, PerBufferDecoder)
    if bundle.has_graph("gbuffer_decoder"):
        r.gbuffer_decoder = "joint"
        assert isinstance(r.decomposer.decoder, JointGBufferDecoder) and r.decomposer.decoder.batch == 3
    r.decompose(_rgb(), ["albedo"], steps=1)
    assert r.timings and r.timings is r.decomposer.timer.records is r.forward.timer.records
    r.reset_timings()
    assert r.timings == []
    with pytest.raises(DiffrenError, match="gbuffer_decoder must be"):
        make_gbuffer_decoder(r.codec, "both")
