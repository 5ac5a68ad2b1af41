"""Footage in (issue 13): videos, image folders / globs, single images at any resolution;
guided upsampling back to the input's size; relight controls (--rotate, --spin,
--env-exposure, LDR panoramas); bad input (one line, no output)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import make_clip
from diffren.runtime import cli
from diffren.runtime.io import footage as FT
from diffren.runtime.encodings import resample_env, rotation_y, srgb_decode
from diffren.runtime.shading.envcontrols import compose_env_to_world, ldr_to_hdr, read_env_any, user_rotations
from diffren.runtime.errors import ClipError
from diffren.runtime.io.formats import Camera, Clip, read_clip, write_clip, write_env, write_exr

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _ort_cache(monkeypatch, ort_cache_dir):
    monkeypatch.setenv("DIFFREN_ORT_CACHE", str(ort_cache_dir))


def run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def scene_frame(h: int, w: int, i: int = 0) -> np.ndarray:
    """An 8-bit BGR frame with sharp-edged shapes (moving with i)."""
    import cv2

    f = np.full((h, w, 3), 70, np.uint8)
    cv2.rectangle(f, (int(w * 0.6), int(h * 0.15)), (int(w * 0.9), int(h * 0.85)), (200, 60, 40), -1)
    cv2.circle(f, (int(w * (0.2 + 0.03 * i)), h // 2), max(2, h // 4), (30, 190, 240), -1)
    return f


def write_video(path: Path, frames: int, w: int, h: int, fps: float = 12.0) -> Path:
    import cv2

    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    for i in range(frames):
        vw.write(scene_frame(h, w, i))
    vw.release()
    return path


def write_pngs(folder: Path, frames: int, w: int, h: int, names=None) -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        name = names[i] if names else f"f_{i:03d}.png"
        cv2.imwrite(str(folder / name), scene_frame(h, w, i))
    return folder


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return write_video(tmp_path_factory.mktemp("vid") / "clip.mp4", 12, 320, 180)


@pytest.fixture(scope="module")
def hdr_env(tmp_path_factory):
    p = tmp_path_factory.mktemp("env") / "map.hdr"
    write_env(p, (np.random.default_rng(3).random((16, 32, 3)) * 4 + 0.1).astype(np.float32))
    return p


# --------------------------------------------------------------------------- reading


def test_is_footage_and_frame_ranges(tmp_path, video):
    clip = make_clip(tmp_path / "c")
    pngs = write_pngs(tmp_path / "p", 2, 32, 24)
    assert FT.is_footage(video) and FT.is_footage(pngs) and FT.is_footage(pngs / "f_000.png")
    assert FT.is_footage(str(pngs / "*.png")) and FT.is_footage(tmp_path / "missing.mov")
    assert not FT.is_footage(clip) and not FT.is_footage(tmp_path / "nope") and not FT.is_footage(tmp_path)
    assert FT.parse_frame_range("2:10:3") == (2, 10, 3) and FT.parse_frame_range("5:") == (5, None, 1)
    assert FT.parse_frame_range(":4") == (0, 4, 1)
    for bad in ("3", "a:b", "5:2", "0:4:0", "-1:3"):
        with pytest.raises(ValueError):
            FT.parse_frame_range(bad)


def test_image_values_are_decoded_to_linear(tmp_path):
    """8/16-bit sRGB decoded by colour-science, EXR linear, --input-transfer, --exposure, grey, alpha."""
    import cv2

    rng = np.random.default_rng(0)
    u8 = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), u8)
    rgb = u8[..., ::-1].astype(np.float64) / 255.0
    c = FT.read_footage(tmp_path / "a.png")
    np.testing.assert_allclose(c.buffers["rgb"][0], srgb_decode(rgb), atol=1e-6)
    assert c.meta["source"]["kind"] == "image" and c.meta["source"]["transfer"] == "srgb"
    c = FT.read_footage(tmp_path / "a.png", transfer="linear", exposure=1.0)
    np.testing.assert_allclose(c.buffers["rgb"][0], 2 * rgb, atol=1e-6)

    u16 = rng.integers(0, 65536, (24, 32), dtype=np.uint16)  # grey, 16 bit
    cv2.imwrite(str(tmp_path / "g.png"), u16)
    src = FT.FootageSource(tmp_path / "g.png")
    f = next(src.frames())
    np.testing.assert_allclose(f, np.repeat(srgb_decode(u16 / 65535.0)[..., None], 3, -1), atol=1e-6)
    assert any("grayscale" in n for n in src.notes)

    rgba = np.dstack([u8, np.full((24, 32), 7, np.uint8)])
    cv2.imwrite(str(tmp_path / "rgba.png"), rgba)
    src = FT.FootageSource(tmp_path / "rgba.png")
    np.testing.assert_allclose(next(src.frames()), srgb_decode(rgb), atol=1e-6)
    assert any("alpha channel dropped" in n for n in src.notes)

    lin = (rng.random((24, 32, 3)) * 5).astype(np.float32)
    write_exr(tmp_path / "h.exr", {"R": lin[..., 0], "G": lin[..., 1], "B": lin[..., 2]})
    c = FT.read_footage(tmp_path / "h.exr")
    np.testing.assert_allclose(c.buffers["rgb"][0], lin, rtol=1e-6)
    assert c.meta["source"]["transfer"] == "linear"


def test_folders_globs_order_and_selection(tmp_path):
    names = [f"shot{i}.png" for i in (1, 2, 10, 3, 0, 11, 4)]
    folder = write_pngs(tmp_path / "seq", len(names), 32, 24, names)
    src = FT.FootageSource(folder)
    assert [p.name for p in src.files] == [f"shot{i}.png" for i in (0, 1, 2, 3, 4, 10, 11)]  # natural order
    assert src.fps == FT.IMAGE_SEQUENCE_FPS
    src = FT.FootageSource(folder, frames=(1, 6, 2))
    assert [src.files[i].name for i in src.indices] == ["shot1.png", "shot3.png", "shot10.png"]
    src = FT.FootageSource(str(folder / "shot1*.png"))
    assert [p.name for p in src.files] == ["shot1.png", "shot10.png", "shot11.png"]
    c = FT.read_footage(folder, max_frames=3)
    assert c.frames == 3 and c.buffers["rgb"].shape == (3, 24, 32, 3)
    assert all(np.allclose(cam.cam_to_world, np.eye(4)) and cam.fov_y_deg == 40.0 for cam in c.cameras)


def test_video_is_streamed(video):
    src = FT.FootageSource(video, frames=(2, None, 3))
    assert (src.width, src.height, src.source_frames, src.fps) == (320, 180, 12, 12.0)
    assert src.indices == [2, 5, 8, 11]
    frames = list(src.frames())
    assert len(frames) == 4 and frames[0].shape == (180, 320, 3) and frames[0].dtype == np.float32
    assert np.all(np.isfinite(frames[0])) and 0 <= frames[0].min() and frames[0].max() <= 1


def test_a_very_long_video_is_refused_without_being_read(tmp_path, monkeypatch):
    """100,000 frames without --max-frames: refused from the container's frame count, before
    any frame past the first is decoded; with --max-frames only those frames are read."""
    import cv2

    p = tmp_path / "long.mp4"
    vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"mp4v"), 24, (16, 16))
    f = np.zeros((16, 16, 3), np.uint8)
    for i in range(100_000):
        vw.write(f)
    vw.release()
    monkeypatch.setattr(FT.FootageSource, "_video_frames", lambda self: pytest.fail("frames decoded"))
    t0 = time.perf_counter()
    with pytest.raises(ClipError, match="100000 frames selected, more than the limit of 240.*--max-frames"):
        FT.FootageSource(p)
    assert time.perf_counter() - t0 < 5
    monkeypatch.undo()
    src = FT.FootageSource(p, max_frames=5)
    t0 = time.perf_counter()
    assert len(list(src.frames())) == 5 and time.perf_counter() - t0 < 5


# --------------------------------------------------------------------------- geometry and upsampling


def test_geometry_pad_and_crop():
    g = FT.plan_geometry(720, 1280, 128, 32, "pad")
    assert (g.work_w, g.work_h, g.out_w, g.out_h, g.fit) == (228, 128, 1280, 720, "pad")
    assert g.to_json()["padded_to"] == [256, 128]
    g = FT.plan_geometry(720, 1280, 128, 32, "crop")
    assert (g.work_w, g.work_h, g.out_w, g.out_h) == (224, 128, 1260, 720) and g.crop == (0, 0, 10, 10)
    assert g.to_work(np.zeros((720, 1280, 3), np.float32)).shape == (128, 224, 3)
    g = FT.plan_geometry(1280, 720, 128, 32, "crop")  # portrait: the height is cropped, fov_y shrinks
    assert (g.work_w, g.work_h, g.out_h) == (128, 224, 1260)
    assert FT.cropped_fov(40.0, 1280, 1260) < 40.0
    g = FT.plan_geometry(48, 64, None, 32)
    assert not g.resized and g.fit == "none"


def _edge_scene(h, w, seed=0):
    """A frame with sharp colour edges and G-buffers whose edges coincide with them."""
    yy, xx = np.mgrid[:h, :w]
    regions = [(xx > 0.37 * w), ((yy - h / 2) ** 2 + (xx - w / 3) ** 2 < (h / 4.3) ** 2)]
    rgb = np.full((h, w, 3), 0.05, np.float32)
    rgb[regions[0]] = (0.8, 0.2, 0.1)
    rgb[regions[1]] = (0.1, 0.6, 0.9)
    rough = np.full((h, w, 1), 0.2, np.float32)
    rough[regions[0]] = 0.9
    rough[regions[1]] = 0.5
    return rgb, rough


def test_guided_upsampling_follows_the_input_edges():
    H, W = 288, 512
    rgb_hr, rough_hr = _edge_scene(H, W)
    g = FT.plan_geometry(H, W, 72, 8)
    rgb_lr = g.to_work(rgb_hr)
    rough_lr = g.to_work(rough_hr)
    gl, gh = FT.display(rgb_lr), FT.display(rgb_hr)
    err = {}
    for m in FT.UPSAMPLERS:
        up = FT.upsample(rough_lr, gl, gh, m)
        assert up.shape == (H, W, 1)
        err[m] = float(np.abs(up - rough_hr).mean())
    assert err["guided"] < 0.5 * err["bilinear"] and err["jbu"] < 0.5 * err["bilinear"], err
    assert err["jbf"] < err["bilinear"], err
    # G-buffers: normals come back unit × A, buffers clamped, nothing outside the coverage
    n = np.dstack([np.sin(np.linspace(0, 3, W))[None].repeat(H, 0), np.zeros((H, W)), np.ones((H, W))])
    n = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    alpha = np.ones((H, W, 1), np.float32)
    alpha[:, :40] = 0
    gb_lr = {"normal": g.to_work(n * alpha), "roughness": rough_lr * g.to_work(alpha), "alpha": g.to_work(alpha)}
    for m in FT.UPSAMPLERS:
        up = FT.upsample_gbuffers(gb_lr, gl, gh, m)
        ln = np.linalg.norm(up["normal"], axis=-1, keepdims=True)
        np.testing.assert_allclose(ln, up["alpha"], atol=1e-4)
        assert np.all(up["roughness"] <= up["alpha"] + 1e-6) and np.all(up["roughness"] >= 0)
        assert np.all(up["normal"][:, :30] == 0) and np.all(up["alpha"][:, :30] == 0)
    # radiance, ratio mode (the default): a relit frame k × the input comes back as k × the input
    for m in FT.UPSAMPLERS:
        k2 = FT.upsample_radiance(2 * rgb_lr, rgb_lr, rgb_hr, m)  # (ε-regularised: exact away from edges)
        np.testing.assert_allclose(k2, 2 * rgb_hr, rtol=0.03, atol=1e-5)
        assert np.abs(k2 - 2 * rgb_hr).mean() < 1e-3 * np.abs(rgb_hr).mean()
    # direct mode: guided upsamplers take the input's edges, bilinear blurs them
    rel = FT.upsample_radiance(rgb_lr, rgb_lr, rgb_hr, "jbu", mode="direct")
    lin = FT.upsample_radiance(rgb_lr, rgb_lr, rgb_hr, "bilinear", mode="direct")
    assert np.abs(rel - rgb_hr).mean() < 0.3 * np.abs(lin - rgb_hr).mean()
    np.testing.assert_allclose(FT.undisplay(FT.display(rgb_hr)), rgb_hr, rtol=1e-4, atol=1e-6)


# --------------------------------------------------------------------------- env controls


def test_rotations_compose_and_spin_returns():
    R = user_rotations(9, None, (90.0, 0.0), 45.0)
    np.testing.assert_allclose(R[0], rotation_y(math.pi / 2), atol=1e-12)
    np.testing.assert_allclose(R[8], R[0], atol=1e-12)  # 8 × 45° = a full turn
    np.testing.assert_allclose(R[4], rotation_y(math.pi) @ R[0], atol=1e-12)
    # elevation about the camera's horizontal axis: a camera turned 90° about +Y has +X → −Z
    cam = np.eye(4)
    cam[:3, :3] = rotation_y(math.pi / 2)
    R = user_rotations(1, cam[None], (0.0, 30.0))[0]
    np.testing.assert_allclose(R @ cam[:3, 0], cam[:3, 0], atol=1e-12)  # the axis is fixed
    np.testing.assert_allclose(R[1, 1], math.cos(math.radians(30)), atol=1e-12)
    # the light behind the subject (−Z) moves up for EL > 0 with the identity camera
    assert (user_rotations(1, None, (0.0, 20.0))[0] @ [0, 0, -1])[1] > 0.3
    base = np.stack([rotation_y(0.1 * f) for f in range(3)])
    out = compose_env_to_world(base, 3, None, (30.0, 10.0), 5.0)
    ref = user_rotations(3, None, (30.0, 10.0), 5.0)
    np.testing.assert_allclose(out, ref @ base, atol=1e-12)
    assert compose_env_to_world(None, 3) is None and compose_env_to_world(base, 3) is base


def test_ldr_panorama_and_env_exposure(tmp_path, hdr_env):
    import cv2

    u8 = np.random.default_rng(1).integers(0, 256, (16, 32, 3), dtype=np.uint8)
    u8[0, 0] = 255
    cv2.imwrite(str(tmp_path / "pano.jpg"), u8, [cv2.IMWRITE_JPEG_QUALITY, 100])
    cv2.imwrite(str(tmp_path / "pano.png"), u8)
    warned = []
    env = read_env_any(tmp_path / "pano.png", warn=warned.append)
    assert len(warned) == 1 and "LDR" in warned[0]
    np.testing.assert_allclose(env, ldr_to_hdr(srgb_decode(u8[..., ::-1] / 255.0)), rtol=1e-5)
    assert env.max() == pytest.approx(63.0)  # a clipped white is capped
    assert read_env_any(tmp_path / "pano.jpg").shape == (16, 32, 3)
    e0, e2 = read_env_any(hdr_env), read_env_any(hdr_env, exposure_ev=2.0)
    np.testing.assert_allclose(e2, 4 * e0, rtol=1e-6)


# --------------------------------------------------------------------------- the CLI


def _one_line_error(code, err, expect):
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1, err
    assert "Traceback" not in err and expect in lines[0], lines[0]


def test_decompose_video_comes_back_at_its_resolution(capsys, tmp_path, bundle_dir, video):
    out = tmp_path / "d"
    code, _, err = run(capsys, "decompose", video, "--out", out, "--bundle", bundle_dir, "--threads", "1")
    assert code == 0, err
    c = read_clip(out)
    assert (c.frames, c.width, c.height) == (12, 320, 180)
    assert set(c.buffers) == {"albedo", "normal", "depth", "roughness", "metallic", "alpha"}
    assert all(np.all(np.isfinite(v)) for v in c.buffers.values())
    ln = np.linalg.norm(c.buffers["normal"], axis=-1, keepdims=True)
    np.testing.assert_allclose(ln, c.buffers["alpha"], atol=2e-3)  # half floats
    meta = json.loads((out / "clip.json").read_text())
    src = meta["source"]
    assert src["kind"] == "video" and src["path"] == str(video) and src["frames"]["count"] == 12
    assert src["camera"].startswith("identity (unknown)") and src["fps"] == 12.0
    assert meta["resize"]["work"] == [228, 128] and meta["resize"]["fit"] == "pad"
    assert meta["resize"]["upsample"] == "jbu" and meta["fps"] == 12.0
    assert all(np.allclose(cam.cam_to_world, np.eye(4)) for cam in c.cameras)
    assert (out / "preview.png").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_relight_video_with_rotation(capsys, tmp_path, bundle_dir, video, hdr_env):
    out = tmp_path / "r"
    code, _, err = run(capsys, "relight", video, "--env", hdr_env, "--rotate", "90", "--out", out,
                       "--bundle", bundle_dir, "--steps", "1", "--frames", "0:12:2", "--env-exposure", "1")
    assert code == 0, err
    c = read_clip(out)
    assert (c.frames, c.width, c.height) == (6, 320, 180) and set(c.buffers) == {"rgb"}
    assert np.all(np.isfinite(c.buffers["rgb"])) and c.buffers["rgb"].min() >= 0
    np.testing.assert_allclose(c.env_to_world, np.repeat(rotation_y(math.pi / 2)[None], 6, 0), atol=1e-9)
    from diffren.runtime.io.formats import read_env

    np.testing.assert_allclose(c.env, 2 * read_env(hdr_env), rtol=1e-6)
    meta = json.loads((out / "clip.json").read_text())
    assert meta["diffren"]["env_controls"] == {"rotate_deg": {"azimuth": 90.0, "elevation": 0.0},
                                               "env_exposure_ev": 1.0}
    assert meta["source"]["frames"] == {"start": 0, "stop": 12, "step": 2, "count": 6, "source_frames": 12}
    assert meta["fps"] == 6.0


def test_folder_glob_image_and_crop(capsys, tmp_path, bundle_dir):
    import cv2

    folder = write_pngs(tmp_path / "seq", 3, 96, 64)
    cv2.imwrite(str(tmp_path / "one.jpg"), scene_frame(200, 150))
    for i, (clip, extra, size) in enumerate([
            (folder, [], (96, 64)),
            (str(folder / "f_00[01].png"), [], (96, 64)),
            (tmp_path / "one.jpg", ["--fit", "crop", "--upsample", "jbf"], None),
            (folder, ["--work-res", "native", "--upsample", "bilinear"], (96, 64))]):
        out = tmp_path / f"o{i}"
        code, _, err = run(capsys, "decompose", clip, "--out", out, "--bundle", bundle_dir, "--buffers",
                           "albedo,normal", *extra)
        assert code == 0, err
        c = read_clip(out)
        meta = json.loads((out / "clip.json").read_text())
        if size is None:  # 150x200 portrait: work 128x170 → cropped to 128x160; the input to 150x188
            assert meta["resize"]["work"] == [128, 160] and meta["resize"]["fit"] == "crop"
            assert (c.width, c.height) == tuple(meta["resize"]["output"]) == (150, 188)
            assert c.cameras[0].fov_y_deg < 40.0
        else:
            assert (c.width, c.height) == size
        assert c.frames == (2 if i == 1 else 1 if i == 2 else 3)
    assert meta["resize"]["fit"] == "none" and meta["source"]["kind"] == "images"


def test_clip_directories_frames_and_resize(capsys, tmp_path, bundle_dir):
    """A clip directory keeps its size (unless larger than the training size: then the models run at it,
    results/work_res.md), takes --frames."""
    clip = make_clip(tmp_path / "c", frames=5)
    out = tmp_path / "o"
    code, _, err = run(capsys, "decompose", clip, "--out", out, "--bundle", bundle_dir, "--buffers", "albedo",
                       "--frames", "1:5:2", "--steps", "1")
    assert code == 0, err
    c = read_clip(out)
    assert c.frames == 2 and (c.height, c.width) == (40, 24)
    assert c.meta["frames_selected"] == {"start": 1, "stop": 5, "step": 2, "max_frames": None, "count": 2}
    src = read_clip(clip)
    np.testing.assert_allclose(c.cameras[1].cam_to_world, src.cameras[3].cam_to_world)
    big = make_clip(tmp_path / "big", frames=2, height=272, width=320, gbuffers=False, alpha=True)
    out = tmp_path / "ob"
    code, _, err = run(capsys, "decompose", big, "--out", out, "--bundle", bundle_dir, "--buffers", "albedo",
                       "--steps", "1")
    assert code == 0, err
    c = read_clip(out)
    meta = json.loads((out / "clip.json").read_text())
    assert (c.height, c.width) == (272, 320) and meta["resize"]["work"] == [151, 128]
    np.testing.assert_array_equal(c.buffers["alpha"], read_clip(big).buffers["alpha"])  # its own coverage
    mid = make_clip(tmp_path / "mid", frames=2, height=160, width=192, gbuffers=False)  # under twice the size too
    code, _, err = run(capsys, "decompose", mid, "--out", tmp_path / "om", "--bundle", bundle_dir, "--buffers",
                       "albedo", "--steps", "1")
    assert code == 0, err
    meta = json.loads((tmp_path / "om" / "clip.json").read_text())
    assert read_clip(tmp_path / "om").buffers["albedo"].shape[1:3] == (160, 192) and meta["resize"]["work"][1] == 128
    code, _, err = run(capsys, "decompose", mid, "--out", tmp_path / "on", "--bundle", bundle_dir, "--buffers",
                       "albedo", "--steps", "1", "--work-res", "native")
    assert code == 0, err
    assert "resize" not in json.loads((tmp_path / "on" / "clip.json").read_text())


def test_edit_footage(capsys, tmp_path, bundle_dir, video, hdr_env):
    out = tmp_path / "e"
    code, _, err = run(capsys, "edit", video, "--out", out, "--env", hdr_env, "--roughness", "0.1",
                       "--bundle", bundle_dir, "--steps", "1", "--max-frames", "4", "--spin", "10")
    assert code == 0, err
    c = read_clip(out)
    assert (c.frames, c.width, c.height) == (4, 320, 180) and "rgb" in c.buffers and "roughness" in c.buffers
    np.testing.assert_allclose(c.env_to_world[3], rotation_y(math.radians(30)), atol=1e-9)
    code, _, err = run(capsys, "edit", video, "--out", tmp_path / "e2", "--roughness", "0.1", "--bundle", bundle_dir)
    _one_line_error(code, err, "footage has no env map; give --env")


def _static_gbuffer_clip(path: Path, frames: int) -> Path:
    """Every frame the same G-buffers and camera, identity env_to_world."""
    rng = np.random.default_rng(5)
    H, W = 24, 32
    n = rng.normal(size=(H, W, 3)) + [0, 0, 2]
    n = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    one = {"normal": n, "albedo": rng.random((H, W, 3)).astype(np.float32),
           "depth": (rng.random((H, W, 1)) + 1).astype(np.float32),
           "roughness": rng.random((H, W, 1)).astype(np.float32)}
    bufs = {b: np.repeat(v[None], frames, 0) for b, v in one.items()}
    return write_clip(path, Clip(bufs, [Camera(40.0, np.eye(4)) for _ in range(frames)]))


def test_render_rotate_equals_a_pre_rotated_map(capsys, tmp_path, bundle_dir):
    """--rotate 90 ≡ the map pre-rotated by the runtime's resampler (resample_env with the
    same env_to_world), with the network renderer and with the classic one. (The classic
    renderer's screen-space shadows importance-sample light directions from the map's texel
    layout, which a rotation reorders, so its clip has no depth: no shadows.)"""
    clip = make_clip(tmp_path / "c", frames=2, height=32, width=32)  # its own env_to_world: rotations about +Y
    flat = read_clip(clip)
    del flat.buffers["depth"]
    flat = write_clip(tmp_path / "nodepth", flat)
    rng = np.random.default_rng(2)
    env = (rng.random((16, 32, 3)) * 3 + 0.05).astype(np.float32)
    write_env(tmp_path / "env.exr", env)
    R = rotation_y(math.pi / 2)
    write_env(tmp_path / "pre.exr", resample_env(env, 16, 32, R))
    for quality in ("preview", "fast"):
        outs = {}
        for name, envf, extra in (("rot", "env.exr", ["--rotate", "90"]), ("pre", "pre.exr", [])):
            out = tmp_path / f"{quality}_{name}"
            code, _, err = run(capsys, "render", flat if quality == "preview" else clip, "--env", tmp_path / envf,
                               "--out", out, "--quality", quality, "--bundle", bundle_dir, *extra)
            assert code == 0, err
            outs[name] = read_clip(out).buffers["rgb"]
        np.testing.assert_allclose(outs["rot"], outs["pre"], rtol=1e-5, atol=1e-5)
    src = read_clip(clip)
    np.testing.assert_allclose(read_clip(tmp_path / "fast_rot").env_to_world, R @ src.env_to_world, atol=1e-9)


def test_spin_full_turn_returns_to_the_start(capsys, tmp_path):
    clip = _static_gbuffer_clip(tmp_path / "s", 9)
    rng = np.random.default_rng(4)
    write_env(tmp_path / "env.exr", (rng.random((16, 32, 3)) * 3 + 0.05).astype(np.float32))
    out = tmp_path / "o"
    code, _, err = run(capsys, "render", clip, "--env", tmp_path / "env.exr", "--out", out, "--quality", "preview",
                       "--spin", "45")
    assert code == 0, err
    c = read_clip(out)
    rgb = c.buffers["rgb"]
    np.testing.assert_allclose(c.env_to_world[8], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(rgb[8], rgb[0], rtol=1e-4, atol=1e-5)
    assert np.abs(rgb[4] - rgb[0]).mean() > 1e-3  # half a turn lights it differently
    assert json.loads((out / "clip.json").read_text())["diffren"]["env_controls"] == {"spin_deg_per_frame": 45.0}


def test_ldr_env_is_accepted_with_a_warning(capsys, tmp_path):
    import cv2

    clip = _static_gbuffer_clip(tmp_path / "s", 2)
    cv2.imwrite(str(tmp_path / "pano.jpg"), np.random.default_rng(0).integers(0, 256, (32, 64, 3), dtype=np.uint8))
    code, _, err = run(capsys, "render", clip, "--env", tmp_path / "pano.jpg", "--out", tmp_path / "o",
                       "--quality", "preview")
    assert code == 0, err
    assert "warning" in err and "LDR panorama" in err and len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------- bad input


def _garbage_video(t: Path) -> Path:
    p = t / "garbage.mp4"
    p.write_bytes(np.random.default_rng(0).bytes(5000))
    return p


def _zero_frame_video(t: Path) -> Path:
    import cv2

    p = t / "empty.avi"
    cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 12, (64, 48)).release()
    return p


def _mixed_sizes(t: Path) -> Path:
    import cv2

    d = write_pngs(t / "mixed", 3, 64, 48)
    cv2.imwrite(str(d / "f_002.png"), scene_frame(40, 64))
    return d


def _tiny_image(t: Path) -> Path:
    import cv2

    cv2.imwrite(str(t / "dot.png"), np.zeros((1, 1, 3), np.uint8))
    return t / "dot.png"


def _long_video(t: Path) -> Path:
    import cv2

    p = t / "long.mp4"
    vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"mp4v"), 24, (16, 16))
    for _ in range(300):
        vw.write(np.zeros((16, 16, 3), np.uint8))
    vw.release()
    return p


def _mixed_types(t: Path) -> Path:
    import cv2

    d = write_pngs(t / "types", 2, 64, 48)
    cv2.imwrite(str(d / "x.jpg"), scene_frame(48, 64))
    return d


BAD = {
    "unreadable video": (lambda t: ["decompose", _garbage_video(t)], "not a readable video", "garbage.mp4"),
    "zero-frame video": (lambda t: ["decompose", _zero_frame_video(t)], "empty.avi", "empty.avi"),
    "missing video": (lambda t: ["relight", t / "none.mov", "--env", t / "env.hdr"], "video file not found",
                      "none.mov"),
    "frames of different sizes": (lambda t: ["decompose", _mixed_sizes(t)],
                                  "frame is 64x40, the first frame is 64x48", "f_002.png"),
    "1x1 image": (lambda t: ["decompose", _tiny_image(t)], "too small", "dot.png"),
    "long video, no --max-frames": (lambda t: ["decompose", _long_video(t)], "more than the limit of 240",
                                    "long.mp4"),
    "glob matches nothing": (lambda t: ["decompose", str(t / "nothing_*.png")], "matches no image frames",
                             "nothing_*.png"),
    "mixed frame types": (lambda t: ["decompose", _mixed_types(t)], "several types", "types"),
    "frames past the end": (lambda t: ["decompose", write_pngs(t / "few", 2, 64, 48), "--frames", "5:9"],
                            "selects no frame", "few"),
    "render takes no footage": (lambda t: ["render", write_pngs(t / "fr", 1, 64, 48), "--env", t / "env.hdr",
                                           "--quality", "preview"], "has no G-buffers", "fr"),
    "bad --frames": (lambda t: ["decompose", t / "x.mp4", "--frames", "9:3"], "STOP must be greater", None),
    "bad --rotate": (lambda t: ["relight", t / "x.mp4", "--env", t / "env.hdr", "--rotate", "north"],
                     "expected AZ or AZ,EL", None),
    "insert into footage": (lambda t: ["edit", write_pngs(t / "ins", 1, 64, 48), "--insert", t / "obj",
                                       "--env", t / "env.hdr"], "--insert needs a clip directory", None),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_footage_one_line_no_output(case, capsys, tmp_path, bundle_dir, hdr_env):
    import shutil

    shutil.copy(hdr_env, tmp_path / "env.hdr")
    make, expect, name = BAD[case]
    argv = make(tmp_path) + ["--out", tmp_path / "out", "--bundle", bundle_dir]
    before = set(tmp_path.iterdir())
    code, out, err = run(capsys, *argv)
    _one_line_error(code, err, expect)
    if name:
        assert name in err
    assert not (tmp_path / "out").exists()
    assert not [p for p in set(tmp_path.iterdir()) - before if p.name.startswith(".")]


def test_unreadable_video_as_a_process(tmp_path, bundle_dir):
    """FFmpeg prints its own complaint ("moov atom not found") to fd 2: muted, one line stays."""
    r = subprocess.run([sys.executable, "-m", "diffren.runtime.cli", "decompose", str(_garbage_video(tmp_path)), "--out",
                        str(tmp_path / "out"), "--bundle", str(bundle_dir)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1 and "not a readable video" in lines[0], r.stderr
    assert r.stdout == "" and not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- the "done when"


@pytest.mark.slow
def test_hd_video_decompose_and_relight(capsys, tmp_path, bundle_dir):
    """1280×720, 48 frames (OpenCV writes it): decompose and relight --rotate 90 at full size."""
    v = write_video(tmp_path / "hd.mp4", 48, 1280, 720, fps=24)
    env = tmp_path / "map.hdr"
    write_env(env, (np.random.default_rng(3).random((32, 64, 3)) * 4).astype(np.float32))
    code, _, err = run(capsys, "decompose", v, "--out", tmp_path / "d", "--bundle", bundle_dir)
    assert code == 0, err
    code, _, err = run(capsys, "relight", v, "--env", env, "--rotate", "90", "--out", tmp_path / "r",
                       "--bundle", bundle_dir, "--steps", "2")
    assert code == 0, err
    for d in ("d", "r"):
        meta = json.loads((tmp_path / d / "clip.json").read_text())
        assert (meta["width"], meta["height"], meta["frames"]) == (1280, 720, 48)
        assert len(list((tmp_path / d).glob("frame_*.exr"))) == 48
