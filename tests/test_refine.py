"""The edge refinement (runtime/refine.py): a confidence-weighted joint bilateral filter on the frames."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.errors import DiffrenError
from diffren.runtime.stages.refine import REFINE_BUFFERS, EdgeRefine


def _step_scene(F=2, H=32, W=48, edge=20):
    """Frames with a sharp vertical edge at column ``edge`` (dark left, bright right, display values
    ~0.2 / ~0.7) and the true buffers: two constants, one each side."""
    rgb = np.empty((F, H, W, 3), np.float32)
    rgb[:, :, :edge] = 0.25  # tonemap x/(1+x) → 0.2, then sRGB
    rgb[:, :, edge:] = 2.3
    albedo = np.empty((F, H, W, 3), np.float32)
    albedo[:, :, :edge] = (0.1, 0.5, 0.2)
    albedo[:, :, edge:] = (0.8, 0.3, 0.6)
    normal = np.zeros((F, H, W, 3), np.float32)
    normal[:, :, :edge] = (0.0, 1.0, 0.0)
    normal[:, :, edge:] = (0.6, 0.0, 0.8)
    return rgb, {"albedo": albedo, "normal": normal}


def _blur_columns(x, r):
    """A box blur of width 2r+1 along the columns (edge-replicated): a blurred outline."""
    p = np.pad(x, ((0, 0), (0, 0), (r, r), (0, 0)), mode="edge")
    return np.mean([p[:, :, k:k + x.shape[2]] for k in range(2 * r + 1)], axis=0).astype(np.float32)


def _unit(n):
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _transition_width(x, truth, step):
    """Pixels per row whose error exceeds 10 % of the step: the width of the blurred outline."""
    return int((np.abs(x - truth).max(-1) > 0.1 * step).sum(-1).max())


def test_blurred_outline_is_snapped_to_the_frames_edge():
    """An estimate blurred across the frames' edge by ±3 px (a transition 6 px wide) is brought back to
    the frames' edge: at most 2 px wide (the two pixels the guide's sub-pixel pre-blur mixes; 0 without
    it), and the mean error falls. The same estimate over frames without that edge is not sharpened:
    the edge comes from the frames, not from the filter."""
    rgb, truth = _step_scene()
    est = {"albedo": _blur_columns(truth["albedo"], 3), "normal": _unit(_blur_columns(truth["normal"], 3))}
    flat = EdgeRefine()(est, np.full_like(rgb, 0.25))
    for r, width in ((EdgeRefine(), 2), (EdgeRefine(guide_sigma=0.0), 0)):
        out = r(est, rgb)
        for b in est:
            step = float(np.abs(truth[b][0, 0, 0] - truth[b][0, 0, -1]).max())
            assert _transition_width(est[b], truth[b], step) >= 6, b
            assert _transition_width(out[b], truth[b], step) <= width, (b, r)
            assert np.abs(out[b] - truth[b]).mean() < 0.75 * np.abs(est[b] - truth[b]).mean(), b
            assert _transition_width(flat[b], truth[b], step) >= 4, b
        np.testing.assert_allclose(np.linalg.norm(out["normal"], axis=-1), 1.0, atol=1e-5)


def test_constants_and_unrefined_buffers_are_kept():
    """A normalised average keeps a constant buffer exactly; depth (not refined) is returned as given."""
    rgb, _ = _step_scene()
    rng = np.random.default_rng(0)
    rgb = rgb * rng.uniform(0.5, 2.0, rgb.shape).astype(np.float32)  # a textured guide
    F, H, W = rgb.shape[:3]
    bufs = {"roughness": np.full((F, H, W, 1), 0.37, np.float32),
            "albedo": np.broadcast_to(np.float32([0.2, 0.4, 0.6]), (F, H, W, 3)).copy(),
            "depth": rng.uniform(1, 2, (F, H, W, 1)).astype(np.float32)}
    out = EdgeRefine()(bufs, rgb)
    np.testing.assert_allclose(out["roughness"], 0.37, atol=1e-6)
    np.testing.assert_allclose(out["albedo"], bufs["albedo"], atol=1e-6)
    assert out["depth"] is bufs["depth"]
    assert "depth" not in REFINE_BUFFERS


def test_uncovered_pixels_give_nothing():
    """Pixels outside the coverage (no surface: their decoded values mean nothing) do not leak into the
    covered ones, whatever they hold."""
    rgb, truth = _step_scene()
    alpha = np.ones(rgb.shape[:3] + (1,), np.float32)
    alpha[:, :, 20:] = 0.0  # right half: background
    rgb[:, :, 20:] = 0.25  # and it looks like the surface, so only the coverage separates them
    a = {"roughness": np.where(alpha > 0.5, 0.3, 0.9).astype(np.float32)}
    b = {"roughness": np.where(alpha > 0.5, 0.3, -50.0).astype(np.float32)}
    ra, rb = EdgeRefine()(a, rgb, alpha), EdgeRefine()(b, rgb, alpha)
    cov = alpha[..., 0] > 0.5
    np.testing.assert_allclose(ra["roughness"][cov], 0.3, atol=1e-3)
    np.testing.assert_allclose(rb["roughness"][cov], 0.3, atol=1e-3)


def test_separable_pass_is_the_weighted_sum_it_claims():
    """One pass against the sum written out: Σ_k exp(−|ΔI|²/2σr² − k²/2σs²) · stack(q)."""
    r = EdgeRefine(radius=3, step=1, sigma_space=2.0, sigma_range=0.1)
    rng = np.random.default_rng(1)
    guide = rng.uniform(0, 1, (1, 5, 9, 3)).astype(np.float32)
    stack = rng.uniform(0, 1, (1, 5, 9, 2)).astype(np.float32)
    got = r._pass(stack, guide, axis=2)
    want = np.zeros_like(stack, dtype=np.float64)
    for y in range(5):
        for x in range(9):
            for k in range(-3, 4):
                q = min(max(x + k, 0), 8)  # edge replication
                d2 = float(((guide[0, y, q] - guide[0, y, x]) ** 2).sum())
                want[0, y, x] += np.exp(-d2 / (2 * 0.1 ** 2) - k * k / (2 * 2.0 ** 2)) * stack[0, y, q]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # step 2: the offsets −3, −1, 1, 3 only
    want2 = np.zeros_like(want)
    for y in range(5):
        for x in range(9):
            for k in (-3, -1, 1, 3):
                q = min(max(x + k, 0), 8)
                d2 = float(((guide[0, y, q] - guide[0, y, x]) ** 2).sum())
                want2[0, y, x] += np.exp(-d2 / (2 * 0.1 ** 2) - k * k / (2 * 2.0 ** 2)) * stack[0, y, q]
    got2 = EdgeRefine(radius=3, step=2, sigma_space=2.0, sigma_range=0.1)._pass(stack, guide, axis=2)
    np.testing.assert_allclose(got2, want2, rtol=1e-5, atol=1e-6)


def test_threads_give_the_same_result():
    rgb, truth = _step_scene(F=5)
    est = {"albedo": _blur_columns(truth["albedo"], 2)}
    one = EdgeRefine()(est, rgb, threads=1)
    for t in (2, 3, 8):
        np.testing.assert_array_equal(one["albedo"], EdgeRefine()(est, rgb, threads=t)["albedo"])


def test_exposure_of_the_guide_matters_only_through_its_display_encoding():
    """The guide is the display encoding of the frames it is given (decompose passes them exposure-
    normalised, so decompose(k·V) refines as decompose(V)); a mismatched shape is refused."""
    rgb, truth = _step_scene()
    r = EdgeRefine()
    np.testing.assert_allclose(r.guide(rgb * 1e6), 1.0, atol=1e-5)  # saturated, not overflowing
    assert np.all(np.isfinite(r.guide(np.full_like(rgb, 65504.0))))
    with pytest.raises(DiffrenError, match="does not match"):
        r({"albedo": truth["albedo"][:, :16]}, rgb)


@pytest.mark.parametrize("bad", [dict(radius=0), dict(step=0), dict(radius=2, step=3), dict(guide_sigma=-1.0),
                                 dict(sigma_space=0.0), dict(sigma_range=-1.0), dict(conf_scale=0.0)])
def test_invalid_parameters_are_refused(bad):
    with pytest.raises(DiffrenError):
        EdgeRefine(**bad)
