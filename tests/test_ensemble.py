"""Test-time mirror ensemble of the inverse renderer (runtime/ensemble.py, Decompose(ensemble=…))."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.stages.ensemble import (mean_coverage, mean_estimates, mirror_buffer, mirror_frames, mirror_normals)
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS


def _unit(rng, shape):
    n = rng.normal(size=shape).astype(np.float32)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_mirror_is_an_involution_and_negates_x():
    rng = np.random.default_rng(0)
    n = _unit(rng, (2, 4, 6, 3))
    m = mirror_normals(n)
    np.testing.assert_array_equal(m[:, :, 0, 0], -n[:, :, -1, 0])
    np.testing.assert_array_equal(m[:, :, 0, 1:], n[:, :, -1, 1:])
    for b in ("normal", "albedo", "depth"):
        x = n if b == "normal" else rng.random((2, 4, 6, 3 if b == "albedo" else 1)).astype(np.float32)
        np.testing.assert_array_equal(mirror_buffer(b, mirror_buffer(b, x)), x)


def test_mean_estimates():
    """Equal estimates are returned as they are; normals come back unit and halfway between; the
    coverage keeps any surface either pass found."""
    rng = np.random.default_rng(1)
    a = {"normal": _unit(rng, (1, 3, 3, 3)), "roughness": rng.random((1, 3, 3, 1)).astype(np.float32)}
    same = mean_estimates(a, a)
    for k in a:
        np.testing.assert_allclose(same[k], a[k], atol=1e-6)
    x, y = np.zeros((1, 1, 1, 3), np.float32), np.zeros((1, 1, 1, 3), np.float32)
    x[..., 0], y[..., 1] = 1, 1
    n = mean_estimates({"normal": x}, {"normal": y})["normal"]
    np.testing.assert_allclose(n[0, 0, 0], [2 ** -0.5, 2 ** -0.5, 0], atol=1e-6)
    opposite = mean_estimates({"normal": x}, {"normal": -x})["normal"]  # cancel: the first kept, still unit
    np.testing.assert_array_equal(opposite, x)
    c = mean_coverage(np.array([[[[1.0], [0.0], [0.0]]]]), np.array([[[[0.0], [1.0], [0.0]]]]))
    np.testing.assert_array_equal(c[..., 0], [[[1, 1, 0]]])


def test_mirror_convention_matches_camera_space(tmp_path):
    """In OpenGL camera space (x right, +Z to the viewer) a surface receding to the right faces right:
    ∂Z/∂column and the normal's x correlate positively. The mirrored buffers must keep that
    (a mirror that left x alone would flip the sign)."""
    from diffren.runtime.io.formats import read_clip
    from test_precision import make_full_clip

    c = read_clip(make_full_clip(tmp_path / "clip", seed=2, frames=1, height=32, width=32))

    def corr(n, z, a):
        m = (a[..., 2:, 0] > 0.99) & (a[..., :-2, 0] > 0.99)
        return np.corrcoef((z[..., 2:, 0] - z[..., :-2, 0])[m], n[..., 1:-1, 0][m])[0, 1]

    n, z, a = c.buffers["normal"], c.buffers["depth"], c.buffers["alpha"]
    assert corr(n, z, a) > 0.5
    assert corr(mirror_buffer("normal", n), mirror_buffer("depth", z), mirror_frames(a)) > 0.5
    assert corr(mirror_frames(n), mirror_buffer("depth", z), mirror_frames(a)) < -0.5


def _rgb(F=2, H=32, W=48, seed=0):
    return (np.random.default_rng(seed).random((F, H, W, 3)) * 2).astype(np.float32)


def test_mirror_ensemble_is_mirror_equivariant(guided_bundles):
    """The ensemble's answer for a mirrored clip is its answer for the clip, mirrored (normal x
    negated): exact, since both average the same two passes. Without the ensemble the networks are
    not (the assertion below checks that the property is not trivially true). That holds for any
    involution; the convention itself is checked against camera-space geometry below."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["random"], threads=1))
    rgb = _rgb(seed=5)
    kw = dict(det=True, static_scene="off", level_floor="off", refine="none", temporal="off")  # the passes as decoded
    e = r.decompose(rgb, GBUFFERS, ensemble="mirror", **kw)
    em = r.decompose(mirror_frames(rgb), GBUFFERS, ensemble="mirror", **kw)
    for b in GBUFFERS:
        np.testing.assert_allclose(mirror_buffer(b, em[b]), e[b], atol=1e-5, err_msg=b)
    np.testing.assert_array_equal(mirror_frames(em["alpha"]), e["alpha"])
    one = r.decompose(rgb, GBUFFERS, **kw)
    one_m = r.decompose(mirror_frames(rgb), GBUFFERS, **kw)
    assert np.abs(mirror_buffer("normal", one_m["normal"]) - one["normal"]).max() > 1e-3
    # the ensemble is the mean of the direct pass and the mirrored one mirrored back
    covered = (e["alpha"][..., 0] > 0.5) & (one["alpha"][..., 0] > 0.5) & (one_m["alpha"][::, :, ::-1, 0] > 0.5)
    want = (one["roughness"] + mirror_buffer("roughness", one_m["roughness"])) / 2
    np.testing.assert_allclose(e["roughness"][covered], want[covered], atol=1e-5)
    assert any("mirror ensemble" in s for s, _ in r.timings)


def test_unknown_ensemble_is_refused(guided_bundles):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["random"], threads=1))
    with pytest.raises(DiffrenError, match="ensemble"):
        r.decompose(_rgb(), GBUFFERS, det=True, ensemble="flip")


def test_auto_is_the_mirror_for_the_pixel_network_only():
    from diffren.runtime.stages.ensemble import ENSEMBLES, resolve_ensemble

    assert resolve_ensemble("auto", "pixel") == "mirror" and resolve_ensemble("auto", "latent") == "none"
    for mode in ("none", "mirror"):
        assert resolve_ensemble(mode, "pixel") == mode == resolve_ensemble(mode, "latent")
    assert ENSEMBLES[0] == "auto"
