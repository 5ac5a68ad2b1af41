"""Numerical stability at the extremes (DESIGN §5: every output is finite), on the tiny bundle.

HDR env maps with a huge dynamic range, all black, one hot texel; 1 and 1000 sampling
steps; one frame; frame sizes that are not multiples of the graphs' 32; and the memory
guard that refuses oversized frames before any work.
"""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.pipelines.renderer import MAX_FRAME_PIXELS, Renderer


@pytest.fixture(scope="module")
def renderer(bundle_dir, ort_cache_dir):
    return Renderer(load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir))


def _gbuffers(F=2, H=32, W=32, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(F, H, W, 3))
    return {"albedo": rng.random((F, H, W, 3)).astype(np.float32),
            "normal": (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32),
            "depth": (rng.random((F, H, W, 1)) + 1).astype(np.float32),
            "roughness": rng.random((F, H, W, 1)).astype(np.float32)}


def _envs():
    rng = np.random.default_rng(3)
    median_one = rng.random((16, 32, 3)).astype(np.float32) * 0.5 + 0.75  # median ≈ 1
    huge = median_one.copy()
    huge[2, 5] = 1e6  # peak / median = 1e6 (a sun)
    hot = np.zeros((16, 32, 3), np.float32)
    hot[8, 16] = 1e6  # a single hot texel in a black map
    return {"peak/median 1e6": huge, "all black": np.zeros((16, 32, 3), np.float32), "single hot texel": hot,
            "uniform 1e6": np.full((8, 16, 3), 1e6, np.float32)}


@pytest.mark.parametrize("name", list(_envs()))
def test_render_finite_under_extreme_envs(renderer, name):
    env = _envs()[name]
    if name == "peak/median 1e6":
        assert env.max() / np.median(env) >= 1e6 * 0.99
    rgb = renderer.render(_gbuffers(), env, None, None, steps=3, seed=0)
    assert rgb.shape == (2, 32, 32, 3) and np.all(np.isfinite(rgb)) and rgb.min() >= 0


def test_decompose_finite_for_extreme_radiance(renderer):
    rgb = np.zeros((2, 32, 32, 3), np.float32)
    rgb[0] = 1e6  # blown out
    rgb[1, :, :16] = 1e-12  # nearly black
    out = renderer.decompose(rgb, GBUFFERS, steps=2, seed=0)
    assert all(np.all(np.isfinite(v)) for v in out.values())


@pytest.mark.parametrize("sampler", ["euler", "heun", "dpmpp_2m"])
def test_one_step(renderer, sampler):
    out = renderer.decompose(np.ones((1, 32, 32, 3), np.float32), ["albedo", "depth"], steps=1, sampler=sampler)
    assert all(np.all(np.isfinite(v)) for v in out.values())
    rgb = renderer.render(_gbuffers(1), _envs()["peak/median 1e6"], None, None, steps=1, sampler=sampler)
    assert np.all(np.isfinite(rgb))


def test_thousand_steps_on_a_tiny_frame(renderer):
    """1000 Karras steps down to σ_min = 0.002 (c_noise = ln σ / 4 ≈ −1.55, c_skip → 1)."""
    b = renderer.bundle
    b.reset_stats()
    out = renderer.decompose(np.full((1, 8, 8, 3), 0.5, np.float32), ["roughness"], steps=1000, sampler="dpmpp_2m")
    assert b.stats["inverse_unet"].runs == 1000
    assert out["roughness"].shape == (1, 8, 8, 1) and np.all(np.isfinite(out["roughness"]))
    assert np.all((out["roughness"] >= 0) & (out["roughness"] <= 1))


def test_one_frame_everything(renderer):
    rgb = (np.random.default_rng(0).random((1, 32, 32, 3)) * 2).astype(np.float32)
    relit, gb = renderer.relight(rgb, _envs()["single hot texel"], steps=2, seed=1)
    assert relit.shape == (1, 32, 32, 3) and np.all(np.isfinite(relit))
    assert set(gb) == set(GBUFFERS) | {"alpha"}
    det = renderer.decompose(rgb, ["normal"], det=True)
    assert np.all(np.isfinite(det["normal"]))


def test_odd_frame_size_padded_and_cropped(renderer):
    """37×53 frames: padded to 64×64 for the graphs, cropped back to 37×53."""
    b = renderer.bundle
    b.reset_stats()
    rgb = (np.random.default_rng(1).random((3, 37, 53, 3)) * 3).astype(np.float32)
    out = renderer.decompose(rgb, ["albedo", "normal"], steps=2, seed=0)
    assert out["albedo"].shape == (3, 37, 53, 3) and out["alpha"].shape == (3, 37, 53, 1)
    assert b.stats[renderer.vae_encoder_graph].shapes[0]["image"][-2:] == (64, 64)
    assert b.stats["inverse_unet"].shapes[0]["x"][-2:] == (8, 8)
    relit = renderer.render(out, _envs()["peak/median 1e6"], None, None, steps=2)
    assert relit.shape == (3, 37, 53, 3) and np.all(np.isfinite(relit))


# --------------------------------------------------------------------------- memory guard


def test_memory_guard_refuses_huge_frames_before_any_work(renderer):
    b = renderer.bundle
    b.reset_stats()
    side = int(MAX_FRAME_PIXELS ** 0.5)
    big = np.broadcast_to(np.float32(0.5), (1, side + 8, side, 3))  # no memory behind it
    with pytest.raises(DiffrenError, match=r"2056x2048|2048x2056|Mpixel") as e:
        renderer.decompose(big, ["albedo"], steps=1)
    assert "limit" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(DiffrenError, match="Mpixel"):
        renderer.render({"albedo": np.broadcast_to(np.float32(0.5), (1, side + 8, side, 3))}, np.ones((8, 16, 3)),
                        steps=1)
    assert sum(s.runs for s in b.stats.values()) == 0


def test_memory_guard_budget(bundle_dir):
    """A budget-based refusal: 64 frames of 1024×1024 under a 1 GiB budget."""
    r = Renderer(load_bundle(bundle_dir, threads=1), memory_budget=1 << 30)
    need = r.working_set_bytes(64, 1024, 1024)
    assert need > 1 << 30 and r.working_set_bytes(8, 128, 128) < 1 << 30
    with pytest.raises(DiffrenError, match="GiB, over the memory budget"):
        r.decompose(np.broadcast_to(np.float32(1.0), (64, 1024, 1024, 3)), ["albedo"], steps=1)
    assert sum(s.runs for s in r.bundle.stats.values()) == 0
    r.check_size(8, 128, 128)  # a training-size clip passes
