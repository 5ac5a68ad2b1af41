"""The visibility hint (runtime/shading/visibility.py) against an exhaustive march of the same depth buffer
and against the true visibility of constructed scenes (a box on a plane, a sphere on a plane) under a sun
plus a uniform sky, ray-cast analytically here.

The hint is read through :func:`radiance_hints` (the interface the guided decoder and ``--quality preview``
use), so that these checks hold of whatever estimator sits behind it."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.encodings import equirect_directions
from diffren.runtime.shading.classic import _solid_angles, camera_rays
from diffren.runtime.shading.hints import HintQuality, radiance_hints
from diffren.runtime.shading.visibility import reference_visibility

H = W = 40
FOV = 50.0
SUN_ELEV, SUN_AZIM = np.radians(35.0), np.radians(-30.0)


def _look_at(eye, target):
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = r, u, -f, eye
    return m


def sun_sky_env(sun_to_sky: float = 20.0, h: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """A uniform sky (radiance 1 above the horizon, 0 below) plus a sun in one texel whose horizontal
    irradiance is ``sun_to_sky`` × the sky's (π); returns (env, the sun texel's direction)."""
    d = equirect_directions(h, 2 * h)
    env = np.where(d[..., 1:2] > 0, 1.0, 0.0) * np.ones(3)
    sun = np.array([np.cos(SUN_ELEV) * np.sin(SUN_AZIM), np.sin(SUN_ELEV), -np.cos(SUN_ELEV) * np.cos(SUN_AZIM)])
    j, i = np.unravel_index(np.argmax(d.reshape(-1, 3) @ sun), d.shape[:2])
    sun = d[j, i]
    dw = _solid_angles(h, 2 * h)[j, i]
    env[j, i] = sun_to_sky * np.pi / (dw * sun[1])
    return env.astype(np.float32), sun


class Scene:
    """A floor y = 0 and one box or sphere on it, seen from a camera looking down at it."""

    def __init__(self, body: str = "box"):
        self.body = body
        self.cam = _look_at(np.array([0.0, 2.6, 0.3]), np.array([0.2, 0.0, -2.6]))
        self.lo, self.hi = np.array([-0.5, 0.0, -3.5]), np.array([0.5, 1.0, -2.5])  # box
        self.c, self.r = np.array([0.0, 0.6, -3.0]), 0.6  # sphere

    def hit(self, o, d):
        """Nearest hit t [N] (inf: none) and world normal [N, 3] of rays o + t·d."""
        t_floor = np.where(d[:, 1] < -1e-9, -o[:, 1] / np.minimum(d[:, 1], -1e-9), np.inf)
        t_floor = np.where(t_floor > 1e-6, t_floor, np.inf)
        n_floor = np.broadcast_to([0.0, 1.0, 0.0], d.shape)
        if self.body == "box":
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d
                t0, t1 = (self.lo - o) * inv, (self.hi - o) * inv
            tn, tf = np.minimum(t0, t1), np.maximum(t0, t1)
            t_in, t_out = np.nanmax(tn, 1), np.nanmin(tf, 1)
            ok = (t_in <= t_out) & (t_out > 1e-6)
            t_b = np.where(ok, np.where(t_in > 1e-6, t_in, np.inf), np.inf)
            axis = np.nanargmax(tn, 1)
            n_b = np.zeros_like(d)
            n_b[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
        else:
            oc = o - self.c
            b = np.sum(oc * d, 1)
            disc = b * b - (np.sum(oc * oc, 1) - self.r ** 2)
            t_b = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
            t_b = np.where(t_b > 1e-6, t_b, np.inf)
            n_b = (o + t_b[:, None] * d - self.c) / self.r
        body = t_b < t_floor
        return np.where(body, t_b, t_floor), np.where(body[:, None], n_b, n_floor)

    def gbuffers(self):
        """One frame: (depth [1, H, W], camera-space normal [1, H, W, 3], cover, world points, world normals)."""
        rays_c = camera_rays(H, W, FOV).reshape(-1, 3)
        R = self.cam[:3, :3]
        d = rays_c @ R.T
        o = np.broadcast_to(self.cam[:3, 3], d.shape)
        t, n_w = self.hit(o, d)
        cover = np.isfinite(t) & (t < 12.0)
        t = np.where(cover, t, 0.0)
        depth = (t * -rays_c[:, 2]).reshape(1, H, W)
        n_c = (n_w @ R).reshape(1, H, W, 3)
        return depth.astype(np.float32), n_c.astype(np.float32), cover.reshape(1, H, W), o + t[:, None] * d, n_w

    def true_visibility(self, env, points, normals, cover):
        """∫ v L max(0, n·l) dω / ∫ L max(0, n·l) dω over every texel of ``env``, v from the true geometry."""
        h, w = env.shape[:2]
        dirs = equirect_directions(h, w).reshape(-1, 3)
        e = (env.reshape(-1, 3) @ [0.2126, 0.7152, 0.0722]) * _solid_angles(h, w).ravel()
        keep = e > 0
        dirs, e = dirs[keep], e[keep]
        out = np.ones(len(points))
        for m in np.flatnonzero(cover.ravel()):
            cos = dirs @ normals[m]
            up = cos > 0
            o = np.broadcast_to(points[m] + 1e-4 * normals[m], (int(up.sum()), 3))
            t, _ = self.hit(o, dirs[up])
            wt = e[up] * cos[up]
            out[m] = np.sum(wt * ~np.isfinite(t)) / np.sum(wt)
        return out.reshape(1, H, W)


def _hint(scene: Scene, env, rays: int, steps: int = 24):
    depth, n_c, cover, _, _ = scene.gbuffers()
    gb = {"normal": n_c * cover[..., None], "depth": depth[..., None], "albedo": np.full((1, H, W, 3), 0.5, np.float32)}
    h = radiance_hints(gb, env, scene.cam[None], FOV, None, cover[..., None].astype(np.float32),
                       HintQuality(rays, steps))
    return h["visibility"][..., 0]


@pytest.fixture(scope="module")
def box():
    scene = Scene("box")
    env, _ = sun_sky_env()
    depth, n_c, cover, pts, nrm = scene.gbuffers()
    ref = reference_visibility(depth, cover, n_c, scene.cam[None, :3, :3], np.array([FOV]),
                               env, 24)
    true = scene.true_visibility(env, pts, nrm, cover)
    return scene, env, cover, ref, true


def test_scene_is_what_the_checks_need(box):
    """The constructed scene has a sun shadow on the floor, lit floor, and the box's faces in view."""
    scene, env, cover, ref, true = box
    assert cover.mean() > 0.9
    assert (true[cover] < 0.2).mean() > 0.05  # the sun's shadow: the sky alone
    assert (true[cover] > 0.95).mean() > 0.3


def test_converges_to_the_exhaustive_march(box):
    """As rays grow the estimate approaches every texel marched through the same test (error shrinks,
    and is small at 96 rays); it is right in expectation at the default ray count (signed mean ≈ 0)."""
    scene, env, cover, ref, _ = box
    errs = {k: float(np.abs(_hint(scene, env, k) - ref)[cover].mean()) for k in (4, 12, 96)}
    assert errs[4] > errs[12] > errs[96], errs
    assert errs[96] < 0.03, errs
    bias = float((_hint(scene, env, 12) - ref)[cover].mean())
    assert abs(bias) < 0.02, bias


def test_sun_shadow_is_lit_by_the_sky(box):
    """Inside the sun's shadow the sky still reaches: the hint is near the true share there (the sky's share
    of the irradiance, less what the box hides of it), not black. (Pixels whose occluder the depth buffer
    cannot show, rays entering the box through a face out of view, are left out: where the exhaustive march
    of the same buffer sees the sun.)"""
    scene, env, cover, ref, true = box
    est = _hint(scene, env, 12)
    shadow = cover & (true < 0.2) & (ref < 0.2)
    assert shadow.sum() > 20
    assert abs(float(est[shadow].mean() - true[shadow].mean())) < 0.03, (est[shadow].mean(), true[shadow].mean())
    assert float(est[shadow].min()) > 0.5 * float(true[shadow].min())


def test_matches_the_true_visibility_where_screen_space_can_see(box):
    """Over the floor and the box's visible faces the hint is as close to the ray-cast truth as the
    exhaustive march of the same buffer is (what screen space cannot see, it cannot see either), within
    0.01 on average: the sampling adds little to the depth buffer's own error."""
    scene, env, cover, ref, true = box
    est = _hint(scene, env, 12)
    floor = float(np.abs(ref - true)[cover].mean())
    assert float(np.abs(est - true)[cover].mean()) < floor + 0.01, floor


def test_no_self_shadow_specks_on_a_convex_body():
    """A sphere cannot shadow itself: where the sun is above a sphere pixel's horizon and nothing but the
    sphere lies between, its hint stays near 1, and no covered pixel falls below 0.3 of its 5×5 median."""
    scene = Scene("sphere")
    env, sun = sun_sky_env()
    depth, n_c, cover, pts, nrm = scene.gbuffers()
    true = scene.true_visibility(env, pts, nrm, cover)
    est = _hint(scene, env, 12)
    sphere = cover & (np.abs(pts[:, 1].reshape(1, H, W)) > 1e-3)
    lit = sphere & (true > 0.95)
    assert lit.sum() > 30
    assert float(est[lit].min()) > 0.8, float(est[lit].min())
    padded = np.pad(np.where(cover, est, np.nan)[0], 2, mode="edge")
    med = np.nanmedian(np.lib.stride_tricks.sliding_window_view(padded, (5, 5)), axis=(-2, -1))
    specks = sphere[0] & (est[0] < 0.3 * med)
    assert int(specks.sum()) == 0


def test_sample_set_is_fixed_across_frames():
    """Two identical frames get identical hints (each pixel's rays depend on the pixel only)."""
    scene = Scene("box")
    env, _ = sun_sky_env()
    depth, n_c, cover, _, _ = scene.gbuffers()
    gb = {"normal": np.repeat(n_c * cover[..., None], 2, 0), "depth": np.repeat(depth[..., None], 2, 0)}
    h = radiance_hints(gb, env, np.repeat(scene.cam[None], 2, 0), FOV, None,
                       np.repeat(cover[..., None].astype(np.float32), 2, 0))["visibility"]
    np.testing.assert_array_equal(h[0], h[1])
    assert (h[0] < 0.5).any()


def test_no_pixel_faces_the_light():
    """A wall facing the camera with the sun behind it: no pixel has a bright light to march toward, and
    the hint is the sky's alone (this crashed once: a frame with no bright ray to rotate)."""
    env, _ = sun_sky_env()
    d = equirect_directions(*env.shape[:2])
    sun = np.array([0.0, 0.3, -1.0]) / np.linalg.norm([0.0, 0.3, -1.0])  # behind a wall that faces +z
    env = np.where(d[..., 1:2] > 0, 1.0, 0.0) * np.ones(3, np.float32)
    j, i = np.unravel_index(np.argmax(d.reshape(-1, 3) @ sun), d.shape[:2])
    env[j, i] = 1e4
    F = 2
    depth = np.full((F, H, W, 1), 3.0, np.float32)
    normal = np.broadcast_to(np.float32([0, 0, 1]), (F, H, W, 3)).copy()
    gb = {"normal": normal, "depth": depth, "albedo": np.full((F, H, W, 3), 0.5, np.float32)}
    vis = radiance_hints(gb, env.astype(np.float32), np.broadcast_to(np.eye(4), (F, 4, 4)), FOV, None,
                         np.ones((F, H, W, 1), np.float32), HintQuality(8, 12))["visibility"]
    assert np.all(np.isfinite(vis)) and np.allclose(vis, 1.0)  # a lone plane occludes nothing
