"""The level-floor stage (runtime/ground.py): a tilted floor estimate is turned to face world up in
each camera, objects and untrusted frames are left alone, and it runs only where cameras are known."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from diffren.runtime import cli
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS, Camera
from diffren.runtime.stages.ground import FloorPlaneDepth, LevelFloor, WORLD_UP, floor_mask, rotation_between
from diffren.runtime.geometry import camera_rotations
from diffren.runtime.pipelines.renderer import Renderer
from conftest import make_clip

F, H, W = 3, 48, 40


def _pitched(p_deg: float) -> np.ndarray:
    """cam_to_world rotation of a camera pitched down by ``p_deg`` (world +Y up, DESIGN §3.3)."""
    p = np.radians(p_deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), np.sin(p)], [0.0, -np.sin(p), np.cos(p)]])


def _scene(pitches, bias_deg, rng):
    """True floor normals of cameras pitched by ``pitches`` and an estimate turned by ``bias_deg``
    about the camera's x axis with noise, plus a box side facing the camera in the middle."""
    Rs = np.stack([_pitched(p) for p in pitches])
    truth = np.stack([np.broadcast_to(R.T @ WORLD_UP, (H, W, 3)) for R in Rs])
    t = np.radians(bias_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    est = truth @ Rx.T + rng.normal(scale=0.03, size=truth.shape)
    box = np.zeros(truth.shape[:3], bool)
    box[:, 16:32, 12:28] = True
    est[box] = [0.0, 0.0, 1.0]
    truth = truth.copy()
    truth[box] = [0.0, 0.0, 1.0]
    est = est / np.linalg.norm(est, axis=-1, keepdims=True)
    return truth, est.astype(np.float32), box, Rs


def _err(a, b, m):
    return float(np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))[m].mean())


def test_world_up_in_a_pitched_camera():
    R = _pitched(30.0)
    np.testing.assert_allclose(R.T @ WORLD_UP, [0.0, np.cos(np.radians(30)), np.sin(np.radians(30))], atol=1e-12)
    assert np.allclose(R @ R.T, np.eye(3))


def test_a_tilted_floor_is_levelled_and_the_objects_kept():
    rng = np.random.default_rng(0)
    truth, est, box, Rs = _scene([10.0, 30.0, 50.0], 12.0, rng)
    cover = np.ones(box.shape, bool)
    out, turns = LevelFloor()(est, cover, Rs)
    floor = ~box
    assert _err(est, truth, floor) > 10.0
    assert _err(out, truth, floor) < 3.0  # what is left is the estimate's own noise
    np.testing.assert_array_equal(out[box], est[box])
    assert all(t is not None and abs(t - 12.0) < 2.0 for t in turns)
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), np.linalg.norm(est, axis=-1), rtol=1e-5)  # lengths kept


def test_the_levelled_floor_is_one_plane_and_keeps_its_coverage():
    """flatten (the default): every turned floor pixel points exactly along world up in its camera,
    at its own length (the estimated coverage it carries); flatten=False keeps the turned noise."""
    rng = np.random.default_rng(4)
    truth, est, box, Rs = _scene([10.0, 30.0, 50.0], 12.0, rng)
    length = rng.uniform(0.6, 1.0, size=est.shape[:3] + (1,)).astype(np.float32)
    est = est * length
    cover = np.ones(box.shape, bool)
    out, turns = LevelFloor()(est, cover, Rs)
    kept, _ = LevelFloor(flatten=False)(est, cover, Rs)
    floor = ~box
    for f, R in enumerate(Rs):
        up = R.T @ WORLD_UP
        np.testing.assert_allclose(out[f][floor[f]], length[f][floor[f]] * up, atol=1e-6)
    unit = lambda n: n / np.linalg.norm(n, axis=-1, keepdims=True)  # noqa: E731
    assert _err(unit(out), truth, floor) < 1e-2 < 1.0 < _err(unit(kept), truth, floor)  # the noise goes only when flattened
    np.testing.assert_array_equal(out[box], est[box])
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), np.linalg.norm(est, axis=-1), rtol=1e-5)


def test_frames_it_cannot_trust_are_left_alone():
    rng = np.random.default_rng(1)
    truth, est, box, Rs = _scene([30.0], 40.0, rng)  # farther from level than max_turn_deg
    out, turns = LevelFloor(max_turn_deg=25.0)(est, np.ones(box.shape, bool), Rs)
    np.testing.assert_array_equal(out, est)
    assert turns == [None]
    facing = np.broadcast_to(np.float32([0.0, 0.0, 1.0]), est.shape).copy()  # no upward surface at all
    out, turns = LevelFloor()(facing, np.ones(box.shape, bool), Rs)
    np.testing.assert_array_equal(out, facing)
    assert turns == [None]


def test_rotation_between():
    rng = np.random.default_rng(2)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = rotation_between(a, b)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
    z = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(rotation_between(z, -z) @ z, -z, atol=1e-9)
    np.testing.assert_allclose(rotation_between(z, z), np.eye(3), atol=1e-12)


def test_floor_mask_finds_the_dominant_upward_orientation():
    rng = np.random.default_rng(3)
    truth, est, box, _ = _scene([30.0], 0.0, rng)
    mask, means = floor_mask(est, np.ones(box.shape, bool))
    assert not (mask & box).any() and (mask == ~box).mean() > 0.99
    assert np.degrees(np.arccos(np.dot(means[0], truth[0, 0, 0]))) < 1.0


def _floor_depth(R: np.ndarray, fov: float, height: float = 1.5) -> np.ndarray:
    """View depth ``[H, W]`` of the level floor y = 0 seen from a camera ``height`` above it (0 where
    the ray misses it)."""
    from diffren.runtime.shading.classic import camera_rays

    d = camera_rays(H, W, fov)
    nd = d @ (R.T @ WORLD_UP)
    t = np.where(nd < -1e-6, height / np.maximum(-nd, 1e-9), 0.0)  # ray distance to the floor
    return t * -d[..., 2]


def test_floor_plane_depth_recovers_the_plane_and_keeps_the_rest():
    """An estimate that is an affine image of the true floor depth plus noise, with a box in front:
    the fit puts the floor back on the plane (up to the same affine map), the box is untouched, and
    a frame whose 'floor' gets nearer with distance is left alone."""
    rng = np.random.default_rng(3)
    Rs = np.stack([_pitched(p) for p in (25.0, 35.0, 30.0)])
    fov = 45.0
    z_true = np.stack([_floor_depth(R, fov) for R in Rs])
    floor = z_true > 0
    a, b = 0.2, 0.9  # the estimate's own (unknown) scale and shift
    est = np.where(floor, a * z_true + b + rng.normal(scale=0.03, size=z_true.shape), 0.0)
    box = np.zeros(floor.shape, bool)
    box[:, 30:40, 14:26] = True
    est[box] = 1.2
    est[2][floor[2]] = 3.0 - est[2][floor[2]]  # frame 2: depth that falls with distance
    mask = floor & ~box
    out, fits = FloorPlaneDepth()(est[..., None].astype(np.float32), mask, Rs, [fov] * 3)
    assert fits[0] is not None and fits[1] is not None and fits[2] is None
    for f in (0, 1):
        m = mask[f]
        ref = a * z_true[f][m] + b
        assert np.abs(out[f, ..., 0][m] - ref).mean() < 0.3 * np.abs(est[f][m] - ref).mean()
    np.testing.assert_array_equal(out[box], est[box][:, None].astype(np.float32))
    np.testing.assert_array_equal(out[2], est[2][..., None].astype(np.float32))


def test_camera_rotations():
    c = np.eye(4)
    c[:3, :3] = _pitched(20.0)
    np.testing.assert_allclose(camera_rotations([Camera(40.0, c)] * 2, 2), np.stack([_pitched(20.0)] * 2))
    assert camera_rotations(None, 2) is None and camera_rotations([Camera(40.0, c)], 2) is None


@pytest.fixture(scope="module")
def renderer(bundle_dir, ort_cache_dir):
    return Renderer(load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir))


def test_decompose_levels_the_floor_only_with_cameras(renderer):
    rgb = (np.random.default_rng(4).random((F, 32, 24, 3)) * 4).astype(np.float32)
    cams = [Camera(40.0, np.eye(4))] * F
    base = renderer.decompose(rgb, GBUFFERS, det=True, static_scene="off")
    assert renderer.decomposer.floor_turns is None  # no cameras: auto does nothing
    off = renderer.decompose(rgb, GBUFFERS, det=True, static_scene="off", cameras=cams, level_floor="off")
    assert renderer.decomposer.floor_turns is None
    on = renderer.decompose(rgb, GBUFFERS, det=True, static_scene="off", cameras=cams)
    assert len(renderer.decomposer.floor_turns) == F
    for b in GBUFFERS:
        np.testing.assert_array_equal(base[b], off[b])
        if b not in ("normal", "depth"):  # only the floor's normals and depth may change
            np.testing.assert_array_equal(on[b], off[b])
    with pytest.raises(DiffrenError, match="level_floor"):
        renderer.decompose(rgb, GBUFFERS, det=True, level_floor="on")


def test_cli_never_levels_footage(tmp_path, bundle_dir):
    import cv2

    png = tmp_path / "frame.png"
    cv2.imwrite(str(png), np.full((32, 32, 3), 128, np.uint8))
    assert cli._level_floor(argparse.Namespace(clip=png, level_floor="auto")) == "off"
    clip = make_clip(tmp_path / "clip", frames=2, alpha=True)
    assert cli._level_floor(argparse.Namespace(clip=clip, level_floor="auto")) == "auto"
    assert cli._level_floor(argparse.Namespace(clip=clip, level_floor="off")) == "off"
    out = tmp_path / "d"
    assert cli.main(["decompose", str(clip), "--out", str(out), "--bundle", str(bundle_dir), "--det"]) == 0
    rec = json.loads((out / "clip.json").read_text())["diffren"]["level_floor"]
    assert len(rec["turn_deg"]) == 2
