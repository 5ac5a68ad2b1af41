"""synth: env convention in the path tracer, camera-space G-buffers, determinism, CLI."""
import json

import numpy as np
import pytest

pytest.importorskip("mitsuba")

from runtime.encodings import equirect_directions, rotation_y, sample_env
from runtime.errors import DiffrenError
from runtime.formats import Camera, read_clip
from synth.envmaps import ENV_KINDS, horizontal_irradiance, make_env, patch_env
from synth.render import make_integrators, mitsuba, mitsuba_env_grid, render_clip, render_frame, scene_dict
from synth.scene import Material, SceneDesc, Shape, look_at, make_scene

WHITE = Material(np.array([0.8, 0.8, 0.8], np.float32), 1.0, 0.0)


def _sphere_scene(env, cam_to_world, fov=30.0, env_to_world=None, radius=1.0, material=WHITE):
    e2w = np.eye(3) if env_to_world is None else env_to_world
    return SceneDesc(0, "objects", [Shape("sphere", material, center=np.zeros(3), radius=radius)],
                     [Camera(fov, cam_to_world)], env, e2w[None])


def _render(desc, res=48, spp=16, aov_spp=4, beauty=True):
    mi = mitsuba()
    cam = desc.cameras[0]
    main = mi.load_dict(scene_dict(mi, desc, env_to_world=desc.env_to_world[0]))
    sub = mi.load_dict(scene_dict(mi, desc, substitute=True))
    return render_frame(mi, main, sub, make_integrators(mi), cam.cam_to_world, cam.fov_y_deg, res, spp, aov_spp,
                        seed=3, beauty=beauty)


# --------------------------------------------------------------------------- env convention


def test_env_patch_direction_in_runtime_map():
    env = patch_env(32, [1.0, 0.0, 0.0])
    H, W = env.shape[:2]
    w = env[..., 0] / env[..., 0].sum()
    jj, ii = np.mgrid[0:H, 0:W]
    j, i = float((w * jj).sum()), float((w * ii).sum())  # radiance-weighted centre texel
    # +X is u = 0.25 on the horizon (v = 0.5): column W/4, row H/2 (DESIGN §3.3)
    assert abs(i + 0.5 - 0.25 * W) < 0.1 and abs(j + 0.5 - 0.5 * H) < 0.1
    assert equirect_directions(H, W)[int(j), int(i)] @ np.array([1.0, 0.0, 0.0]) > 0.99
    # texel (W/4, H/2) of the runtime's direction map itself
    assert np.allclose(equirect_directions(H, W)[H // 2, W // 4], [1, 0, 0], atol=0.1)


def test_mitsuba_envmap_matches_runtime_lookup():
    """Mitsuba's envmap, fed mitsuba_env_grid(E), returns sample_env(E, d) in every direction."""
    mi = mitsuba()
    import drjit as dr

    rng = np.random.default_rng(1)
    env = (rng.random((16, 32, 3)) * 10).astype(np.float32)
    R = rotation_y(0.7)
    em = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(mitsuba_env_grid(env)),
                       "to_world": mi.ScalarTransform4f([[*R[0], 0], [*R[1], 0], [*R[2], 0], [0, 0, 0, 1]])})
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    si = dr.zeros(mi.SurfaceInteraction3f, len(d))
    si.wi = mi.Vector3f(*(-d.T))
    got = np.array(em.eval(si)).reshape(3, -1).T
    want = sample_env(env, d @ R)  # world direction d shows E(R⁻¹ d)
    assert np.allclose(got, want, rtol=1e-4, atol=1e-4), np.abs(got - want).max()


def _lit_sphere(light, rot=None, res=48, spp=32):
    env = patch_env(32, light, radius_deg=15.0, radiance=40.0)
    cam = look_at([0.0, 0.0, 4.0], [0.0, 0.0, 0.0])  # camera right = world +X, up = +Y
    e2w = None if rot is None else rotation_y(rot)
    b = _render(_sphere_scene(env, cam, env_to_world=e2w), res=res, spp=spp)
    return b["normal"], b["alpha"][..., 0] > 0.999, b["rgb"].mean(-1)


@pytest.mark.parametrize("light, axis", [([1.0, 0.0, 0.0], 0), ([0.0, 1.0, 0.0], 1), ([-1.0, 0.0, 0.0], 0)])
def test_env_patch_lights_matching_side(light, axis):
    """A bright texel at direction d lights the sphere's side whose camera-space normal is d."""
    n, full, lum = _lit_sphere(light)
    s = light[axis]
    lit, dark = full & (s * n[..., axis] > 0.5), full & (s * n[..., axis] < -0.3)
    assert lit.sum() > 10 and dark.sum() > 10
    assert lum[lit].mean() > 5.0 * max(lum[dark].mean(), 1e-3)


def test_env_to_world_rotates_the_light():
    """env_to_world R shows E(R⁻¹ d): R = rot_y(−90°) moves the +X patch to +Z (facing the camera)."""
    n, full, front_lum = _lit_sphere([1.0, 0.0, 0.0], rot=-np.pi / 2)
    _, _, back_lum = _lit_sphere([1.0, 0.0, 0.0], rot=np.pi / 2)  # patch moved to −Z, behind the sphere
    assert np.allclose(rotation_y(-np.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    centre = full & (n[..., 2] > 0.9)
    assert centre.sum() > 10
    assert front_lum[centre].mean() > 20.0 * max(back_lum[centre].mean(), 1e-3)
    assert np.abs(front_lum[full & (n[..., 0] > 0.5)].mean() / front_lum[full & (n[..., 0] < -0.5)].mean() - 1) < 0.2


# --------------------------------------------------------------------------- G-buffers


def test_camera_space_normals_and_depth():
    D, r, res = 4.0, 1.0, 32
    cam = look_at([0.0, 1.0, D], [0.0, 1.0, 0.0])
    desc = _sphere_scene(np.ones((16, 32, 3), np.float32), cam, fov=40.0, radius=r,
                         material=Material(np.array([0.2, 0.5, 0.7], np.float32), 0.3, 1.0))
    desc.shapes[0].center = np.array([0.0, 1.0, 0.0])
    b = _render(desc, res=res, spp=4, aov_spp=16, beauty=False)
    A = b["alpha"][..., 0]
    n, Z = b["normal"], b["depth"][..., 0]
    cov, full = A > 0, A > 0.999
    assert full.sum() > 100 and (~cov).sum() > 100
    # premultiplied unit normals facing the camera
    assert np.allclose(np.linalg.norm(n, axis=-1)[cov], A[cov], atol=1e-4)
    assert np.all(n[full][:, 2] > 0)
    c = res // 2
    assert n[c, c + 4, 0] > 0.2 and n[c - 5, c, 1] > 0.2   # right of centre: +x; above (row 0 = top): +y
    assert n[c, c - 5, 0] < -0.2 and n[c + 4, c, 1] < -0.2
    # view-space Z: centre ≈ D − r, and everywhere Z = D − r·n_z on the sphere
    assert abs(Z[c, c] - (D - r)) < 0.01
    assert np.allclose(Z[full], D - r * n[full][:, 2], atol=5e-3)
    # constant materials: albedo, roughness, metallic = value × A
    assert np.allclose(b["albedo"][full], [0.2, 0.5, 0.7], atol=1e-3)
    assert np.allclose(b["roughness"][..., 0], 0.3 * A, atol=1e-3)
    assert np.allclose(b["metallic"][..., 0], A, atol=1e-3)
    # nothing where A = 0
    for name in ("albedo", "normal", "depth", "roughness", "metallic"):
        assert np.all(b[name][~cov] == 0), name


def test_scene_clip_buffers_consistent():
    desc = make_scene(5, "scenes", frames=2, env_height=32)
    clip = render_clip(desc, res=32, spp=4, aov_spp=4)
    b = clip.buffers
    A = b["alpha"][..., 0]
    assert set(b) == {"rgb", "alpha", "albedo", "normal", "depth", "roughness", "metallic"}
    assert all(np.all(np.isfinite(v)) for v in b.values())
    cov = A > 0
    assert np.all(b["depth"][..., 0][cov] > 0) and np.all(b["normal"][..., 2][A > 0.999] > -1e-3)
    for name in ("albedo", "roughness", "metallic"):
        assert np.all(b[name] <= A[..., None] + 1e-6) and np.all(b[name][~cov] == 0)
    assert clip.env_to_world.shape == (2, 3, 3)
    # the camera moves in a 'scenes' clip, not in an 'objects' clip
    assert not np.allclose(clip.cameras[0].cam_to_world, clip.cameras[1].cam_to_world)
    obj = make_scene(5, "objects", frames=3, env_height=32)
    assert np.allclose(obj.cameras[0].cam_to_world, obj.cameras[2].cam_to_world)
    assert not np.allclose(obj.env_to_world[0], obj.env_to_world[2])


# --------------------------------------------------------------------------- scene + env generation


def test_scene_pure_function_of_seed_and_no_interpenetration():
    for seed in range(30):
        a, b = make_scene(seed, "mixed", frames=4, env_height=16), make_scene(seed, "mixed", frames=4, env_height=16)
        assert a.describe() == b.describe() and np.array_equal(a.env, b.env)
        objs = a.shapes[1:]
        assert 1 <= len(objs) <= 3 and a.shapes[0].type == "plane"
        for s in objs:
            m = s.material
            assert 0.05 <= m.roughness <= 1.0 and 0.0 <= m.metallic <= 1.0
        foot = []
        for s in objs:  # centre and footprint radius in the xz plane
            if s.type == "sphere":
                foot.append((s.center[[0, 2]], s.radius))
                assert abs(s.center[1] - s.radius) < 1e-9  # resting on the floor
            elif s.type == "cylinder":
                c = (s.p0 + s.p1) / 2
                lying = abs(s.p1[1] - s.p0[1]) < 1e-9
                foot.append((c[[0, 2]], np.hypot(np.linalg.norm(s.p1 - s.p0) / 2, s.radius) if lying else s.radius))
            else:
                sx, sz = np.linalg.norm(s.to_world[:3, 0]), np.linalg.norm(s.to_world[:3, 2])
                foot.append((s.to_world[[0, 2], 3], np.hypot(sx, sz)))
        for i in range(len(foot)):
            for j in range(i):
                assert np.linalg.norm(foot[i][0] - foot[j][0]) > foot[i][1] + foot[j][1]
    assert make_scene(1, "scenes").describe() != make_scene(2, "scenes").describe()


@pytest.mark.parametrize("kind", ENV_KINDS)
def test_env_maps_hdr(kind):
    env, info = make_env(np.random.default_rng(3), 32, kind)
    assert env.shape == (32, 64, 3) and env.dtype == np.float32 and np.all(np.isfinite(env)) and env.min() >= 0
    assert abs(horizontal_irradiance(env) / np.pi - info["exposure"]) < 1e-3 * info["exposure"]
    if kind in ("sky", "studio"):
        assert env.max() > 100 * np.median(env)  # real dynamic range


# --------------------------------------------------------------------------- determinism + CLI


def test_same_seed_same_arrays():
    desc = make_scene(11, "mixed", frames=2, env_height=16)
    c1 = render_clip(desc, res=24, spp=4, aov_spp=2)
    c2 = render_clip(make_scene(11, "mixed", frames=2, env_height=16), res=24, spp=4, aov_spp=2)
    for k in c1.buffers:
        assert np.array_equal(c1.buffers[k], c2.buffers[k]), k


def test_cli_resumable_sharded(tmp_path):
    from synth.cli import clip_seed, main

    common = ["--clips", "3", "--seed", "7", "--res", "16", "--frames", "2", "--spp", "2", "--env-res", "16",
              "--no-progress"]
    assert main(["--out", str(tmp_path / "a"), "--shard", "1/2", *common]) == 0
    assert sorted(p.name for p in (tmp_path / "a").glob("clip_*")) == ["clip_00001"]
    assert main(["--out", str(tmp_path / "a"), *common]) == 0  # renders 0 and 2, skips 1
    idx = json.loads((tmp_path / "a" / "index.json").read_text())
    assert [c["name"] for c in idx["clips"]] == ["clip_00000", "clip_00001", "clip_00002"]
    assert [c["seed"] for c in idx["clips"]] == [clip_seed(7, k) for k in range(3)]
    clip = read_clip(tmp_path / "a" / "clip_00001")
    assert clip.frames == 2 and clip.width == 16 and clip.env is not None and clip.env_to_world.shape == (2, 3, 3)
    mtime = (tmp_path / "a" / "clip_00001" / "clip.json").stat().st_mtime_ns
    assert main(["--out", str(tmp_path / "a"), *common]) == 0
    assert (tmp_path / "a" / "clip_00001" / "clip.json").stat().st_mtime_ns == mtime
    with pytest.raises(DiffrenError, match="other settings"):
        main(["--out", str(tmp_path / "a"), *common[:-1], "--spp", "3"])
    for bad in (["--shard", "2/2"], ["--shard", "x"], ["--clips", "0"], ["--kind", "nope"]):
        with pytest.raises(DiffrenError):
            main(["--out", str(tmp_path / "b"), *common, *bad])


def test_relit_twin_has_same_geometry_other_light(tmp_path):
    """--relit renders the same scene and cameras under a different env map."""
    from runtime.formats import read_clip
    from synth.cli import main

    main(["--out", str(tmp_path / "d"), "--clips", "1", "--seed", "5", "--res", "16", "--frames", "2",
          "--spp", "2", "--env-res", "8", "--relit", "--no-progress", "--threads", "1"])
    a = read_clip(tmp_path / "d" / "clip_00000")
    b = read_clip(tmp_path / "d" / "clip_00000.relit")
    np.testing.assert_array_equal(a.buffers["normal"], b.buffers["normal"])
    np.testing.assert_array_equal(a.buffers["albedo"], b.buffers["albedo"])
    assert not np.array_equal(a.env, b.env)
    assert not np.array_equal(a.buffers["rgb"], b.buffers["rgb"])
