"""Editing (DESIGN §1, §5): material edits, object insertion by depth, masks, re-encoding only
what an edit changed, and ``diffren edit`` end to end on the tiny bundle."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import CLIP_F as F, CLIP_H as H, CLIP_W as W, make_clip
from diffren.runtime import cli
from diffren.runtime.pipelines import edit as E
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import GBUFFERS, Camera, Clip, read_clip, write_clip


@pytest.fixture(autouse=True)
def _ort_cache(monkeypatch, ort_cache_dir):
    monkeypatch.setenv("DIFFREN_ORT_CACHE", str(ort_cache_dir))


def _gbuffers(seed=0, frames=F, height=H, width=W, alpha=None, depth=None):
    """All five G-buffers + coverage in the clip convention (premultiplied by A)."""
    rng = np.random.default_rng(seed)
    a = np.ones((frames, height, width, 1), np.float32) if alpha is None else np.asarray(alpha, np.float32)
    n = rng.normal(size=(frames, height, width, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    z = (rng.random((frames, height, width, 1)) + 1) if depth is None else np.asarray(depth, np.float64)
    gb = {"albedo": rng.random((frames, height, width, 3)), "normal": n, "depth": z,
          "roughness": rng.random((frames, height, width, 1)), "metallic": rng.random((frames, height, width, 1))}
    gb = {b: (v * a).astype(np.float32) for b, v in gb.items()}
    gb["alpha"] = a
    return gb


def _write(path, gb, rgb=None, env=True, seed=0):
    bufs = dict(gb)
    if rgb is not None:
        bufs["rgb"] = rgb
    frames = next(iter(gb.values())).shape[0]
    env_map = (np.random.default_rng(seed).random((8, 16, 3)) * 4).astype(np.float32) if env else None
    return write_clip(path, Clip(bufs, [Camera(40.0, np.eye(4)) for _ in range(frames)], env=env_map))


def _png(path, img):
    import cv2

    assert cv2.imwrite(str(path), img)
    return path


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


# --------------------------------------------------------------------------- material edits


def test_material_edit_changes_only_masked_pixels_of_named_buffers():
    alpha = np.ones((F, H, W, 1), np.float32)
    alpha[:, :5] = 0.0  # background rows
    alpha[:, 5:8] = 0.5  # partial coverage
    gb = _gbuffers(alpha=alpha)
    gb = {b: (np.where(alpha > 0, v, 0) if b != "alpha" else v).astype(np.float32) for b, v in gb.items()}
    mask = np.zeros((F, H, W, 1), np.float32)
    mask[:, :, : W // 2] = 1.0
    mask[:, :, W // 2] = 0.5  # one soft column
    out, changed = E.edit_materials(gb, mask, albedo=(0.9, 0.1, 0.2), roughness=0.25)
    assert changed == ("albedo", "roughness")
    for b in ("normal", "depth", "metallic", "alpha"):
        assert out[b] is gb[b]
    for b, v in (("albedo", np.float32([0.9, 0.1, 0.2])), ("roughness", np.float32([0.25]))):
        off = np.broadcast_to(mask == 0, gb[b].shape)
        np.testing.assert_array_equal(out[b][off], gb[b][off])  # unmasked pixels untouched
        full = np.broadcast_to((mask == 1) & (alpha > 0), gb[b].shape)
        np.testing.assert_allclose(out[b][full], np.broadcast_to(alpha * v, gb[b].shape)[full], atol=1e-6)
        soft = (0.5 * gb[b] + 0.5 * alpha * v)[:, :, W // 2]
        np.testing.assert_allclose(out[b][:, :, W // 2], soft, atol=1e-6)
        assert np.all(out[b][:, :5] == 0)  # no surface: stays 0 (DESIGN §3.2)
    # a zero mask changes nothing; a buffer that is absent cannot be edited; values checked
    assert E.edit_materials(gb, np.zeros_like(mask), metallic=1.0)[1] == ()
    with pytest.raises(DiffrenError, match="no roughness"):
        E.edit_materials({k: v for k, v in gb.items() if k != "roughness"}, mask, roughness=0.5)
    with pytest.raises(DiffrenError, match=r"metallic=1.5"):
        E.edit_materials(gb, mask, metallic=1.5)
    with pytest.raises(DiffrenError, match="does not match the clip"):
        E.edit_materials(gb, mask[:, :-1], albedo=0.5)


def test_masks_from_png_and_from_buffers(tmp_path):
    img = np.zeros((H, W), np.uint8)
    img[:10] = 255
    img[10:12] = 128
    m = E.load_mask(_png(tmp_path / "m.png", img), F, H, W)
    assert m.shape == (F, H, W, 1) and np.all(m[:, :10] == 1) and np.all(m[:, 12:] == 0)
    np.testing.assert_allclose(m[:, 10:12], 128 / 255, atol=1e-6)
    d = tmp_path / "frames"
    d.mkdir()
    for f in range(F):
        _png(d / f"mask_{f:04d}.png", np.full((H, W, 3), 255 * (f % 2), np.uint8))
    m = E.load_mask(d, F, H, W)
    assert np.all(m[0] == 0) and np.all(m[1] == 1)
    with pytest.raises(DiffrenError, match=r"m.png: mask is 24x40, the clip is 40x24"):
        E.load_mask(tmp_path / "m.png", F, W, H)
    with pytest.raises(DiffrenError, match="holds 2 PNGs, the clip has 3 frames"):
        E.load_mask(d, 3, H, W)

    alpha = np.ones((F, H, W, 1), np.float32)
    alpha[:, :4] = 0
    gb = _gbuffers(alpha=alpha)
    gb["metallic"][:] = 0
    gb["metallic"][:, 10:20] = 0.8
    np.testing.assert_array_equal(E.mask_where(gb, "metallic>0.5")[..., 0], np.broadcast_to(
        (np.arange(H) >= 10) & (np.arange(H) < 20), (F, W, H)).transpose(0, 2, 1))
    r = E.mask_where(gb, "roughness <= 0.3")
    assert np.all(r[:, :4] == 0)  # only on surfaces
    np.testing.assert_array_equal(r[:, 4:] == 1, gb["roughness"][:, 4:] <= 0.3)
    assert np.array_equal(E.mask_where(gb, "alpha>0.5"), (alpha > 0.5).astype(np.float32))
    for bad in ("metalic>0.5", "metallic=0.5", "metallic>", "normal>0"):
        with pytest.raises(DiffrenError, match="expected NAME OP VALUE"):
            E.parse_where(bad)


# --------------------------------------------------------------------------- insertion


def test_insertion_composites_by_depth():
    scene = _gbuffers(seed=1, depth=np.full((F, H, W, 1), 2.0))
    scene["alpha"][:, :, :4] = 0  # a strip with no surface (env)
    for b in GBUFFERS:
        scene[b][:, :, :4] = 0
    oa = np.zeros((F, H, W, 1), np.float32)
    oa[:, 8:30] = 1.0
    oz = np.zeros((F, H, W, 1), np.float32)
    oz[:, 8:20] = 1.0  # in front of the scene (Z = 2)
    oz[:, 20:30] = 3.0  # behind it
    obj = _gbuffers(seed=2, alpha=oa, depth=np.where(oa > 0, oz, 0))
    out, mask = E.insert_object(scene, obj)
    front, behind = np.s_[:, 8:20, 4:], np.s_[:, 20:30, 4:]
    assert np.all(mask[front] == 1) and np.all(mask[behind] == 0) and np.all(mask[:, 30:] == 0)
    assert np.all(mask[:, 8:30, :4] == 1)  # where the scene is empty the object shows even "behind"
    for b in (*GBUFFERS, "alpha"):
        np.testing.assert_array_equal(out[b][front], obj[b][front])
        np.testing.assert_array_equal(out[b][behind], scene[b][behind])
        np.testing.assert_array_equal(out[b][:, :8], scene[b][:, :8])
    # depth_scale maps the object's units: Z 3 × 0.5 = 1.5 < 2, so the far part now wins
    out2, mask2 = E.insert_object(scene, obj, depth_scale=0.5)
    assert np.all(mask2[:, 8:30] == 1)
    np.testing.assert_allclose(out2["depth"][behind], 1.5)
    assert E.changed_buffers(scene, out) == (*GBUFFERS, "alpha")
    with pytest.raises(DiffrenError, match="not in the scene's camera"):
        E.insert_object(scene, {b: v[:, :-8] for b, v in obj.items()})
    with pytest.raises(DiffrenError, match="the object has no alpha"):
        E.insert_object(scene, {b: v for b, v in obj.items() if b != "alpha"})


# --------------------------------------------------------------------------- re-encode only what changed


def test_reencode_only_changed_buffers(bundle_dir, ort_cache_dir):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(bundle_dir, threads=1, cache_dir=ort_cache_dir))
    gb = _gbuffers(seed=3)
    cond0 = r.encode_gbuffers(gb)
    keep = cond0[0].copy()
    mask = np.zeros((F, H, W, 1), np.float32)
    mask[:, :20] = 1
    edited, changed = E.edit_materials(gb, mask, albedo=(0.2, 0.4, 0.9))
    assert changed == ("albedo",)

    r.bundle.reset_stats()
    cond1 = E.reencode_gbuffers(r, cond0, edited, changed)
    st = r.bundle.stats[r.vae_encoder_graph]
    assert sum(s["image"][0] for s in st.shapes) == F  # F albedo images, nothing else
    assert set(r.bundle.stats) == {r.vae_encoder_graph}
    np.testing.assert_array_equal(cond0[0], keep)  # the previous condition is left alone
    full = r.encode_gbuffers(edited)
    assert cond1[1:] == full[1:]
    np.testing.assert_allclose(cond1[0], full[0], rtol=1e-5, atol=1e-5)  # equals a full re-encode
    C = 5  # 4 latent channels + mask per buffer
    assert not np.allclose(cond1[0][:, :, :4], cond0[0][:, :, :4])
    np.testing.assert_array_equal(cond1[0][:, :, C:], cond0[0][:, :, C:])  # other buffers: same latents

    # a coverage change re-encodes depth too (its normalisation depends on A)
    a2 = np.ones((F, H, W, 1), np.float32)
    a2[:, :, :4] = 0
    gb2 = dict(gb, alpha=a2)
    r.bundle.reset_stats()
    cond2 = E.reencode_gbuffers(r, cond0, gb2, ("alpha",))
    assert sum(s["image"][0] for s in r.bundle.stats[r.vae_encoder_graph].shapes) == F
    np.testing.assert_allclose(cond2[0], r.encode_gbuffers(gb2)[0], rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------- CLI


def _frames_bytes(d):
    return {p.name: p.read_bytes() for p in sorted(d.glob("frame_*.exr"))}


def test_cli_material_edit_end_to_end(capsys, tmp_path, bundle_dir):
    clip = make_clip(tmp_path / "clip")  # R,G,B + albedo/normal/depth: roughness, metallic are estimated
    img = np.zeros((H, W), np.uint8)
    img[: H // 2] = 255
    mask = _png(tmp_path / "mask.png", img)
    outs = []
    for i in range(2):
        out = tmp_path / f"e{i}"
        code, so, err = run(capsys, "edit", clip, "--out", out, "--mask", mask, "--albedo", "0.9/0.1/0.1",
                            "--roughness", "0.2", "--bundle", bundle_dir, "--steps", "1", "--seed", "5",
                            "--threads", "1")
        assert code == 0, err
        assert "changed albedo, roughness" in so
        outs.append(_frames_bytes(out))
    assert outs[0] == outs[1] and len(outs[0]) == F  # same seed, same bytes
    c, src = read_clip(tmp_path / "e0"), read_clip(clip)
    assert set(c.buffers) >= {"rgb", *GBUFFERS}
    assert all(np.all(np.isfinite(v)) for v in c.buffers.values())
    a = c.buffers["albedo"]
    np.testing.assert_allclose(a[:, H // 2:], src.buffers["albedo"][:, H // 2:], atol=1e-3)  # half floats
    np.testing.assert_allclose(a[:, : H // 2], np.broadcast_to([0.9, 0.1, 0.1], a[:, : H // 2].shape), atol=1e-3)
    np.testing.assert_allclose(c.buffers["roughness"][:, : H // 2], 0.2, atol=1e-3)
    np.testing.assert_array_equal(c.buffers["normal"], src.buffers["normal"].astype(np.float16).astype(np.float32))
    assert c.env is not None  # rendered under the clip's own env
    import cv2

    png = cv2.imread(str(tmp_path / "e0" / "preview.png"))
    assert png is not None and png.shape[0] > 5 * H
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_cli_insertion_end_to_end(capsys, tmp_path, bundle_dir):
    scene = _gbuffers(seed=4, depth=np.full((F, H, W, 1), 2.0))
    oa = np.zeros((F, H, W, 1), np.float32)
    oa[:, 8:30, 4:20] = 1
    oz = np.where(oa > 0, np.where(np.arange(H)[None, :, None, None] < 20, 1.0, 3.0), 0.0)
    obj = _gbuffers(seed=5, alpha=oa, depth=oz)
    scene_dir, obj_dir = _write(tmp_path / "scene", scene), _write(tmp_path / "obj", obj, env=False)
    outs = []
    for i in range(2):
        out = tmp_path / f"ins{i}"
        code, so, err = run(capsys, "edit", scene_dir, "--out", out, "--insert", obj_dir, "--bundle", bundle_dir,
                            "--steps", "1", "--seed", "3", "--threads", "1")
        assert code == 0, err
        outs.append(_frames_bytes(out))
    assert outs[0] == outs[1]
    c = read_clip(tmp_path / "ins0")
    assert all(np.all(np.isfinite(v)) for v in c.buffers.values())
    albedo = c.buffers["albedo"]
    ref_o, ref_s = read_clip(obj_dir).buffers["albedo"], read_clip(scene_dir).buffers["albedo"]
    np.testing.assert_array_equal(albedo[:, 8:20, 4:20], ref_o[:, 8:20, 4:20])  # in front: the object
    np.testing.assert_array_equal(albedo[:, 20:30, 4:20], ref_s[:, 20:30, 4:20])  # behind: the scene
    np.testing.assert_allclose(c.buffers["depth"][:, 8:20, 4:20], 1.0)


def test_cli_user_errors_are_one_line_and_leave_nothing(capsys, tmp_path, bundle_dir):
    clip = make_clip(tmp_path / "clip")
    bad = _png(tmp_path / "small.png", np.full((H - 8, W), 255, np.uint8))
    cases = [
        (["--mask", bad, "--albedo", "0.5"], f"small.png: mask is {W}x{H - 8}, the clip is {W}x{H}"),
        (["--mask-where", "shininess>1", "--albedo", "0.5"], "expected NAME OP VALUE"),
        (["--albedo", "1.5/0/0"], "in [0, 1]"),
        ([], "nothing to edit"),
        (["--mask", bad], "give --albedo"),
        (["--insert", make_clip(tmp_path / "wrong", height=H + 8), "--albedo", "0.5"], "scene's camera"),
    ]
    for extra, msg in cases:
        out = tmp_path / "out"
        code, _, err = run(capsys, "edit", clip, "--out", out, "--bundle", bundle_dir, "--steps", "1", *extra)
        assert code != 0 and msg in err, (extra, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
