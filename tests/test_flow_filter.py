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


def test_farther_frames_are_reached_through_the_neighbours_flows(monkeypatch):
    """``chain``: the clip costs 2(F − 1) DIS flows whatever the radius (each neighbour pair both ways), and
    on a pan the composed flow to a frame three away matches the flow between the two frames (a 9 px shift,
    to a tenth of a pixel on the interior), so the filtered estimates agree with the unchained filter's."""
    from dataclasses import replace

    import diffren.runtime.stages.multiview as mv

    rgb, _ = _pan()
    calls = []
    real = mv._flow
    monkeypatch.setattr(mv, "_flow", lambda a, b, up, dis=None: calls.append(1) or real(a, b, up, dis))
    noisy = (rgb[..., :1] / 0.8 + np.random.default_rng(4).normal(0, 0.05, (F, H, W, 1))).astype(np.float32)
    chained = FlowFilter()
    out, _ = chained({"roughness": noisy}, None, rgb)
    assert chained.config.radius >= F - 1 and chained.config.chain
    assert len(calls) == 2 * (F - 1)
    calls.clear()
    direct, _ = FlowFilter(replace(chained.config, chain=False))({"roughness": noisy}, None, rgb)
    assert len(calls) == F * (F - 1)  # every ordered pair within reach
    inner = (slice(None), slice(8, -8), slice(8, -8))
    assert np.abs(out["roughness"][inner] - direct["roughness"][inner]).mean() < 0.01
    g8 = [np.clip(np.round(mv._luminance(f) * 255), 0, 255).astype(np.uint8) for f in rgb]
    f01, f12, f23 = real(g8[0], g8[1], 2), real(g8[1], g8[2], 2), real(g8[2], g8[3], 2)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    f02 = f01 + mv._sample(f12, xx + f01[..., 0], yy + f01[..., 1])
    f03 = f02 + mv._sample(f23, xx + f02[..., 0], yy + f02[..., 1])
    assert np.nanmean(np.abs(f03[8:-8, 8 + 3 * STEP:W - 8, 0] + 3 * STEP)) < 0.1


def test_a_wider_radius_averages_more_frames():
    """Independent noise on a pan: ±1 frame averages up to 3 samples, the whole clip (±5) 6; the error of
    the interior frames falls with the number averaged (asked: the wide filter's under 0.8× the narrow's,
    where 1/√2 is the ideal for 3 → 6 samples), and so does the frame-to-frame change."""
    from dataclasses import replace

    rgb, _ = _pan()
    clean = rgb[..., :1] / 0.8
    noisy = (clean + np.random.default_rng(5).normal(0, 0.05, clean.shape)).astype(np.float32)
    cfg = FlowFilter().config
    narrow, _ = FlowFilter(replace(cfg, radius=1))({"roughness": noisy}, None, rgb)
    wide, _ = FlowFilter(replace(cfg, radius=F - 1))({"roughness": noisy}, None, rgb)
    inner = (slice(1, F - 1), slice(8, -8), slice(8 + STEP * (F - 1), W - 8 - STEP * (F - 1)))  # in every frame
    err = lambda r: float(np.abs(r["roughness"][inner] - clean[inner]).mean())  # noqa: E731
    assert err(wide) < 0.8 * err(narrow), (err(wide), err(narrow))
    assert _change(wide["roughness"]) < 0.8 * _change(narrow["roughness"])


@pytest.mark.parametrize("radius", [0, -2, "two"])
def test_the_radius_is_validated(radius):
    from diffren.runtime.errors import DiffrenError
    from diffren.runtime.pipelines.decompose import DecomposeOptions

    with pytest.raises(DiffrenError, match="temporal_radius"):
        DecomposeOptions(det=True, temporal_radius=radius)


def test_relit_frames_lose_their_flicker_and_keep_the_new_lights_highlight():
    """filter_relit: relit frames = the pan's content under another light plus per-frame noise (the forward
    renderer's flicker), and a highlight of the new light that stays at one place on screen while the content
    pans (so the input's flow does not carry it). The noise falls (asked: below 1/√2 of its error, from up
    to 11 frames averaged); the highlight keeps its displayed peak within 0.06 (the tone-mapped differences
    to the neighbours' warped values, 0.1 a frame away and 0.3 two away, are beyond ``guide_sigma``; averaged
    like the noise it would fall by 0.14); pixels off the coverage are left exactly as they were."""
    from diffren.runtime.encodings import tonemap
    from diffren.runtime.stages.flow_filter import filter_relit

    rgb, _ = _pan()
    rng = np.random.default_rng(6)
    clean = np.repeat(1.5 * rgb[..., :1], 3, -1)
    yy, xx = np.mgrid[0:H, 0:W]
    blob = 3.0 * np.exp(-((yy - 32) ** 2 + (xx - 48) ** 2) / 8.0)[None, ..., None].astype(np.float32)
    relit = (clean * (1 + rng.normal(0, 0.05, clean.shape)) + blob).astype(np.float32)
    alpha = np.ones((F, H, W, 1), np.float32)
    alpha[:, :, :6] = 0.0
    out, rec = filter_relit(relit, rgb, alpha, None)
    inner = (slice(1, F - 1), slice(8, -8), slice(8 + STEP * (F - 1), W - 8 - STEP * (F - 1)))
    far = (np.abs(blob[0, ..., 0]) < 1e-3)[inner[1:]]  # pixels the highlight does not reach

    def err(x):
        return float(np.abs(x - clean - blob)[inner][:, far].mean())

    err_in, err_out = err(relit), err(out)
    assert err_out < err_in / np.sqrt(2), (err_in, err_out)
    peak = np.abs(tonemap(out[:, 32, 48]) - tonemap(relit[:, 32, 48])).max()
    assert peak < 0.06, peak
    np.testing.assert_array_equal(out[:, :, :6], relit[:, :, :6])
    assert rec.to_json()["config"]["radius"] == FlowFilter().config.radius and rec.fraction > 0.5
    mine = relit.copy()  # in place: the same frames, written over the given array
    same, _ = filter_relit(mine, rgb, alpha, None, in_place=True)
    assert same is mine
    np.testing.assert_array_equal(same, out)


@pytest.mark.parametrize("mode", ["flow", "off"])
def test_relight_filters_its_relit_frames_with_the_estimate(bundle_dir, mode):
    """relight runs filter_relit after the render where --temporal flow (recorded), not where off."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.decompose import DecomposeOptions
    from diffren.runtime.pipelines.relight import RelightOptions
    from diffren.runtime.pipelines.render import RenderOptions
    from diffren.runtime.pipelines.renderer import Renderer

    rgb, _ = _pan()
    env = np.full((16, 32, 3), 0.5, np.float32)
    r = Renderer(load_bundle(bundle_dir))
    out = r.run_relight(rgb, env, RelightOptions(DecomposeOptions(det=True, temporal=mode), RenderOptions(steps=1)))
    assert (out.relit_filter is not None) == (mode == "flow")
    assert ("relit temporal filter" in [name for name, _ in out.timings]) == (mode == "flow")
    assert np.isfinite(out.rgb).all() and out.rgb.shape == rgb.shape


def test_the_relit_filter_weighs_the_frames_at_the_networks_exposure():
    """filter_relit's weights come from the frames at the exposure the networks saw (``exposure``, as relight
    passes it): the same frames 4× brighter with a factor ¼ give the same relit frames, bit for bit; without
    the factor the tone-mapped frames, and so the weights, differ."""
    from diffren.runtime.stages.flow_filter import filter_relit

    rgb, _ = _pan()
    relit = (1.5 * rgb * (1 + np.random.default_rng(7).normal(0, 0.05, rgb.shape))).astype(np.float32)
    ref, _ = filter_relit(relit, rgb, None, None)
    same, _ = filter_relit(relit, 4.0 * rgb, None, None, exposure=0.25)
    np.testing.assert_array_equal(same, ref)
    other, _ = filter_relit(relit, 4.0 * rgb, None, None)
    assert np.abs(other - ref).max() > 1e-4
