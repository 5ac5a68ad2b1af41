"""The static-scene stage (runtime/temporal.py): one value per still pixel, moving pixels kept, and
when decompose / the CLI apply it (auto: known identical cameras; never footage's identity ones)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from diffren.runtime import cli
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS, Camera, read_clip
from diffren.runtime.pipelines.renderer import Renderer
from diffren.runtime.stages.temporal import StaticScene
from diffren.runtime.geometry import cameras_static
from conftest import make_clip

F, H, W = 5, 24, 16


def _scene(rng, moving=True):
    """Unpremultiplied buffers of a static floor seen by a fixed camera, with per-frame estimation
    noise, and (``moving``) a box that slides one pixel per frame across the middle rows."""
    n = np.broadcast_to(np.float32([0.0, 0.8, 0.6]), (F, H, W, 3)).copy()
    d = np.full((F, H, W, 1), 1.8, np.float32)
    alb = np.broadcast_to(np.float32([0.6, 0.5, 0.4]), (F, H, W, 3)).copy()
    box = np.zeros((F, H, W), bool)
    if moving:
        for f in range(F):
            box[f, 8:14, 2 + f:7 + f] = True
        n[box], d[box], alb[box] = [0.0, 0.0, 1.0], 1.1, [0.9, 0.1, 0.1]
    bufs = {"albedo": alb + rng.normal(scale=0.02, size=alb.shape).astype(np.float32),
            "normal": n + rng.normal(scale=0.02, size=n.shape).astype(np.float32),
            "depth": d + rng.normal(scale=0.005, size=d.shape).astype(np.float32),
            "roughness": rng.uniform(0.4, 0.6, size=(F, H, W, 1)).astype(np.float32)}
    return bufs, box


def test_still_pixels_get_their_temporal_median_and_moving_ones_keep_theirs():
    rng = np.random.default_rng(0)
    bufs, box = _scene(rng)
    out, frac = StaticScene()(bufs, None)
    swept = box.any(axis=0) & ~box.all(axis=0)  # the box's own middle columns are box in every frame: still
    still = ~swept
    assert 0.5 < frac < 1.0 and abs(frac - still.mean()) < 0.05
    for name, v in out.items():
        # every frame identical where still (normals: in direction; their length is each frame's own)
        w = v / np.linalg.norm(v, axis=-1, keepdims=True) if name == "normal" else v
        np.testing.assert_allclose(w[:, still], np.broadcast_to(w[:1, still], w[:, still].shape), atol=1e-6,
                                   err_msg=name)
        # the pixels the box sweeps are as estimated, frame by frame
        np.testing.assert_array_equal(v[:, swept], bufs[name][:, swept])
    np.testing.assert_allclose(out["albedo"][0, still], np.median(bufs["albedo"][:, still], axis=0), atol=1e-6)
    # normals: the median direction, at each frame's own length
    n = out["normal"][:, still]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), np.linalg.norm(bufs["normal"][:, still], axis=-1), rtol=1e-5)


def test_median_is_closer_to_the_truth_than_the_frames():
    rng = np.random.default_rng(1)
    bufs, _ = _scene(rng, moving=False)
    out, frac = StaticScene()(bufs, None)
    assert frac == 1.0
    truth = np.float32([0.6, 0.5, 0.4])
    assert np.abs(out["albedo"] - truth).mean() < 0.6 * np.abs(bufs["albedo"] - truth).mean()


def test_uncovered_pixels_and_one_frame_are_left_alone():
    rng = np.random.default_rng(2)
    bufs, _ = _scene(rng, moving=False)
    alpha = np.ones((F, H, W, 1), np.float32)
    alpha[2, :4] = 0.0  # the top rows are uncovered in one frame
    out, _ = StaticScene()(bufs, alpha)
    np.testing.assert_array_equal(out["albedo"][:, :4], bufs["albedo"][:, :4])
    assert np.all(out["albedo"][:, 4:] == out["albedo"][:1, 4:])
    one = {k: v[:1] for k, v in bufs.items()}
    got, frac = StaticScene()(one, None)
    assert frac == 0.0 and all(np.array_equal(got[k], one[k]) for k in one)


def test_cameras_static():
    c = np.eye(4)
    moved = c.copy()
    moved[0, 3] = 0.1
    assert cameras_static([Camera(40.0, c), Camera(40.0, c.copy())])
    assert not cameras_static([Camera(40.0, c), Camera(40.0, moved)])
    assert not cameras_static([Camera(40.0, c), Camera(50.0, c)])  # zoom
    assert not cameras_static([Camera(40.0, c)]) and not cameras_static(None)
    assert cameras_static(np.stack([c, c])) and not cameras_static(np.stack([c, moved]))


@pytest.fixture(scope="module")
def renderer(bundle_dir, ort_cache_dir):
    return Renderer(load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir))


def _frames_equal(gb, name):
    v = gb[name]
    return bool(np.all(v == v[:1]))


def test_decompose_applies_it_only_where_asked(renderer):
    rgb = (np.random.default_rng(3).random((3, 32, 24, 3)) * 4).astype(np.float32)
    still = [Camera(40.0, np.eye(4))] * 3
    moving = []
    for k in range(3):  # a dolly along x
        m = np.eye(4)
        m[0, 3] = 0.1 * k
        moving.append(Camera(40.0, m))
    alpha = np.ones((3, 32, 24, 1), np.float32)
    off = renderer.decompose(rgb, GBUFFERS, det=True, alpha=alpha, static_scene="off", cameras=still)
    on = renderer.decompose(rgb, GBUFFERS, det=True, alpha=alpha, static_scene="on")
    auto_still = renderer.decompose(rgb, GBUFFERS, det=True, alpha=alpha, cameras=still)
    auto_moving = renderer.decompose(rgb, GBUFFERS, det=True, alpha=alpha, cameras=moving)
    auto_none = renderer.decompose(rgb, GBUFFERS, det=True, alpha=alpha)
    assert renderer.decomposer.static_fraction is None  # no cameras: auto did not run it
    assert not _frames_equal(off, "albedo")  # random frames: the tiny model's estimates differ per frame
    for b in GBUFFERS:
        np.testing.assert_array_equal(auto_moving[b], off[b])
        np.testing.assert_array_equal(auto_none[b], off[b])
        np.testing.assert_array_equal(auto_still[b], on[b])
    # where the stage ran, each still pixel is one value over the clip
    got, frac = StaticScene()({b: off[b] for b in GBUFFERS}, alpha)
    for b in GBUFFERS:
        np.testing.assert_allclose(on[b], got[b], atol=1e-6)
    with pytest.raises(DiffrenError, match="static_scene"):
        renderer.decompose(rgb, GBUFFERS, det=True, static_scene="sometimes")


def test_cli_auto_uses_the_clips_cameras_and_records_it(bundle_dir, tmp_path):
    clip = make_clip(tmp_path / "clip", frames=3, alpha=True)  # a moving camera
    out = tmp_path / "d"
    assert cli.main(["decompose", str(clip), "--out", str(out), "--bundle", str(bundle_dir), "--det"]) == 0
    assert "static_scene" not in json.loads((out / "clip.json").read_text())["diffren"]
    # the same clip from a tripod: auto applies the stage, and clip.json says how much it held
    c = read_clip(clip)
    meta = json.loads((clip / "clip.json").read_text())
    for cam in meta["cameras"]:
        cam["cam_to_world"] = meta["cameras"][0]["cam_to_world"]
    (clip / "clip.json").write_text(json.dumps(meta))
    out2 = tmp_path / "d2"
    assert cli.main(["decompose", str(clip), "--out", str(out2), "--bundle", str(bundle_dir), "--det"]) == 0
    rec = json.loads((out2 / "clip.json").read_text())["diffren"]["static_scene"]
    assert 0.0 <= rec["still_pixels"] <= 1.0
    got = read_clip(out2)
    assert c.frames == got.frames
    out3 = tmp_path / "d3"
    assert cli.main(["decompose", str(clip), "--out", str(out3), "--bundle", str(bundle_dir), "--det",
                     "--static-scene", "off"]) == 0
    assert "static_scene" not in json.loads((out3 / "clip.json").read_text())["diffren"]
