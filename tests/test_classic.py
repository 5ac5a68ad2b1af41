"""Split-sum IBL (runtime/classic.py): analytic identities it must satisfy."""
import numpy as np

from diffren.runtime.shading.classic import dfg_lut, prepare_env, sh9_basis, splitsum_frame
from diffren.runtime.encodings import equirect_directions


def _flat(H=8, W=8, normal=(0.0, 0.0, 1.0), rough=0.5, metal=0.0, albedo=1.0):
    n = np.zeros((H, W, 3))
    n[...] = normal
    return {
        "albedo": np.full((H, W, 3), albedo),
        "normal": n,
        "roughness": np.full((H, W, 1), rough),
        "metallic": np.full((H, W, 1), metal),
    }


def test_dfg_matches_brute_force_integral():
    """A + B of the LUT = directional albedo of GGX/Smith with F = 1 (uniform hemisphere MC)."""
    lut = dfg_lut()
    rng = np.random.default_rng(0)
    N = 400_000
    ct = rng.random(N)
    st, ph = np.sqrt(1 - ct**2), 2 * np.pi * rng.random(N)
    l = np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1)
    for ri, vi in ((31, 31), (15, 15), (5, 25)):
        rough, nov = (ri + 0.5) / 32, (vi + 0.5) / 32
        a = rough**2
        v = np.array([np.sqrt(1 - nov**2), 0, nov])
        h = l + v
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        D = a * a / (np.pi * ((h[:, 2] ** 2) * (a * a - 1) + 1) ** 2)
        k = a / 2
        G = (nov / (nov * (1 - k) + k)) * (ct / (ct * (1 - k) + k))
        ref = np.mean(D * G / (4 * nov)) * 2 * np.pi
        assert abs(lut[ri, vi].sum() - ref) < 0.02 * ref + 2e-3, (rough, nov, lut[ri, vi].sum(), ref)


def test_furnace_diffuse_and_metal():
    """Constant env L: white Lambertian reflects L (E = πL); a white metal reflects A + B ≤ L."""
    prep = prepare_env(np.full((32, 64, 3), 2.0, np.float32))
    d = splitsum_frame(_flat(rough=1.0, metal=0.0), prep, np.eye(4), 40.0)
    # diffuse 2.0 plus the dielectric's specular lobe (F0 = 0.04) on top
    assert np.all(d > 2.0 * 0.99) and np.all(d < 2.0 * 1.1)
    m = splitsum_frame(_flat(rough=0.3, metal=1.0), prep, np.eye(4), 40.0)
    assert np.all(m <= 2.0 * 1.001) and np.all(m > 2.0 * 0.85)


def test_sh9_irradiance_of_directional_lobe():
    """SH9 irradiance of a small bright patch ≈ its power times the clamped cosine."""
    d = equirect_directions(64, 128)
    env = np.repeat(np.where((d @ [1, 0, 0] > 0.98)[..., None], 50.0, 0.0), 3, -1).astype(np.float32)
    prep = prepare_env(env)
    lit = splitsum_frame(_flat(normal=(1, 0, 0), rough=1.0), prep, np.eye(4), 40.0)[4, 4, 0]
    dark = splitsum_frame(_flat(normal=(-1, 0, 0), rough=1.0), prep, np.eye(4), 40.0)[4, 4, 0]
    assert lit > 10 * max(dark, 1e-3)  # SH9 rings a little on the far side
    # E(n) = Y(n)·(Â L) from the stored coefficients is non-negative around the sphere
    E = sh9_basis(d.reshape(-1, 3)) @ prep.sh_irradiance
    assert E.min() > -0.1 * E.max()


def test_background_shows_env_along_ray():
    env = np.zeros((32, 64, 3), np.float32)
    env[16, 0] = 100.0  # just below the horizon at u ≈ 0: direction −Z, where an identity camera looks
    g = _flat(albedo=0.0)
    g["albedo"][...] = 0
    alpha = np.zeros((8, 8, 1))
    out = splitsum_frame(g, prepare_env(env), np.eye(4), 40.0, alpha=alpha)
    assert np.isfinite(out).all() and out.max() > 0


def test_ssrt_shadow_falls_away_from_light():
    """A raised block lit from camera-space +X casts its shadow on the −X side only."""
    from diffren.runtime.shading.classic import ssrt_frame

    H = W = 64
    depth = np.full((H, W, 1), 5.0)
    depth[24:40, 24:40] = 4.0
    g = _flat(H, W, rough=0.8, albedo=0.8)
    g["depth"] = depth
    d = equirect_directions(64, 128)
    L = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    env = np.repeat(np.where((d @ L > 0.99)[..., None], 500.0, 0.05), 3, -1).astype(np.float32)
    prep = prepare_env(env)
    one = np.ones((H, W, 1))
    ss = splitsum_frame(g, prep, np.eye(4), 40.0, alpha=one)
    rt = ssrt_frame(g, prep, np.eye(4), 40.0, alpha=one)
    assert np.isfinite(rt).all()
    assert rt[32, 20, 0] < 0.3 * ss[32, 20, 0]  # in the shadow
    assert abs(rt[32, 46, 0] - ss[32, 46, 0]) < 0.1 * ss[32, 46, 0]  # lit side ≈ split-sum
    assert abs(rt[32, 2, 0] - ss[32, 2, 0]) < 0.1 * ss[32, 2, 0]  # far from the block
