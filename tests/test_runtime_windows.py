"""Model only what a scene requires (DESIGN §5): temporal windows for long clips, constant buffers.

Windows: F > window frames are covered by full windows sharing ``overlap`` frames, whose
F_θ are blended with linear ramps at every network evaluation (runtime/pipeline.py).
Measured here on the tiny (random-weight) bundle: the seam at window hand-overs, the
network runs (linear in F), and peak memory of 8 vs 64 frames in fresh processes.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.pipelines.renderer import Renderer
from diffren.runtime.pipelines.decompose import parse_constants
from diffren.runtime.diffusion.windows import temporal_windows, window_weights

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def bundle(bundle_dir, ort_cache_dir):
    return load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir)


def _ramp_video(frames, h=32, w=48, seed=0):
    """A smoothly brightening static scene: consecutive frames differ a little, evenly."""
    base = np.random.default_rng(seed).random((h, w, 3)).astype(np.float32) * 2
    return np.stack([base * (0.5 + f / frames) for f in range(frames)]).astype(np.float32)


# --------------------------------------------------------------------------- window layout


@pytest.mark.parametrize("F, window, overlap", [(1, 8, 4), (8, 8, 4), (9, 8, 4), (22, 8, 2), (64, 8, 4),
                                                (64, 8, 0), (30, 8, 7), (5, 1, 0)])
def test_windows_cover_the_clip_and_weights_sum_to_one(F, window, overlap):
    wins = temporal_windows(F, window, overlap)
    assert wins[0][0] == 0 and wins[-1][1] == F
    assert all(e - s == min(window, F) for s, e in wins)  # always full windows
    for (s, e), (s2, _) in zip(wins, wins[1:]):
        assert s < s2 < e + 1 and e - s2 >= overlap  # no gap, at least the requested overlap
    total = np.zeros(F)
    for (s, e), w in zip(wins, window_weights(wins)):
        assert np.all(w > 0) and np.all(w <= 1)
        total[s:e] += w
    np.testing.assert_allclose(total, 1.0, atol=1e-12)
    n_expected = 1 if F <= window else -(-(F - window) // (window - overlap)) + 1
    assert len(wins) == n_expected  # linear in F


@pytest.mark.parametrize("window, overlap", [(0, 0), (8, 8), (8, -1)])
def test_bad_window_settings_refused(bundle, window, overlap):
    with pytest.raises(DiffrenError, match="window|overlap"):
        Renderer(bundle, window=window, overlap=overlap)


def test_defaults_come_from_the_manifest(bundle):
    r = Renderer(bundle)
    assert r.window == bundle.manifest["train_frames"] == 8 and r.overlap == 4


def test_network_sees_windows_only_and_runs_grow_linearly(bundle):
    """Each UNet run gets ≤ window frames; runs = steps × windows; env encoder per window too."""
    r = Renderer(bundle, window=8, overlap=4)
    for F in (8, 20):
        bundle.reset_stats()
        rgb = _ramp_video(F, 32, 32)
        gb = r.decompose(rgb, ["albedo"], steps=3, seed=0)
        env = np.random.default_rng(1).random((8, 16, 3)).astype(np.float32)
        out = r.render(gb, env, None, None, steps=2, seed=0)
        assert out.shape == (F, 32, 32, 3) and np.all(np.isfinite(out))
        n_win = len(temporal_windows(F, 8, 4))
        assert bundle.stats["inverse_unet"].runs == 3 * n_win
        assert bundle.stats["forward_unet"].runs == 2 * n_win
        for g in ("inverse_unet", "forward_unet", "env_encoder"):
            assert max(s[k][1] for s in bundle.stats[g].shapes for k in s if len(s[k]) == 5) <= 8, g


def test_one_window_clip_is_unchanged_by_window_settings(bundle):
    rgb = _ramp_video(6)
    a = Renderer(bundle, window=8, overlap=4).decompose(rgb, ["depth"], steps=3, seed=2)["depth"]
    b = Renderer(bundle, window=16, overlap=0).decompose(rgb, ["depth"], steps=3, seed=2)["depth"]
    assert a.tobytes() == b.tobytes()


def test_windows_are_local_and_noise_is_per_frame(bundle):
    """Frames 0..3 of a 20-frame clip lie in the first window only (weight 1), so with one
    Euler step they equal those of the 8-frame clip of that window: a frame's starting noise
    does not depend on the clip's length, and a window sees only its own frames."""
    r = Renderer(bundle, window=8, overlap=4)
    video = _ramp_video(20)
    short = r.decompose(video[:8], ["albedo"], steps=1, seed=5, temporal="off")["albedo"]  # the windows alone
    long = r.decompose(video, ["albedo"], steps=1, seed=5, temporal="off")["albedo"]
    np.testing.assert_array_equal(short[:4], long[:4])
    assert not np.array_equal(short[4:], long[4:8])  # blended with the second window


def seam_ratio(out: np.ndarray, windows) -> float:
    """Mean |frame f+1 − frame f| over the pairs at window hand-overs (from the frame before the
    next window starts to the last frame of the current one) / the same over all other pairs."""
    d = np.abs(np.diff(out, axis=0)).mean(axis=(1, 2, 3))
    hand = set()
    for (s, e), (s2, _) in zip(windows, windows[1:]):
        hand.update(range(s2 - 1, e))
    inner = [i for i in range(len(d)) if i not in hand]
    return float(d[sorted(hand)].mean() / d[inner].mean())


def test_seam_metric_overlap_removes_most_of_the_seam(bundle):
    """Seams measured with the deterministic one-step model (no per-frame noise, so frame-to-frame
    change comes only from the input and the temporal attention's context). The random tiny
    UNet's temporal attention is strongly context-dependent, the worst case for windows.

    Measured (22 frames, 32×48, window 8): hand-over/inner Δ ratio 4.8 with no overlap,
    1.8 with overlap 2, 1.5 with overlap 4; one 22-frame window on the same pairs: 0.7–0.9.
    """
    F = 22
    rgb = _ramp_video(F)
    # the full VAE, with which the numbers below were measured (the decoder is per frame either way)
    ref = Renderer(bundle, window=F, overlap=0, vae="full").decompose(rgb, ["albedo"], det=True,
                                                                     temporal="off")["albedo"]
    ratios = {}
    for k in (0, 2, 4):
        wins = temporal_windows(F, 8, k)
        out = Renderer(bundle, window=8, overlap=k, vae="full").decompose(rgb, ["albedo"], det=True,
                                                                          temporal="off")["albedo"]  # the windows alone
        ratios[k] = (seam_ratio(out, wins), seam_ratio(ref, wins))
    print("seam ratio (windowed, one window):", {k: tuple(round(v, 3) for v in r) for k, r in ratios.items()})
    assert ratios[0][0] > 3.0  # no overlap: a visible jump at each hand-over
    assert ratios[4][0] < ratios[2][0] < ratios[0][0] / 2
    assert ratios[4][0] < 2.0 and all(r[1] < 1.2 for r in ratios.values())


def test_seam_with_the_sampler(bundle):
    """With the multistep sampler (per-frame noise dominating the random model's output), the
    hand-over pairs change no more than the others: ratio within 10 % of 1 (measured 1.02)."""
    F = 22
    wins = temporal_windows(F, 8, 4)
    out = Renderer(bundle, window=8, overlap=4).decompose(_ramp_video(F), ["albedo"], steps=6, seed=3,
                                                         temporal="off")["albedo"]  # the windows alone
    assert abs(seam_ratio(out, wins) - 1.0) < 0.1


def _memprobe(bundle_dir, frames, h, w, window=0, steps=1, vae=None):
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "_memprobe.py"), str(bundle_dir), str(frames), str(h),
                        str(w), str(window), str(steps)] + ([vae] if vae else []), cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("vae", ["full", "tiny"])
def test_peak_memory_flat_in_frames(bundle_dir, vae):
    """relight (decompose all buffers + render, 2 Euler steps) of 8 vs 64 frames at 128×128, each
    in a fresh process. What may grow with the frames is the clip itself, which the API holds: input
    RGB, the five G-buffers + coverage, the relit output (16 floats a pixel, 58.7 MB more for 56 more
    frames); the per-window working set must not. So the bound is on the growth, against those bytes
    (analysis), not on a ratio of peaks, which depends on the machine's baseline (full VAE: 387 → 456
    MB on one machine, 1.18×; 272 → 331 MB on another, 1.22×, the same +59 MB; 2026-12-16/19). One
    64-frame window instead of overlapping windows of 8 reached 576–658 MB there (+189 MB or more):
    the bound of 1.5 × the clip's bytes (88 MB) fails it."""
    p8 = _memprobe(bundle_dir, 8, 128, 128, steps=2, vae=vae)
    p64 = _memprobe(bundle_dir, 64, 128, 128, steps=2, vae=vae)
    print("peak RSS MB 8 / 64 frames:", p8["peak_rss"] / 2**20, p64["peak_rss"] / 2**20,
          "python/numpy peak MB:", p8["py_peak"] / 2**20, p64["py_peak"] / 2**20)
    assert p8["vae"] == p64["vae"] == vae
    clip_bytes = (64 - 8) * 128 * 128 * 16 * 4
    assert p64["peak_rss"] - p8["peak_rss"] <= 1.5 * clip_bytes  # growth: the clip's own arrays, little else
    assert p64["unet_runs"] == 15 * 2 * 6 and p8["unet_runs"] == 2 * 6  # 15 windows of 8 (overlap 4)


# --------------------------------------------------------------------------- constant buffers


def test_constant_buffers_skip_their_pass(bundle):
    r = Renderer(bundle)
    bundle.reset_stats()
    rgb = _ramp_video(2, 40, 24)
    out = r.decompose(rgb, GBUFFERS, steps=3, seed=1, constants={"metallic": 0, "roughness": 0.5})
    assert bundle.stats["inverse_unet"].items == 3 * 3  # albedo, normal, depth only
    assert {s["domain"] for s in bundle.stats["inverse_unet"].shapes} == {(3,)}
    assert bundle.stats[r.vae_decoder_graph].runs == 3
    cov = out["alpha"][..., 0] > 0
    assert np.all(out["metallic"][cov] == 0) and np.all(out["roughness"][cov] == 0.5)
    assert np.all(out["roughness"][~cov] == 0)  # coverage applied to constants too
    # the sampled buffers are those of a run without constants (same seed streams)
    full = r.decompose(rgb, ["albedo", "normal", "depth"], steps=3, seed=1)
    for b in ("albedo", "normal", "depth"):
        assert out[b].tobytes() == full[b].tobytes()


def test_all_constant_needs_no_model(bundle):
    r = Renderer(bundle)
    bundle.reset_stats()
    out = r.decompose(_ramp_video(2), ["metallic"], steps=3, constants={"metallic": 0, "albedo": (0.8, 0.2, 0.1)})
    assert sum(s.runs for s in bundle.stats.values()) == 0  # not even the RGB latent
    assert set(out) == {"metallic", "albedo"}
    np.testing.assert_allclose(out["albedo"][0, 0, 0], [0.8, 0.2, 0.1], rtol=1e-6)


def test_relight_with_constants(bundle):
    r = Renderer(bundle)
    bundle.reset_stats()
    env = np.ones((8, 16, 3), np.float32)
    relit, gb = r.relight(_ramp_video(2), env, steps=2, seed=0, constants={"metallic": 0.0})
    assert bundle.stats["inverse_unet"].items == 4 * 2 and np.all(np.isfinite(relit))
    assert np.all(gb["metallic"] == 0)


@pytest.mark.parametrize("consts, match", [({"normal": 0.5}, "cannot be declared constant"),
                                           ({"metallic": 1.5}, r"\[0, 1\]"), ({"albedo": (1, 2)}, "1 or 3"),
                                           ({"roughness": float("nan")}, r"\[0, 1\]"), ({"metallic": "x"}, "number")])
def test_bad_constants(consts, match):
    with pytest.raises(DiffrenError, match=match):
        parse_constants(consts)
