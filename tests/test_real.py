"""train/real.py: real clips from photographs, the SH lighting fit, pseudo-labelling through the runtime."""
import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("skimage")

from diffren.runtime.shading.classic import prepare_env, sh9_basis  # noqa: E402
from diffren.runtime.io.formats import GBUFFERS, read_clip  # noqa: E402
from diffren.train.cli import main as train_main  # noqa: E402
from diffren.train.real import fit_clip_lighting, fit_sh_irradiance, make_real_clips, sh_to_env  # noqa: E402

#: Irradiance coefficients [9, 3] whose radiance (c / Â_l) is positive everywhere (strong DC term).
KNOWN_SH = np.array([[3.0, 2.6, 2.2], [0.3, 0.25, 0.2], [0.45, 0.4, 0.45], [-0.2, -0.1, 0.05], [0.075, 0.05, 0.025],
                     [-0.1, 0.05, 0.1], [0.05, -0.05, 0.025], [0.1, 0.075, -0.05], [-0.05, 0.025, 0.05]])


def test_real_clips_cli_writes_valid_rgb_clips(tmp_path):
    out = tmp_path / "real"
    assert train_main(["real-clips", "--out", str(out), "--photos", "astronaut,motorcycle_left",
                       "--clips-per-photo", "1"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["astronaut_0", "motorcycle_left_0"]
    for n in names:
        clip = read_clip(out / n)
        assert set(clip.buffers) == {"rgb"} and clip.env is None
        rgb = clip.buffers["rgb"]
        assert rgb.shape == (8, 128, 128, 3) and np.all(np.isfinite(rgb))
        assert rgb.min() >= 0.0 and rgb.max() <= 1.0 and 0.02 < np.median(rgb) < 0.5  # linear, not sRGB
        assert np.all(np.abs(np.diff(rgb, axis=0)).mean(axis=(1, 2, 3)) > 1e-3)  # every frame differs
        win = np.asarray(clip.meta["crop_windows"])  # (cx, cy, side) in photo pixels
        move = np.linalg.norm(np.diff(win[:, :2], axis=0), axis=1) / win[1:, 2] * 128  # output pixels a frame
        assert np.all(move < 4.0) and np.all(np.abs(np.diff(win[:, 2])) / win[1:, 2] < 0.03)  # slow pan / zoom
        assert clip.meta["real"] and clip.meta["source"] == f"skimage.data.{n[:-2]}"
        assert all(np.allclose(c.cam_to_world, np.eye(4)) for c in clip.cameras)


def _sphere(res=96):
    """Camera-space normals of a sphere filling the frame (+Z toward the viewer) and its coverage."""
    y, x = np.mgrid[0:res, 0:res]
    u = (x + 0.5) / res * 2 - 1
    v = 1 - (y + 0.5) / res * 2
    r2 = u * u + v * v
    cov = r2 < 0.98
    n = np.stack([u, v, np.sqrt(np.clip(1 - r2, 0, 1))], -1)
    return np.where(cov[..., None], n, 0.0), cov


def test_sh_fit_recovers_known_irradiance():
    n, cov = _sphere()
    rng = np.random.default_rng(0)
    albedo = rng.uniform(0.2, 0.9, n.shape)
    E = sh9_basis(n) @ KNOWN_SH
    img = albedo * E / np.pi
    c_exact, st = fit_sh_irradiance(img[cov], n[cov], albedo[cov], ridge=0.0)
    assert np.abs(c_exact - KNOWN_SH).max() < 1e-6 and st["rel_rmse"] < 1e-8
    # the default (ridged) fit: a visible hemisphere still pins every coefficient
    c_ridge, st = fit_sh_irradiance(img[cov], n[cov], albedo[cov])
    assert np.abs(c_ridge - KNOWN_SH).max() < 0.05 * np.abs(KNOWN_SH).max() and st["rel_rmse"] < 0.005
    # through the clip-level path (premultiplied buffers, metallic 0) with noise: residual ≈ noise level
    noisy = img + rng.normal(0, 0.01, img.shape)
    gb = {"normal": n[None], "albedo": albedo[None] * cov[None, ..., None], "metallic": np.zeros((1,) + cov.shape + (1,))}
    _, env, rep = fit_clip_lighting(noisy[None], gb, cov[None, ..., None].astype(np.float32))
    assert abs(rep["fit"]["rmse"] - 0.01) < 0.002 and min(rep["fit"]["r2"]) > 0.9
    assert env.shape == (64, 128, 3) and env.min() >= 0


def test_sh_to_env_uses_the_runtime_convention():
    """L_lm = c_lm/Â_l as an equirect map: the runtime's own SH projection gives c back."""
    env, clamped = sh_to_env(KNOWN_SH)
    assert clamped == 0.0
    back = prepare_env(env).sh_irradiance
    assert np.abs(back - KNOWN_SH).max() < 0.02 * np.abs(KNOWN_SH).max()
    # a direction lit more brightly in the map is where E(n) is larger: +Y (KNOWN_SH[1] > 0)
    top, bottom = env[0].mean(), env[-1].mean()
    assert top > bottom


def test_pseudo_label_writes_five_buffers_and_env(tmp_path, bundle_dir):
    real = tmp_path / "real"
    make_real_clips(real, photos=("coffee",), clips_per_photo=1, frames=2, size=64)
    out = tmp_path / "labelled"
    assert train_main(["pseudo-label", "--clips", str(real), "--bundle", str(bundle_dir), "--out", str(out)]) == 0
    clip = read_clip(out / "coffee_0")
    assert set(GBUFFERS) | {"rgb", "alpha"} == set(clip.buffers)
    for b in GBUFFERS:
        assert clip.buffers[b].shape[:3] == (2, 64, 64) and np.all(np.isfinite(clip.buffers[b]))
    np.testing.assert_array_equal(clip.buffers["rgb"], read_clip(real / "coffee_0").buffers["rgb"])
    assert clip.env is not None and clip.env.shape == (64, 128, 3) and clip.env.min() >= 0
    pl = clip.meta["pseudo_label"]
    assert pl["det"] is True  # the tiny bundle has the one-step model
    assert np.asarray(pl["sh_irradiance"]).shape == (9, 3)
    assert np.isfinite(pl["fit"]["rmse"]) and "env_refit" in pl
    summary = json.loads((out / "pseudo_label.json").read_text())
    assert set(summary["clips"]) == {"coffee_0"}
