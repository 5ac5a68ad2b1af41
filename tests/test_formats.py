"""Clip / EXR / env-map formats and the shared encodings (DESIGN §3)."""
import json

import numpy as np
import pytest

from diffren.runtime.encodings import (direction_to_uv, equirect_directions, env_encodings, gbuffer_decode, gbuffer_encode, resample_env, rgb_decode, rgb_encode, rotation_y)
from diffren.runtime.errors import ClipError
from diffren.runtime.io.formats import Camera, Clip, read_clip, read_env, write_clip, write_env


def _clip(rng, F=2, H=16, W=24):
    n = rng.normal(size=(F, H, W, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return Clip(
        {
            "rgb": (rng.random((F, H, W, 3)) * 50).astype(np.float32),
            "alpha": np.ones((F, H, W, 1), np.float32),
            "albedo": rng.random((F, H, W, 3)).astype(np.float32),
            "normal": n.astype(np.float32),
            "depth": (rng.random((F, H, W, 1)) + 1).astype(np.float32),
            "roughness": rng.random((F, H, W, 1)).astype(np.float32),
            "metallic": rng.random((F, H, W, 1)).astype(np.float32),
        },
        [Camera(40.0, np.eye(4))] * F,
        env=(rng.random((8, 16, 3)) * 10).astype(np.float32),
        env_to_world=np.stack([rotation_y(0.3 * f) for f in range(F)]),
    )


def test_clip_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    c = _clip(rng)
    write_clip(tmp_path / "c", c)
    meta = json.loads((tmp_path / "c" / "clip.json").read_text())
    assert meta["format"] == "diffren-clip/1" and meta["frames"] == 2 and meta["width"] == 24
    r = read_clip(tmp_path / "c")
    assert set(r.buffers) == set(c.buffers)
    np.testing.assert_array_equal(r.buffers["rgb"], c.buffers["rgb"])  # float32 radiance
    np.testing.assert_allclose(r.buffers["normal"], c.buffers["normal"], atol=1e-3)  # half
    np.testing.assert_allclose(r.env, c.env)
    np.testing.assert_allclose(r.env_to_world, c.env_to_world)
    assert not list(tmp_path.glob(".*tmp*")), "temporary files left behind"


def test_missing_channel_named(tmp_path):
    rng = np.random.default_rng(1)
    c = _clip(rng)
    del c.buffers["roughness"]
    write_clip(tmp_path / "c", c)
    with pytest.raises(ClipError, match=r"frame_0000.exr: buffer 'roughness' \(EXR channels roughness.Y\)"):
        read_clip(tmp_path / "c", buffers=("roughness",))
    r = read_clip(tmp_path / "c")
    with pytest.raises(ClipError, match="roughness"):
        r.require("albedo", "roughness")


def test_nan_and_corrupt_files(tmp_path):
    from diffren.runtime.io.formats import write_exr

    rng = np.random.default_rng(2)
    write_clip(tmp_path / "c", _clip(rng))
    bad = {"R": np.full((16, 24), np.nan, np.float32), "G": np.zeros((16, 24)), "B": np.zeros((16, 24))}
    with pytest.raises(ValueError):
        write_exr(tmp_path / "x.exr", bad)
    # write a frame with an Inf through the raw binding, bypassing our writer's check
    import OpenEXR
    ch = {c: np.zeros((16, 24), np.float32) for c in "RGB"}
    ch["G"][3, 4] = np.inf
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, ch) as f:
        f.write(str(tmp_path / "c" / "frame_0001.exr"))
    with pytest.raises(ClipError, match=r"frame_0001.exr: .*"):
        read_clip(tmp_path / "c")
    # truncated file
    p = tmp_path / "c" / "frame_0000.exr"
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(ClipError, match="frame_0000.exr: not a readable OpenEXR"):
        read_clip(tmp_path / "c")


def test_env_exr_and_hdr(tmp_path):
    rng = np.random.default_rng(3)
    env = (rng.random((8, 16, 3)) * 100).astype(np.float32)
    write_env(tmp_path / "e.exr", env)
    np.testing.assert_array_equal(read_env(tmp_path / "e.exr"), env)
    write_env(tmp_path / "e.hdr", env)
    back = read_env(tmp_path / "e.hdr")
    # RGBE shares one exponent per pixel: error is relative to the pixel's largest channel
    assert np.all(np.abs(back - env) <= 1e-2 * env.max(axis=-1, keepdims=True))


def test_encodings_invert():
    rng = np.random.default_rng(4)
    x = (rng.random((5, 5, 3)) * 200).astype(np.float32)
    np.testing.assert_allclose(rgb_decode(rgb_encode(x)), x, rtol=1e-4)
    for name, c in (("albedo", 3), ("roughness", 1), ("metallic", 1)):
        v = rng.random((5, 5, c)).astype(np.float32)
        enc = gbuffer_encode(name, v)
        assert enc.shape == (5, 5, 3) and enc.min() >= -1 and enc.max() <= 1
        np.testing.assert_allclose(gbuffer_decode(name, enc), v, atol=1e-5)
    z = (rng.random((5, 5, 1)) * 3 + 2).astype(np.float32)
    near_far = (float(z.min()), float(z.max()))
    np.testing.assert_allclose(gbuffer_decode("depth", gbuffer_encode("depth", z, near_far), near_far), z, rtol=1e-5)


def test_equirect_convention():
    d = equirect_directions(64, 128)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    assert d[0, 0, 1] > 0.99  # top row is +Y
    np.testing.assert_allclose(d[32, 32], [1, 0, 0], atol=0.05)  # u = 0.25 on the horizon is +X
    np.testing.assert_allclose(d[32, 0], [0, 0, -1], atol=0.05)  # u = 0 looks down −Z
    u, v = direction_to_uv(d)
    np.testing.assert_allclose(u * 128 - 0.5, np.broadcast_to(np.arange(128), (64, 128)), atol=1e-9)
    # rotating the env by R moves a bright texel to the direction R·d
    env = np.zeros((64, 128, 3), np.float32)
    env[32, 32] = 1000.0  # +X
    R = rotation_y(np.pi / 2)
    out = resample_env(env, 64, 128, R)
    j, i = np.unravel_index(np.argmax(out[..., 0]), out.shape[:2])
    np.testing.assert_allclose(equirect_directions(64, 128)[j, i], R @ np.array([1.0, 0, 0]), atol=0.06)


def test_env_encodings_ranges():
    env = np.zeros((16, 32, 3), np.float32)
    env[2, 3] = 1e6
    enc = env_encodings(env, 16, 16, np.eye(4))
    for k, v in enc.items():
        assert v.shape == (16, 16, 3) and np.isfinite(v).all() and v.min() >= -1 and v.max() <= 1, k
