"""Radiance hints (runtime/hints.py), guided decoding and exposure normalisation of the forward
renderer (runtime/guided.py, runtime/render.py): issue 11.

Tolerances: hints are float32 arithmetic on linear operators of the env map (SH projection,
normalised GGX kernels, bilinear lookups), so scaling the map scales every radiometric hint
up to float32 rounding (a few 1e-7 per operation: rtol 1e-5); the geometry-only visibility
hint is unchanged. The classic composite of a constant env map is known in closed form.
"""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.shading import hints as Hm
from diffren.runtime.encodings import direction_to_uv, equirect_directions, tonemap
from diffren.runtime.errors import ClipError


def _scene(F=2, H=32, W=32, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(F, H, W, 3))
    n[..., 2] = np.abs(n[..., 2]) + 0.5  # mostly facing the camera
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    a = np.ones((F, H, W, 1), np.float32)
    a[:, :4] = 0.0  # a strip of background
    a[:, 4:6] = 0.5  # and a soft edge
    gb = {"normal": (n * a).astype(np.float32), "albedo": (rng.random((F, H, W, 3)) * a).astype(np.float32),
          "roughness": (rng.random((F, H, W, 1)) * a).astype(np.float32),
          "metallic": ((rng.random((F, H, W, 1)) > 0.7) * a).astype(np.float32),
          "depth": ((2.0 + rng.random((F, H, W, 1)) * 0.2) * a).astype(np.float32), "alpha": a}
    cams = np.repeat(np.eye(4)[None], F, axis=0)
    return gb, cams


def _env(seed=1, H=16):
    rng = np.random.default_rng(seed)
    return (rng.random((H, 2 * H, 3)) * 3).astype(np.float32)


def test_hints_scale_linearly_with_the_env_map():
    gb, cams = _scene()
    env = _env()
    ref = Hm.radiance_hints(gb, env, cams, 40.0, None, gb["alpha"])
    for k in (1e-4, 1e4):
        got = Hm.radiance_hints(gb, env * np.float32(k), cams, 40.0, None, gb["alpha"])
        for name in ("diffuse", "specular", "background", "composite"):
            np.testing.assert_allclose(got[name], k * ref[name], rtol=1e-5, atol=1e-30, err_msg=name)
        np.testing.assert_allclose(got["visibility"], ref["visibility"], rtol=1e-5)  # a ratio of scaled weights
    assert Hm.exposure_scale(env * 8) == pytest.approx(8 * Hm.exposure_scale(env), rel=1e-12)
    assert Hm.exposure_scale(np.zeros_like(env)) == 1.0


def test_constant_env_map_gives_the_closed_form_shading():
    """Under a constant map L every prefiltered level is L (normalised kernels), the SH
    irradiance is πL, so diffuse = k_d·L, specular = L·(F0·A + B), background = L."""
    from diffren.runtime.shading.classic import _lut_lookup, dfg_lut

    gb, cams = _scene(F=1)
    L = np.float32([0.7, 1.1, 2.0])
    env = np.broadcast_to(L, (16, 32, 3)).astype(np.float32)
    h = Hm.radiance_hints({k: v for k, v in gb.items() if k != "depth"}, env, cams, 40.0, None, gb["alpha"])
    a = gb["alpha"]
    cov = a[..., 0] == 1.0
    base, metal, rough = gb["albedo"][cov], gb["metallic"][cov][:, 0], gb["roughness"][cov][:, 0]
    # the SH projection is a midpoint-rule quadrature on a 32-row grid: O((π/32)²) ≈ 1e-3 relative
    np.testing.assert_allclose(h["diffuse"][cov], (1 - metal)[:, None] * base * L, rtol=2e-3)
    np.testing.assert_allclose(h["background"][a[..., 0] == 0], np.broadcast_to(L, h["background"][a[..., 0] == 0].shape),
                               rtol=1e-5)
    spec = h["specular"][cov] / L  # = F0·A + B per pixel
    f0 = 0.04 * (1 - metal)[:, None] + base * metal[:, None]
    assert np.all(spec >= 0.0) and np.all(spec <= 1.0 + 1e-5)
    n = gb["normal"][cov]
    from diffren.runtime.shading.classic import camera_rays

    v = -camera_rays(32, 32, 40.0)[cov[0]]
    nov = np.clip(np.abs(np.sum(n * v, -1)), 1e-4, 1.0)
    ab = _lut_lookup(dfg_lut(), rough, nov)
    np.testing.assert_allclose(spec, f0 * ab[:, :1] + ab[:, 1:2], rtol=1e-4, atol=1e-6)
    assert np.all(h["visibility"] == 1.0)  # no depth: no shadows


def _box_on_floor(H=48, W=48):
    """Camera at the origin looking down −Z at a floor (Z = 2, normal toward the camera) with a
    raised square (Z = 1.5) in the middle."""
    depth = np.full((1, H, W, 1), 2.0, np.float32)
    depth[0, 18:30, 18:30] = 1.5
    n = np.zeros((1, H, W, 3), np.float32)
    n[..., 2] = 1.0
    return {"normal": n, "depth": depth, "albedo": np.full((1, H, W, 3), 0.5, np.float32),
            "alpha": np.ones((1, H, W, 1), np.float32)}


def _sun_env(direction, H=32):
    """A dim sky and one very bright texel in ``direction`` (world = camera here)."""
    env = np.full((H, 2 * H, 3), 0.01, np.float32)
    u, v = direction_to_uv(np.asarray(direction, np.float64) / np.linalg.norm(direction))
    env[min(int(v * H), H - 1), int(u * 2 * H) % (2 * H)] = 5e4
    return env


def test_visibility_shadows_the_side_away_from_the_light():
    gb = _box_on_floor()
    cams = np.eye(4)[None]
    # light from +X (image right), tilted toward the camera and just above the env's horizon (light from
    # below it stands for the ground's bounce and is never shadowed, runtime/shading/visibility.py): the
    # box shadows the floor on its left
    h = Hm.radiance_hints(gb, _sun_env([1.0, 0.1, 1.0]), cams, 40.0, None, gb["alpha"])
    vis = h["visibility"][0, ..., 0]
    left, right = vis[20:28, 8:16], vis[20:28, 32:40]
    assert left.mean() < 0.2 and right.mean() > 0.9, (left.mean(), right.mean())
    # the same light from −X: the shadow moves to the right side
    h2 = Hm.radiance_hints(gb, _sun_env([-1.0, 0.1, 1.0]), cams, 40.0, None, gb["alpha"])
    vis2 = h2["visibility"][0, ..., 0]
    assert vis2[20:28, 32:40].mean() < 0.2 and vis2[20:28, 8:16].mean() > 0.9
    # and the composite is darker in the shadow by the light's share of the irradiance
    comp = h["composite"][0]  # linear radiance (the display transform saturates under this sun)
    assert comp[20:28, 8:16].mean() < 0.5 * comp[20:28, 32:40].mean()


def test_a_bright_texel_lights_the_matching_side_of_a_sphere():
    """DESIGN §3.3 pinned in the hints: a light at +X (u = 0.25 on the horizon) lights the
    normals that face +X, with an identity camera and env rotation."""
    H = W = 33
    y, x = (np.mgrid[0:H, 0:W] + 0.5) / H * 2 - 1
    r2 = x ** 2 + y ** 2
    inside = r2 < 1
    n = np.stack([x, -y, np.sqrt(np.clip(1 - r2, 0, 1))], -1) * inside[..., None]  # camera space, +Y up
    gb = {"normal": n[None].astype(np.float32), "albedo": np.full((1, H, W, 3), 0.8, np.float32) * inside[None, ..., None],
          "alpha": inside[None, ..., None].astype(np.float32)}
    env = np.full((16, 32, 3), 0.0, np.float32)
    d = equirect_directions(16, 32)
    env[np.argmax(d[..., 0].max(axis=1)), np.argmax(d[8, :, 0])] = 100.0  # the texel nearest +X
    h = Hm.radiance_hints(gb, env, np.eye(4)[None], 40.0, None, gb["alpha"])
    diff = h["diffuse"][0, ..., 1]
    assert diff[16, 28] > 10 * max(diff[16, 4], 1e-6)  # right side (+X) lit, left side dark


def test_missing_normal_is_a_clear_error():
    gb, cams = _scene(F=1)
    with pytest.raises(ClipError, match="normal"):
        Hm.radiance_hints({"albedo": gb["albedo"]}, _env(), cams, 40.0)


def test_guided_inputs_layout():
    gb, cams = _scene(F=1)
    h = Hm.radiance_hints(gb, _env(), cams, 40.0, None, gb["alpha"])
    g = Hm.guided_inputs(h, gb, gb["alpha"])
    assert g.shape == (1, 32, 32, Hm.GUIDE_CHANNELS) and g.dtype == np.float32
    np.testing.assert_allclose(g[..., :3], tonemap(h["composite"]), rtol=1e-6)  # channel 0–2: the composite
    assert np.all(np.isfinite(g)) and g.min() >= -1.0 and g.max() <= 1.0


# --------------------------------------------------------------------------- the render stage




def _render_inputs(F=2, H=32, W=48, seed=4):
    from diffren.runtime.io.formats import Camera

    gb, _ = _scene(F, H, W, seed)
    cams = [Camera(40.0, np.eye(4)) for _ in range(F)]
    return gb, cams


def test_zero_residual_decoder_renders_the_classic_composite(guided_bundles):
    """The guided decoder starts at the classic image: with its residual at zero, render()
    returns the composite hint of the env map at the caller's exposure (through the
    normalisation and back), up to the 1/1024 cap of the display-space round trip."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["init"], threads=1))
    assert r.frame_decoder == "guided" and r.exposure_reference == 0.5
    gb, cams = _render_inputs()
    env = _env(seed=5)
    out = r.render(gb, env, cams, None, steps=1, seed=0)
    h = Hm.radiance_hints(gb, env, np.stack([c.cam_to_world for c in cams]), 40.0, None, gb["alpha"])
    np.testing.assert_allclose(tonemap(out), tonemap(h["composite"]), atol=2e-5)
    stages = [s for s, _ in r.timings]
    assert "render: radiance hints" in stages and "render: guided decode" in stages
    assert "render: vae decode" not in stages


@pytest.mark.parametrize("k", [1e-4, 1e-2, 1e2, 1e4])
def test_render_is_exposure_equivariant(guided_bundles, k):
    """render(k·E) = k·render(E): the networks see the same normalised map whatever k is."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["random"], threads=1))
    gb, cams = _render_inputs()
    env = _env(seed=6)
    ref = r.render(gb, env, cams, None, steps=2, seed=1)
    got = r.render(gb, env * np.float32(k), cams, None, steps=2, seed=1) / np.float32(k)
    # compared where every score is computed, the display space: near the decoder's saturation
    # (1/(1 − y)) a float32 rounding of y is amplified a thousandfold in linear radiance
    np.testing.assert_allclose(tonemap(got), tonemap(ref), atol=2e-5)
    # the VAE frame decoder is normalised the same way
    rv = Renderer(load_bundle(guided_bundles["random"], threads=1), frame_decoder="vae")
    a = rv.render(gb, env, cams, None, steps=2, seed=1)
    b = rv.render(gb, env * np.float32(k), cams, None, steps=2, seed=1) / np.float32(k)
    np.testing.assert_allclose(tonemap(b), tonemap(a), atol=2e-5)


def test_a_sun_1e5_times_the_sky_renders_finite(guided_bundles):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["random"], threads=1))
    gb, cams = _render_inputs()
    env = np.full((16, 32, 3), 0.05, np.float32)
    env[3, 9] = 0.05 * 1e5
    out = r.render(gb, env, cams, None, steps=2, seed=0)
    assert np.all(np.isfinite(out)) and out.min() >= 0.0
    out2 = r.render(gb, env * np.float32(1e4), cams, None, steps=2, seed=0) / np.float32(1e4)
    np.testing.assert_allclose(tonemap(out2), tonemap(out), atol=2e-5)


def test_frame_decoder_choice_and_errors(guided_bundles, bundle_dir):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.errors import DiffrenError
    from diffren.runtime.pipelines.renderer import Renderer

    assert Renderer(load_bundle(bundle_dir, threads=1)).frame_decoder == "vae"  # no graph: the VAE
    with pytest.raises(DiffrenError, match="no guided_decoder graph"):
        Renderer(load_bundle(bundle_dir, threads=1), frame_decoder="guided")
    with pytest.raises(DiffrenError, match="frame decoder must be one of"):
        Renderer(load_bundle(guided_bundles["init"], threads=1), frame_decoder="bilinear")


def test_hints_beside_the_encoders_keep_the_inputs_own_errors(guided_bundles):
    """The hints run on a worker thread while the G-buffers are encoded: a bad input still gets
    the encoder side's clear error (not a worker's), and the next render is unaffected."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.errors import DiffrenError
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(guided_bundles["random"], threads=1))
    gb, cams = _render_inputs()
    env = _env(seed=7)
    ref = r.render(gb, env, cams, None, steps=1, seed=0)
    bad = dict(gb, albedo=np.full_like(gb["albedo"], np.nan))
    with pytest.raises(DiffrenError, match="albedo"):
        r.render(bad, env, cams, None, steps=1, seed=0)
    flat = dict(gb, normal=gb["normal"][..., :2])  # two channels: the hints' numpy fails on it too
    with pytest.raises(DiffrenError, match="normal"):
        r.render(flat, env, cams, None, steps=1, seed=0)
    np.testing.assert_array_equal(r.render(gb, env, cams, None, steps=1, seed=0), ref)


def test_a_noisy_convex_surface_does_not_shadow_itself():
    """Shadow acne (runtime/shading/visibility.py START_PX): a convex body cannot occlude light arriving above its own
    horizon, so a lone sphere's visibility is 1 but where screen-space tracing is blind (rays that pass
    behind its unseen back near the silhouette). With depth noise of 0.3 % (an estimated depth buffer is
    never exact) a ray tested against its own pixel neighbourhood found the noisy surface in front of it:
    10–14 % of the sphere's pixels came out below 0.9 at every quality before the start offset."""
    from diffren.runtime.shading.classic import camera_rays

    H = W = 64
    d = camera_rays(H, W, 40.0)
    c, R = np.array([0.0, 0.0, -3.0]), 0.8
    b = d @ c
    disc = b * b - (c @ c - R * R)
    on = disc > 0
    P = d * (b - np.sqrt(np.maximum(disc, 0)))[..., None]
    z = (-P[..., 2] * on) * (1 + 0.003 * np.random.default_rng(1).standard_normal((H, W)))
    gb = {"normal": ((P - c) / R * on[..., None])[None].astype(np.float32),
          "depth": (z * on)[None, ..., None].astype(np.float32),
          "albedo": np.full((1, H, W, 3), 0.5, np.float32), "alpha": on[None, ..., None].astype(np.float32)}
    env = (np.random.default_rng(0).random((16, 32, 3)) + 0.5).astype(np.float32)  # light from everywhere
    for q in (Hm.HintQuality(12, 12), Hm.HintQuality(12, 24), Hm.HintQuality(24, 48)):
        vis = Hm.radiance_hints(gb, env, np.eye(4)[None], 40.0, None, gb["alpha"], quality=q)["visibility"][0, ..., 0]
        assert np.mean(vis[on] < 0.9) < 0.01, (q, np.mean(vis[on] < 0.9))
