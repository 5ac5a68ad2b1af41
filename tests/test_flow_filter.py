"""runtime/stages/flow_filter.py: the temporal filter along the frames' optical flow takes flicker out of an
estimate and keeps what moves with the frames."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.stages.flow_filter import FlowFilter

H, W, F, STEP = 64, 96, 6, 3


def _texture(h, w, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    return (t - t.min()) / (t.max() - t.min())


def _pan():
    """Frames of a window moving STEP px a frame across one texture (HDR, grey), and the texture."""
    tex = _texture(H, W + STEP * F)
    frames = np.stack([tex[:, k * STEP:k * STEP + W] for k in range(F)])
    return np.repeat(frames[..., None], 3, -1).astype(np.float32) * 0.8, tex


def _change(x: np.ndarray) -> float:
    """Mean |x_{k+1} shifted back − x_k| over the interior (the pan's shift undone)."""
    d = [np.abs(x[k + 1][:, 8:W - 8 - STEP] - x[k][:, 8 + STEP:W - 8]).mean() for k in range(F - 1)]
    return float(np.mean(d))


def test_a_constant_estimate_stays_constant():
    rgb, _ = _pan()
    est = {"albedo": np.full((F, H, W, 3), 0.3, np.float32), "roughness": np.full((F, H, W, 1), 0.7, np.float32),
           "normal": np.broadcast_to(np.float32([0.0, 0.6, 0.8]), (F, H, W, 3)).copy()}
    out, _ = FlowFilter()(est, None, rgb)
    for b in est:
        np.testing.assert_allclose(out[b], est[b], atol=1e-6)


def test_flicker_goes_and_what_moves_with_the_frames_stays():
    """An estimate that is the frames' own content (it moves with them) plus independent per-frame noise:
    the filter lowers the frame-to-frame change after the shift is undone by at least the factor that
    averaging the noise over the ±2 neighbours can give, and stays close to the noiseless content."""
    rgb, _ = _pan()
    rng = np.random.default_rng(1)
    clean = rgb[..., :1] / 0.8
    noisy = (clean + rng.normal(0, 0.05, clean.shape)).astype(np.float32)
    out, fraction = FlowFilter()({"roughness": noisy}, None, rgb)
    r = out["roughness"]
    assert fraction > 0.5
    # interior frames average up to 5 noisy samples: the noise's std falls towards 1/sqrt(5); ask for 1/sqrt(2)
    inner = slice(2, F - 2)
    err_in = np.abs(noisy[inner, 8:-8, 8:-8] - clean[inner, 8:-8, 8:-8]).mean()
    err_out = np.abs(r[inner, 8:-8, 8:-8] - clean[inner, 8:-8, 8:-8]).mean()
    assert err_out < err_in / np.sqrt(2), (err_in, err_out)
    assert _change(r) < _change(noisy) / np.sqrt(2)


def test_an_estimated_coverage_stops_flickering():
    """A coverage that drops 10 % of the pixels of a fully covered pan at random in each frame: the vote along
    the flow gives each interior frame its neighbours' calls too, so the dropped pixels fall to a small share
    (a pixel stays dropped where three or more of its five frames dropped it, under 1 %, and where the flow
    is not consistent; asked: under 30 % of the 10 %); a given coverage is not touched (``filter_coverage``
    off)."""
    rgb, _ = _pan()
    rng = np.random.default_rng(3)
    alpha = (rng.random((F, H, W, 1)) > 0.1).astype(np.float32)
    est = {"roughness": np.full((F, H, W, 1), 0.5, np.float32)}
    _, _, voted = FlowFilter()(est, alpha, rgb, filter_coverage=True)
    inner = (slice(2, F - 2), slice(8, -8), slice(8, -8))
    assert (alpha[inner] == 0).mean() > 0.08
    assert (voted[inner] == 0).mean() < 0.3 * (alpha[inner] == 0).mean()
    out, _ = FlowFilter()(est, alpha, rgb)
    assert set(out) == set(est)


def test_unrelated_frames_keep_their_own_estimate():
    """Where the neighbours show something else (a cut: unrelated textures) nothing is averaged in."""
    rgb = np.stack([np.repeat(_texture(H, W, seed=k)[..., None], 3, -1) for k in range(F)]).astype(np.float32)
    est = {"metallic": np.random.default_rng(2).random((F, H, W, 1)).astype(np.float32)}
    out, fraction = FlowFilter()(est, None, rgb)
    assert fraction < 0.1
    # the frames' estimates (uniform noise) differ by 1/3 on average: moved by under 5 % of that
    spread = np.abs(est["metallic"][1:] - est["metallic"][:-1]).mean()
    assert np.abs(out["metallic"] - est["metallic"]).mean() < 0.05 * spread


def test_normals_turn_with_the_cameras():
    """A static scene seen by a camera that only rolls about its axis: one world normal is a different
    camera-space normal in each frame; with the cameras the filter keeps each frame's own (it rotates
    the neighbours' into that frame's camera), without them it would mix them."""
    from diffren.runtime.io.formats import Camera

    rgb = np.repeat(np.repeat(_texture(H, W)[None, ..., None], F, 0), 3, -1).astype(np.float32)  # still frames
    rolls = np.radians(np.arange(F) * 6.0)
    cams, normals = [], []
    n_world = np.float64([0.3, 0.5, 0.81])
    n_world /= np.linalg.norm(n_world)
    for a in rolls:
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        M = np.eye(4)
        M[:3, :3] = R
        cams.append(Camera(40.0, M))
        normals.append(np.broadcast_to(R.T @ n_world, (H, W, 3)))
    est = {"normal": np.stack(normals).astype(np.float32)}
    with_cams, _ = FlowFilter()(est, None, rgb, cams)
    without, _ = FlowFilter()(est, None, rgb)

    def err(n, f):  # frame f's angle from its own normal
        return float(np.degrees(np.arccos(np.clip((n[f] * est["normal"][f]).sum(-1), -1, 1))).mean())

    # frame 0 mixes in frames 1 and 2, whose camera-space normal is 6° · sin(angle from the roll axis) ≈ 3.2°
    # a frame further: unrotated, about the mean of 0, 3.2 and 6.4° off
    assert err(with_cams["normal"], 0) < 0.1
    assert err(without["normal"], 0) > 2.0


@pytest.mark.parametrize("mode", ["flow", "off"])
def test_decompose_runs_it_as_a_post_stage(bundle_dir, mode):
    """--temporal flow: decompose records the stage in clip.json's records; off leaves the estimate as it was."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.decompose import DecomposeOptions
    from diffren.runtime.pipelines.renderer import Renderer

    rgb, _ = _pan()
    r = Renderer(load_bundle(bundle_dir))
    out = r.run_decompose(rgb, DecomposeOptions(det=True, temporal=mode))
    rec = out.records_json().get("temporal_filter")
    assert (rec is not None) == (mode == "flow")
    if rec is not None:
        assert rec["how"] == "runtime/stages/flow_filter.py" and 0.0 <= rec["neighbour_weighted_pixels"] <= 1.0
    assert all(np.isfinite(v).all() for v in out.buffers.values())
