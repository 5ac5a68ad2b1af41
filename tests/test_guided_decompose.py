"""The inverse renderer's guided G-buffer decoder and exposure normalisation (issue 12):
runtime/guided.py GuidedGBufferDecoder, runtime/decompose.py."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.io.formats import GBUFFERS




def _rgb(F=2, H=32, W=48, seed=0):
    return (np.random.default_rng(seed).random((F, H, W, 3)) * 2).astype(np.float32)


def test_guided_is_the_default_and_starts_at_the_joint_decoder(guided_bundles):
    """With its residual at zero the guided decoder returns the joint decoder's buffers, so it
    can only start at the joint decoder's quality."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["init"], threads=1))
    assert r.gbuffer_decoder == "guided" and r.decomposer.exposure_reference == 0.25
    rgb = _rgb()
    a = r.decompose(rgb, GBUFFERS, det=True)
    j = Renderer(load_bundle(guided_bundles["init"], threads=1), gbuffer_decoder="joint").decompose(rgb, GBUFFERS, det=True)
    for b in GBUFFERS:
        np.testing.assert_allclose(a[b], j[b], atol=1e-6, err_msg=b)
    assert any("guided decode" in s for s, _ in r.timings)


@pytest.mark.parametrize("k", [1 / 64, 1 / 8, 8, 64])
def test_decompose_is_exposure_invariant(guided_bundles, k):
    """decompose(k·V) = decompose(V): the input is normalised by a positively homogeneous
    statistic (runtime/hints.py frame_exposure_scale) before any network."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["random"], threads=1))
    rgb = _rgb(seed=3)
    ref = r.decompose(rgb, GBUFFERS, det=True)
    got = r.decompose(rgb * np.float32(k), GBUFFERS, det=True)
    for b in GBUFFERS:
        np.testing.assert_allclose(got[b], ref[b], atol=1e-4, err_msg=b)


def test_edge_refinement_is_the_default_stage_on_the_normalised_frames(guided_bundles):
    """decompose(refine="edges") (the default) is runtime/refine.py's filter applied to the networks'
    buffers, guided by the exposure-normalised frames, before the coverage; "none" leaves them as
    decoded; an unknown mode is refused."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.errors import DiffrenError
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.runtime.stages.refine import REFINE_BUFFERS, EdgeRefine

    r = Renderer(load_bundle(guided_bundles["random"], threads=1))
    rgb = _rgb(seed=4)
    alpha = np.ones(rgb.shape[:3] + (1,), np.float32)
    kw = dict(det=True, alpha=alpha, static_scene="off", level_floor="off")
    raw = r.decompose(rgb, GBUFFERS, refine="none", **kw)
    got = r.decompose(rgb, GBUFFERS, **kw)
    k = r.decomposer.exposure_factor(rgb)
    want = EdgeRefine()({b: raw[b] for b in GBUFFERS}, rgb * np.float32(k), alpha)
    for b in GBUFFERS:
        np.testing.assert_allclose(got[b], want[b], atol=1e-5, err_msg=b)
    assert all(np.abs(got[b] - raw[b]).max() > 1e-4 for b in REFINE_BUFFERS)
    np.testing.assert_array_equal(got["depth"], raw["depth"])
    assert any("edge refinement" in s for s, _ in r.timings)
    with pytest.raises(DiffrenError, match="refine"):
        r.decompose(rgb, GBUFFERS, det=True, refine="sharpen")


def test_guided_gbuffer_decoder_needs_both_graphs(guided_bundles, bundle_dir):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.errors import DiffrenError
    from diffren.runtime.pipelines.renderer import Renderer

    with pytest.raises(DiffrenError, match="guided_gbuffer_decoder"):
        Renderer(load_bundle(bundle_dir, threads=1), gbuffer_decoder="guided")
    assert Renderer(load_bundle(guided_bundles["random"], threads=1), vae="full").gbuffer_decoder == "per-buffer"
