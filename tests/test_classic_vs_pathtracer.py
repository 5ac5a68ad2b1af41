"""The classic renderers against the Mitsuba path tracer where they must agree (issue 4):
an unoccluded sphere under a smooth env map — split-sum's only approximations there are the
split sum itself and the SH9 irradiance — and the white furnace."""
import numpy as np
import pytest

pytest.importorskip("mitsuba")

from diffren.runtime.shading.classic import prepare_env, splitsum_frame, ssrt_frame  # noqa: E402
from diffren.runtime.encodings import equirect_directions, tonemap  # noqa: E402
from diffren.runtime.eval.metrics import psnr  # noqa: E402
from diffren.synth.render import make_integrators, mitsuba, render_frame, scene_dict  # noqa: E402
from diffren.synth.scene import Camera, Material, SceneDesc, Shape, look_at  # noqa: E402

RES = 48


def _smooth_env():
    """Sky-like gradient with a broad warm lobe: low-frequency, so SH9 and prefiltering hold."""
    d = equirect_directions(32, 64)
    sky = 0.4 + 0.6 * np.clip(d[..., 1:2], 0, 1) * np.array([0.6, 0.8, 1.0])
    lobe = 2.5 * np.clip(d @ np.array([0.6, 0.5, 0.62]), 0, 1)[..., None] ** 4 * np.array([1.0, 0.8, 0.6])
    return (sky + lobe).astype(np.float32)


def _render(material, env):
    mi = mitsuba()
    cam = look_at([0.0, 0.0, 4.0], [0.0, 0.0, 0.0])
    desc = SceneDesc(0, "objects", [Shape("sphere", material, center=np.zeros(3), radius=1.0)],
                     [Camera(30.0, cam)], env, np.eye(3)[None])
    main = mi.load_dict(scene_dict(mi, desc, env_to_world=np.eye(3)))
    sub = mi.load_dict(scene_dict(mi, desc, substitute=True))
    b = render_frame(mi, main, sub, make_integrators(mi, 8), cam, 30.0, RES, 128, 16, seed=5)
    return b, cam


# measured (48², 128 spp): dielectric split-sum 36.5 dB / SSRT 35.9 dB; metal 31.9 / 26.5 dB
# (SSRT's marched mirror rays find false hits on the sphere's own silhouette: a known gap)
@pytest.mark.parametrize("name,material,min_ss,min_rt", [
    ("rough dielectric", Material(np.array([0.7, 0.5, 0.3], np.float32), 0.8, 0.0), 34.0, 33.0),
    ("glossy metal", Material(np.array([0.9, 0.7, 0.4], np.float32), 0.4, 1.0), 29.0, 24.0),
])
def test_splitsum_matches_path_traced_unoccluded_sphere(name, material, min_ss, min_rt):
    env = _smooth_env()
    b, cam = _render(material, env)
    gb = {k: b[k] for k in ("albedo", "normal", "roughness", "metallic", "depth")}
    prep = prepare_env(env)
    ss = splitsum_frame(gb, prep, cam, 30.0, alpha=b["alpha"])
    rt = ssrt_frame(gb, prep, cam, 30.0, alpha=b["alpha"])
    mask = b["alpha"][..., 0] > 0.99
    p_ss = psnr(tonemap(ss), tonemap(b["rgb"]), mask)
    p_rt = psnr(tonemap(rt), tonemap(b["rgb"]), mask)
    print(f"{name}: split-sum {p_ss:.1f} dB, SSRT {p_rt:.1f} dB vs path traced")
    assert p_ss >= min_ss, (name, p_ss)
    assert p_rt >= min_rt, (name, p_rt)


def test_splitsum_white_furnace():
    """Constant env L, white Lambertian: split-sum gives L like the path tracer does."""
    L = 1.5
    env = np.full((16, 32, 3), L, np.float32)
    white = Material(np.ones(3, np.float32) * 0.9, 1.0, 0.0, model="diffuse")
    b, cam = _render(white, env)
    gb = {k: b[k] for k in ("albedo", "normal", "roughness", "metallic")}
    gb["metallic"] = np.zeros_like(gb["metallic"])
    ss = splitsum_frame(gb, prepare_env(env), cam, 30.0, alpha=b["alpha"])
    mask = b["alpha"][..., 0] > 0.99
    ratio = ss[mask].mean() / b["rgb"][mask].mean()
    # split-sum adds the dielectric F0 = 0.04 lobe on top of the Lambertian term
    assert 0.98 < ratio < 1.08, ratio
