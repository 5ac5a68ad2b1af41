"""The albedo gain from the clip's own light (runtime/albedo_gain.py, ``--albedo-gain env``): frames made by
the classic renderer from known buffers give back exactly the gains a wrongly scaled albedo needs, frames the
renders cannot explain leave the albedo alone, and the stage runs only when asked, with the clip's env map."""
from __future__ import annotations

import json

import numpy as np
import pytest

from diffren.runtime import cli
from diffren.runtime.stages.albedo_gain import AlbedoGain
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS, Camera
from diffren.runtime.shading.hints import preview_render
from diffren.runtime.pipelines.renderer import Renderer
from conftest import make_clip

F, H, W = 2, 32, 40


def _scene(rng, metal: bool = True):
    """Known buffers: a bulge of normals toward the camera, a depth plane, random albedo in [0.1, 0.45]
    and roughness, a metal stripe on the right; identity cameras and a random env map."""
    y, x = np.mgrid[0:H, 0:W]
    u, v = (x - W / 2) / (W / 2), (y - H / 2) / (H / 2)
    n = np.stack([0.6 * u, -0.6 * v, np.ones_like(u)], -1)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    gb = {"normal": np.broadcast_to(n, (F, H, W, 3)).astype(np.float32),
          "albedo": rng.uniform(0.1, 0.45, (F, H, W, 3)).astype(np.float32),
          "roughness": rng.uniform(0.3, 0.9, (F, H, W, 1)).astype(np.float32),
          "metallic": np.broadcast_to(((x > 0.75 * W) * float(metal))[..., None], (F, H, W, 1)).astype(np.float32),
          "depth": np.full((F, H, W, 1), 2.0, np.float32),
          "alpha": np.ones((F, H, W, 1), np.float32)}
    cams = [Camera(40.0, np.eye(4)) for _ in range(F)]
    env = rng.uniform(0.2, 2.0, (16, 32, 3)).astype(np.float32)
    return gb, cams, env


def test_gains_of_a_wrongly_scaled_albedo_are_recovered():
    """The classic composite is linear in the albedo (diffuse and the metals' F0), so frames it rendered from
    the true buffers give each channel's ratio 1/s at every pixel of an estimate scaled by s."""
    rng = np.random.default_rng(0)
    gb, cams, env = _scene(rng)
    frames = preview_render(gb, env, cams)
    s = np.float32([0.5, 2.0, 1.25])  # a wrong colour as well as a wrong scale
    est = dict(gb, albedo=gb["albedo"] * s)
    out, gains = AlbedoGain()(est, frames, env, cams)  # the default: a gain per channel
    np.testing.assert_allclose(gains, 1.0 / s, rtol=1e-3)
    np.testing.assert_allclose(out["albedo"], gb["albedo"], atol=2e-3)
    for b in GBUFFERS:  # only the albedo changes
        if b != "albedo":
            assert out[b] is est[b]
    one, g1 = AlbedoGain(per_channel=False)(dict(gb, albedo=gb["albedo"] * 2.0), frames, env, cams)
    np.testing.assert_allclose(g1, [0.5] * 3, rtol=1e-3)  # one gain for all three channels
    np.testing.assert_allclose(one["albedo"], gb["albedo"], atol=2e-3)


def test_per_pixel_errors_within_the_limit_are_recovered_and_beyond_it_moved_by_the_limit():
    """An estimate wrong by a channel gain and, on 40 % of its pixels, by a per-pixel factor: the gain
    is the median's (the other 60 % agree), and each pixel's residual ratio then corrects factors within
    [1/pixel_limit, pixel_limit] exactly and moves the others by exactly the limit."""
    rng = np.random.default_rng(4)
    gb, cams, env = _scene(rng)
    frames = preview_render(gb, env, cams)
    s = np.float32([0.5, 1.25, 1.1])  # the estimate stays ≤ 1 (the renderer's albedo range)
    m = rng.choice(np.float32([0.8, 1.25, 1.6, 0.5]), size=(F, H, W, 1))
    m = np.where(rng.random((F, H, W, 1)) < 0.6, np.float32(1.0), m).astype(np.float32)
    est = dict(gb, albedo=gb["albedo"] * s * m)
    out, gains = AlbedoGain(pixel_limit=1.5)(est, frames, env, cams)
    np.testing.assert_allclose(gains, 1.0 / s, rtol=1e-3)
    want = gb["albedo"] * m / np.clip(m, 1 / 1.5, 1.5)  # within the limit: the truth; beyond: m / limit of it
    np.testing.assert_allclose(out["albedo"], want, rtol=3e-3, atol=1e-4)
    only, _ = AlbedoGain(pixel_limit=None)(est, frames, env, cams)  # the gain alone keeps the per-pixel error
    np.testing.assert_allclose(only["albedo"], gb["albedo"] * m, rtol=3e-3, atol=1e-4)
    with pytest.raises(DiffrenError, match="pixel_limit"):
        AlbedoGain(pixel_limit=1.0)


def test_the_gain_keeps_the_albedo_in_range():
    rng = np.random.default_rng(1)
    gb, cams, env = _scene(rng, metal=False)
    frames = preview_render(dict(gb, albedo=np.clip(gb["albedo"] * 3.0, 0, 1)), env, cams)
    half = dict(gb, alpha=np.full((F, H, W, 1), 0.8, np.float32))
    half["albedo"] = gb["albedo"] * 0.8  # premultiplied by a coverage of 0.8
    out, gains = AlbedoGain()(half, frames, env, cams)
    assert all(g is not None and g > 1.5 for g in gains)
    assert out["albedo"].max() <= 0.8 + 1e-6 and out["albedo"].min() >= 0.0


def test_frames_the_renders_cannot_explain_leave_the_albedo_alone():
    rng = np.random.default_rng(2)
    gb, cams, env = _scene(rng)
    frames = preview_render(gb, env, cams) * 1000.0  # a gain far outside the range
    out, gains = AlbedoGain()(gb, frames, env, cams)
    assert gains == [None, None, None]
    np.testing.assert_array_equal(out["albedo"], gb["albedo"])
    few = dict(gb, alpha=np.zeros((F, H, W, 1), np.float32))  # nothing covered: nothing to fit on
    assert AlbedoGain().fit(few, frames, env, cams) == [None, None, None]
    with pytest.raises(DiffrenError, match="albedo and the normals"):
        AlbedoGain().fit({"albedo": gb["albedo"]}, frames, env, cams)


@pytest.fixture(scope="module")
def renderer(bundle_dir, ort_cache_dir):
    return Renderer(load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir))


def test_decompose_applies_it_only_when_asked(renderer):
    rng = np.random.default_rng(3)
    gb, cams, env = _scene(rng)
    rgb = preview_render(gb, env, cams)
    base = renderer.decompose(rgb, GBUFFERS, det=True, cameras=cams)
    assert renderer.albedo_gains is None
    got = renderer.decompose(rgb, GBUFFERS, det=True, cameras=cams, albedo_gain="env", env=env)
    assert renderer.albedo_gains is not None and len(renderer.albedo_gains) == 3
    want = AlbedoGain()(base, rgb, env, cams)[0]
    for b in GBUFFERS:
        np.testing.assert_array_equal(got[b], want[b])  # the last stage, on the default decomposition
    with pytest.raises(DiffrenError, match="own env map"):
        renderer.decompose(rgb, GBUFFERS, det=True, albedo_gain="env")
    with pytest.raises(DiffrenError, match="albedo_gain"):
        renderer.decompose(rgb, GBUFFERS, det=True, albedo_gain="on", env=env)
    auto = renderer.decompose(rgb, GBUFFERS, det=True, cameras=cams, albedo_gain="auto", env=env)
    np.testing.assert_array_equal(auto["albedo"], got["albedo"])  # auto: env where the env map is given
    renderer.decompose(rgb, GBUFFERS, det=True, cameras=cams, albedo_gain="auto")
    assert renderer.albedo_gains is None  # … and nothing without it


def test_relight_defaults_to_the_clips_own_light(tmp_path, bundle_dir):
    clip = make_clip(tmp_path / "clip", frames=2, alpha=True)
    env = make_clip(tmp_path / "envclip", frames=2, seed=1) / "env.exr"
    for extra, gains in (([], True), (["--albedo-gain", "none"], False)):
        out = tmp_path / f"r{len(extra)}"
        assert cli.main(["relight", str(clip), "--env", str(env), "--out", str(out), "--bundle", str(bundle_dir),
                         "--det", *extra]) == 0
        assert ("albedo_gain" in json.loads((out / "clip.json").read_text())["diffren"]) == gains
    bare = make_clip(tmp_path / "bare", frames=2, env=False)  # no own env map: auto does nothing
    out = tmp_path / "rb"
    assert cli.main(["relight", str(bare), "--env", str(env), "--out", str(out), "--bundle", str(bundle_dir),
                     "--det"]) == 0
    assert "albedo_gain" not in json.loads((out / "clip.json").read_text())["diffren"]


def test_cli_records_the_gains_and_refuses_a_clip_without_env(tmp_path, bundle_dir, capsys):
    clip = make_clip(tmp_path / "clip", frames=2, alpha=True)
    out = tmp_path / "d"
    assert cli.main(["decompose", str(clip), "--out", str(out), "--bundle", str(bundle_dir), "--det",
                     "--albedo-gain", "env"]) == 0
    rec = json.loads((out / "clip.json").read_text())["diffren"]["albedo_gain"]
    assert len(rec["gains_rgb"]) == 3
    bare = make_clip(tmp_path / "bare", frames=2, env=False)
    assert cli.main(["decompose", str(bare), "--out", str(tmp_path / "e"), "--bundle", str(bundle_dir), "--det",
                     "--albedo-gain", "env"]) != 0
    assert "own env map" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_source_env_gives_clips_without_their_own_light_the_gain(tmp_path, bundle_dir, capsys):
    """--source-env: the light the frames were captured under (footage has none of its own); the gain is
    fitted against it, auto uses it, clip.json names it, and with --albedo-gain none it is refused."""
    bare = make_clip(tmp_path / "bare", frames=2, env=False)
    light = make_clip(tmp_path / "envclip", frames=2, seed=1) / "env.exr"
    out = tmp_path / "r"
    assert cli.main(["relight", str(bare), "--env", str(light), "--source-env", str(light), "--out", str(out),
                     "--bundle", str(bundle_dir), "--det"]) == 0
    rec = json.loads((out / "clip.json").read_text())["diffren"]["albedo_gain"]
    assert rec["light"] == str(light) and len(rec["gains_rgb"]) == 3 and rec["pixel_limit"] == 1.5
    d = tmp_path / "d"
    assert cli.main(["decompose", str(bare), "--out", str(d), "--bundle", str(bundle_dir), "--det",
                     "--albedo-gain", "env", "--source-env", str(light)]) == 0
    assert json.loads((d / "clip.json").read_text())["diffren"]["albedo_gain"]["light"] == str(light)
    assert cli.main(["decompose", str(bare), "--out", str(tmp_path / "n"), "--bundle", str(bundle_dir), "--det",
                     "--source-env", str(light)]) != 0  # decompose's default is none: the light would do nothing
    assert "does nothing with --albedo-gain none" in capsys.readouterr().err


def test_edit_fits_the_gain_where_it_estimates_the_albedo(tmp_path, bundle_dir):
    """edit re-renders the estimate like relight, so it takes the same default (auto: the clip's own light)."""
    clip = make_clip(tmp_path / "clip", frames=2, alpha=True, gbuffers=False)  # R,G,B only: edit decomposes
    for extra, gains in (([], True), (["--albedo-gain", "none"], False)):
        out = tmp_path / f"e{len(extra)}"
        assert cli.main(["edit", str(clip), "--out", str(out), "--roughness", "0.2", "--bundle", str(bundle_dir),
                         "--det", *extra]) == 0
        rec = json.loads((out / "clip.json").read_text())["diffren"]
        assert ("albedo_gain" in rec) == gains and rec["materials"] == {"roughness": 0.2}
    given = make_clip(tmp_path / "given", frames=2, alpha=True)  # its own albedo and normals: nothing to correct
    assert cli.main(["edit", str(given), "--out", str(tmp_path / "g"), "--roughness", "0.2", "--bundle",
                     str(bundle_dir), "--det"]) == 0
    assert "albedo_gain" not in json.loads((tmp_path / "g" / "clip.json").read_text())["diffren"]
    assert cli.main(["edit", str(given), "--out", str(tmp_path / "h"), "--roughness", "0.2", "--bundle",
                     str(bundle_dir), "--det", "--albedo-gain", "env"]) != 0
