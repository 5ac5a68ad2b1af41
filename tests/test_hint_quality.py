"""The visibility hint's quality (runtime/hints.py HintQuality) and the tiers that choose it
(runtime/pipeline.py QUALITY_PRESETS): the default is the hint the guided decoder was trained
on, finer settings converge to the finely sampled answer, and the tiers' hints reach the render."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.shading.hints import DEFAULT_HINT_QUALITY, LIGHTS, STEPS, HintQuality, radiance_hints
from diffren.runtime.geometry import camera_matrices, env_rotations

SAMPLE = __import__("diffren.runtime.cli", fromlist=["SAMPLE_CLIP"]).SAMPLE_CLIP


@pytest.fixture(scope="module")
def scene():
    from diffren.runtime.geometry import camera_fovs

    c = read_clip(SAMPLE)
    F = 2  # two frames of the sample clip (rays are per pixel: enough to see the estimator converge)
    gb = {b: c.buffers[b][:F] for b in GBUFFERS}
    return gb, c.env, camera_matrices(c.cameras[:F], F), camera_fovs(c.cameras[:F], F), \
        env_rotations(c.env_to_world, F) if c.env_to_world is None or np.ndim(c.env_to_world) == 2 \
        else env_rotations(c.env_to_world[:F], F), c.buffers["alpha"][:F]


def _vis(scene, q):
    gb, env, cams, fovs, rots, a = scene
    return radiance_hints(gb, env, cams, fovs, rots, a, q)["visibility"][..., 0]


def test_default_is_the_trained_hint(scene):
    assert DEFAULT_HINT_QUALITY == HintQuality(LIGHTS, STEPS)
    np.testing.assert_array_equal(_vis(scene, None), _vis(scene, HintQuality(LIGHTS, STEPS)))


def test_finer_hints_converge(scene):
    """More light samples and march steps estimate the same integral better: the error against
    a finely sampled reference falls at each doubling of both."""
    a = scene[-1][..., 0] > 0.5
    ref = _vis(scene, HintQuality(192, 96))
    errs = [float(np.sqrt(np.mean((_vis(scene, HintQuality(n, n)) - ref)[a] ** 2))) for n in (6, 12, 24, 48)]
    assert all(e1 < e0 for e0, e1 in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.5 * errs[0], errs


def test_invalid_quality_refused():
    from diffren.runtime.shading.hints import parse_hint_quality

    with pytest.raises(ValueError):
        HintQuality(0, 12)
    with pytest.raises(ValueError):
        HintQuality(12, 0)
    assert parse_hint_quality("48x24") == HintQuality(48, 24) and parse_hint_quality("12X6") == HintQuality(12, 6)
    for bad in ("48", "0x12", "ax3", "4x4x4"):
        with pytest.raises(ValueError):
            parse_hint_quality(bad)


def test_tiers_order_their_hints():
    from diffren.runtime.pipelines.renderer import QUALITY_PRESETS

    tiers = [QUALITY_PRESETS[k] for k in ("fast", "balanced", "best")]
    cost = [t.hints.lights * t.hints.steps for t in tiers]
    assert cost[0] >= DEFAULT_HINT_QUALITY.lights * DEFAULT_HINT_QUALITY.steps
    assert cost == sorted(cost) and len(set(cost)) == 3


def test_render_uses_the_hint_quality(guided_bundles):
    """The quality given to render reaches the guided decoder's input (and nothing else changes)."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["random"]))
    c = read_clip(SAMPLE)
    gb = {b: c.buffers[b][:2, ::4, ::4] for b in (*GBUFFERS, "alpha")}
    cams = c.cameras[:2]
    outs = [r.render(gb, c.env, cams, None, 1, "euler", 0, hint_quality=q)
            for q in (None, DEFAULT_HINT_QUALITY, HintQuality(48, 48))]
    np.testing.assert_array_equal(outs[0], outs[1])
    assert np.abs(outs[2] - outs[0]).max() > 0


def test_march_does_not_depend_on_threads(scene, monkeypatch):
    """The shadow march split over threads marks the same rays: every ray is independent."""
    import diffren.runtime.shading.visibility as H

    gb, env, cams, fovs, rots, a = scene
    q = HintQuality(12, 24)
    one = radiance_hints(gb, env, cams, fovs, rots, a, q, threads=1)["visibility"]
    monkeypatch.setattr(H, "_RAYS_PER_THREAD", 1000)  # the sample's two frames then split into three parts
    three = radiance_hints(gb, env, cams, fovs, rots, a, q, threads=3)["visibility"]
    np.testing.assert_array_equal(one, three)
    assert (one < 1).any()  # the sample clip has shadows: the test compares something


def test_visibility_marches_in_bounded_chunks(scene, monkeypatch):
    """The shadow rays are marched a chunk at a time (runtime/shading/visibility.py ``_RAYS_PER_CHUNK``): the
    hints depend neither on the chunks nor on the threads, and their memory does not grow with the clip's
    rays (all at once, 12 frames of 171×128 at 48 lights took 2.9 GB; a chunk takes ~50 MB)."""
    import tracemalloc

    from diffren.runtime.shading import visibility as hints

    gb, env, cams, fovs, rots, a = scene
    q = HintQuality(lights=48, steps=24)
    ref = radiance_hints(gb, env, cams, fovs, rots, a, q, threads=1)
    with monkeypatch.context() as m:
        m.setattr(hints, "_RAYS_PER_CHUNK", 5000)
        for threads in (1, 2):
            got = radiance_hints(gb, env, cams, fovs, rots, a, q, threads=threads)
            assert all(got[k].tobytes() == ref[k].tobytes() for k in ref), threads
    c = read_clip(SAMPLE)
    peaks = {}
    for F in (2, 8):  # the sample clip's frames: 8 frames hold 4× the rays of 2
        clip_gb = {b: c.buffers[b][:F] for b in GBUFFERS}
        tracemalloc.start()
        radiance_hints(clip_gb, c.env, camera_matrices(None, F), np.full(F, 40.0), None, c.buffers["alpha"][:F], q,
                       threads=2)
        peaks[F] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    rays_8 = int((c.buffers["alpha"][:8] > 0.5).sum()) * q.lights // 2  # about half the lights above the horizon
    assert peaks[8] < 1.6 * peaks[2] + (16 << 20), peaks
    assert peaks[8] < 100 * rays_8, (peaks, rays_8)  # all rays at once: ~200 bytes a ray
