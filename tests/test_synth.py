"""synth: env convention in the path tracer, camera-space G-buffers, determinism, CLI."""
import json

import numpy as np
import pytest

pytest.importorskip("mitsuba")

from diffren.runtime.encodings import equirect_directions, rotation_y, sample_env
from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import Camera, read_clip
from diffren.synth.envmaps import ENV_KINDS, horizontal_irradiance, make_env, patch_env, preetham_sky
from diffren.synth.meshes import MESH_KINDS, superquadric, torus
from diffren.synth.render import make_integrators, mitsuba, mitsuba_env_grid, render_clip, render_frame, scene_dict
from diffren.synth.scene import (CAMERA_PATHS, DISK_LIFT, MATERIAL_CLASSES, SHAPE_TYPES, Material, SceneDesc, Shape, _random_object, look_at, make_scene, projected_extent, random_material)
from diffren.synth.textures import MAX_BASE_COLOR

WHITE = Material(np.array([0.8, 0.8, 0.8], np.float32), 1.0, 0.0)


def _sphere_scene(env, cam_to_world, fov=30.0, env_to_world=None, radius=1.0, material=WHITE):
    e2w = np.eye(3) if env_to_world is None else env_to_world
    return SceneDesc(0, "objects", [Shape("sphere", material, center=np.zeros(3), radius=radius)],
                     [Camera(fov, cam_to_world)], env, e2w[None])


def _render(desc, res=48, spp=16, aov_spp=4, beauty=True, max_depth=6):
    mi = mitsuba()
    cam = desc.cameras[0]
    main = mi.load_dict(scene_dict(mi, desc, env_to_world=desc.env_to_world[0]))
    sub = mi.load_dict(scene_dict(mi, desc, substitute=True))
    return render_frame(mi, main, sub, make_integrators(mi, max_depth), cam.cam_to_world, cam.fov_y_deg, res, spp,
                        aov_spp, seed=3, beauty=beauty)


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


def _footprints(shapes):
    """(xz centre, radius) of a circle holding each shape's xz projection, from its geometry."""
    out = []
    for s in shapes:
        if s.type == "sphere":
            out.append((s.center[[0, 2]], s.radius))
            continue
        p = s.points()[:, [0, 2]]
        c = (p.min(0) + p.max(0)) / 2
        out.append((c, np.linalg.norm(p - c, axis=1).max()))
    return out


def test_scene_pure_function_of_seed_resting_no_interpenetration_and_variety():
    seen = {"shape": set(), "env": set(), "path": set(), "material": set()}
    for seed in range(40):
        a, b = make_scene(seed, "mixed", frames=4, env_height=16), make_scene(seed, "mixed", frames=4, env_height=16)
        assert a.describe() == b.describe() and np.array_equal(a.env, b.env)
        objs = a.shapes[1:]
        assert 1 <= len(objs) <= 5 and a.shapes[0].type == "plane"
        for s in objs:
            m = s.material
            assert 0.05 <= m.roughness <= 1.0 and 0.0 <= m.metallic <= 1.0
            for t in (m.texture, m.rough_tex, m.metal_tex):
                assert t is None or (t.min() >= 0 and t.max() <= 1)
            assert np.all(m.base_color <= MAX_BASE_COLOR + 1e-6) and (m.texture is None or m.texture.max() <= MAX_BASE_COLOR + 1e-6)
            lo = s.points()[:, 1].min()
            assert -1e-6 <= lo <= DISK_LIFT + 1e-6, (s.type, lo)  # resting on the floor, not in it
            seen["shape"].add(s.mesh_kind or s.type)
            seen["material"].add(m.info["class"])
        fp = _footprints(objs)
        for i in range(len(fp)):
            for j in range(i):
                assert np.linalg.norm(fp[i][0] - fp[j][0]) > fp[i][1] + fp[j][1]
        seen["env"].add(a.info["env"]["kind"])
        seen["path"].add(a.info["camera_path"])
    assert seen["shape"] >= set(SHAPE_TYPES) - {"disk"} and seen["path"] == set(CAMERA_PATHS)
    assert len(seen["env"]) >= 4 and seen["material"] == set(MATERIAL_CLASSES)
    assert make_scene(1, "scenes").describe() != make_scene(2, "scenes").describe()


@pytest.mark.parametrize("kind", MESH_KINDS)
def test_meshes_closed_outward_with_agreeing_normals(kind):
    for seed in range(4):
        shape = _random_object(np.random.default_rng(seed), kind, 0.6)
        m = shape.mesh
        assert m.signed_volume() > 0
        # watertight and consistently wound: after welding equal positions every directed
        # edge appears once and its reverse once
        _, inv = np.unique(np.round(m.positions, 6), axis=0, return_inverse=True)
        f = inv.reshape(-1)[m.faces]
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e = e[e[:, 0] != e[:, 1]]
        fwd = {tuple(x) for x in e.tolist()}
        assert len(fwd) == len(e), "an edge is used twice in one direction"
        assert all((b, a) in fwd for a, b in fwd), "an edge without a reverse: the mesh has a hole"
        fn = m.face_normals()
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        agree = np.einsum("ij,ij->i", np.repeat(fn, 3, 0), m.normals[m.faces.reshape(-1)])
        assert np.allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-6) and np.mean(agree > 0) > 0.99


def test_camera_framing_fill():
    for seed in range(24):
        d = make_scene(seed, "mixed", frames=4, env_height=8)
        P = np.concatenate([s.points() for s in d.shapes[1:]])
        ext = [projected_extent(P, c.cam_to_world, c.fov_y_deg) for c in d.cameras]
        fill, path = d.info["fill"], d.info["camera_path"]
        if path in ("static", "orbit"):
            assert np.allclose(ext, fill, atol=1e-3), (path, ext, fill)
        elif path == "dolly":
            assert max(ext) <= min(fill + 0.1, 1.1) + 1e-3 and min(ext) < 0.9 * max(ext)
        else:  # pan: the objects slide across the frame, at most a little cropped
            assert max(ext) <= 1.25
        if path != "static":
            assert not np.allclose(d.cameras[0].cam_to_world, d.cameras[-1].cam_to_world)


def test_object_coverage_of_rendered_frames():
    """Objects fill a good part of the frame (the measure `diffren synth stats` reports)."""
    from diffren.runtime.io.formats import Clip
    from diffren.synth.stats import object_mask

    fr = {"objects": [], "scenes": []}
    for seed in range(8):
        desc = make_scene(100 + seed, "objects" if seed % 2 == 0 else "scenes", frames=1, env_height=8)
        b = _render(desc, res=24, spp=1, aov_spp=2, beauty=False)
        clip = Clip({k: v[None] for k, v in b.items()}, desc.cameras)
        fr[desc.kind].append(object_mask(clip, 0).mean())
    assert min(fr["objects"]) > 0.15 and np.mean(fr["objects"]) > 0.25, fr
    assert min(fr["scenes"]) > 0.05 and np.mean(fr["scenes"]) > 0.12, fr


@pytest.mark.parametrize("kind", ENV_KINDS)
def test_env_maps_hdr(kind):
    env, info = make_env(np.random.default_rng(3), 32, kind)
    assert env.shape == (32, 64, 3) and env.dtype == np.float32 and np.all(np.isfinite(env)) and env.min() >= 0
    assert abs(horizontal_irradiance(env) / np.pi - info["exposure"]) < 1e-3 * info["exposure"]
    if kind in ("sky", "studio"):
        assert env.max() > 100 * np.median(env)  # real dynamic range


def test_lowsun_env_is_a_low_hard_sun_and_only_on_request():
    """``--env-kind lowsun``: a one-texel sun 4–20° above the horizon carrying most of the light; the
    random mix never draws it."""
    for seed in range(6):
        env, info = make_env(np.random.default_rng(seed), 64, "lowsun")
        elev = np.degrees(np.arcsin(info["sun_dir"][1]))
        assert 4.0 <= elev <= 20.0 and info["hard_sun"] and info["kind"] == "lowsun"
        assert 20.0 <= info["sun_to_sky"] <= 100.0
    assert "lowsun" not in ENV_KINDS


# --------------------------------------------------------------------------- determinism + CLI


def test_same_seed_same_arrays():
    desc = make_scene(11, "mixed", frames=2, env_height=16)
    c1 = render_clip(desc, res=24, spp=4, aov_spp=2)
    c2 = render_clip(make_scene(11, "mixed", frames=2, env_height=16), res=24, spp=4, aov_spp=2)
    for k in c1.buffers:
        assert np.array_equal(c1.buffers[k], c2.buffers[k]), k


def test_cli_resumable_sharded(tmp_path):
    from diffren.synth.cli import clip_seed, main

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
    from diffren.runtime.io.formats import read_clip
    from diffren.synth.cli import main

    main(["--out", str(tmp_path / "d"), "--clips", "1", "--seed", "5", "--res", "16", "--frames", "2",
          "--spp", "2", "--env-res", "8", "--relit", "--no-progress", "--threads", "1"])
    a = read_clip(tmp_path / "d" / "clip_00000")
    b = read_clip(tmp_path / "d" / "clip_00000.relit")
    np.testing.assert_array_equal(a.buffers["normal"], b.buffers["normal"])
    np.testing.assert_array_equal(a.buffers["albedo"], b.buffers["albedo"])
    assert not np.array_equal(a.env, b.env)
    assert not np.array_equal(a.buffers["rgb"], b.buffers["rgb"])


# --------------------------------------------------------------------------- furnace + energy


def _furnace(shapes, L=0.7, res=32, spp=64, max_depth=6):
    env = np.full((8, 16, 3), L, np.float32)
    desc = SceneDesc(0, "objects", shapes, [Camera(30.0, look_at([0.0, 0.0, 4.0], [0.0, 0.0, 0.0]))], env, np.eye(3)[None])
    b = _render(desc, res=res, spp=spp, aov_spp=4, max_depth=max_depth)
    return b["rgb"].mean(-1) / L, b["alpha"][..., 0]


def test_white_furnace():
    """A white Lambertian object in a constant environment of radiance L renders L (path tracer)."""
    white = Material(np.ones(3, np.float32), 1.0, 0.0, model="diffuse")
    img, A = _furnace([Shape("sphere", white, center=np.zeros(3), radius=1.0)])
    assert (A > 0.999).sum() > 200
    assert abs(img.mean() - 1) < 0.01 and np.percentile(np.abs(img - 1), 99) < 0.15
    # a non-convex procedural mesh: interreflections, so a deep path (still L within noise)
    t = torus(0.9, 0.35).transformed(np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]), np.zeros(3))
    img, A = _furnace([Shape("mesh", white, mesh=t, mesh_kind="torus")], max_depth=64)
    cov = A > 0.999
    assert cov.sum() > 150 and abs(img[cov].mean() - 1) < 0.03 and abs(img.mean() - 1) < 0.02


def test_materials_conserve_energy_in_furnace():
    """Every principled material the generator uses reflects at most L in a furnace of radiance L:
    the brightest base colour allowed, across roughness and metallic, and drawn materials."""
    rng = np.random.default_rng(0)
    top = np.full(3, MAX_BASE_COLOR, np.float32)
    mats = [Material(top, r, m) for r, m in ((0.05, 0.0), (0.5, 0.0), (1.0, 0.0), (0.05, 1.0), (0.5, 0.5))]
    mats += [random_material(rng) for _ in range(3)]
    for m in mats:
        img, A = _furnace([Shape("sphere", m, center=np.zeros(3), radius=1.0)], spp=32)
        cov = A > 0.999
        assert img[cov].mean() <= 1.0 + 0.005, (m.describe(), img[cov].mean())


# --------------------------------------------------------------------------- G-buffers (more)


def test_textured_roughness_metallic_are_what_was_shaded():
    """Textured roughness / metallic in the G-buffer = the tiles looked up at each sample's uv:
    tiles linear in u (roughness) and v (metallic) must read back the pixel's mean uv."""
    mi = mitsuba()
    n = 64
    ramp = ((np.arange(n) + 0.5) / n).astype(np.float32)
    mat = Material(np.full(3, 0.5, np.float32), 0.5, 0.5, rough_tex=np.tile(ramp, (n, 1)),
                   metal_tex=np.tile(ramp[:, None], (1, n)), wrap="clamp")
    desc = _sphere_scene(np.ones((8, 16, 3), np.float32), look_at([0.0, 0.0, 4.0], [0.0, 0.0, 0.0]), material=mat)
    b = _render(desc, res=32, spp=4, aov_spp=8, beauty=False)
    sub = mi.load_dict(scene_dict(mi, desc, substitute=True))
    from diffren.synth.render import sensor_dict

    sensor = mi.load_dict(sensor_dict(mi, desc.cameras[0].cam_to_world, 30.0, 32, 8))
    uv = np.array(mi.render(sub, sensor=sensor, integrator=mi.load_dict({"type": "aov", "aovs": "uv:uv", "block_size": 32}),
                            spp=8, seed=(3 ^ 0x5BD1E995) & 0xFFFFFFFF))[..., :2]
    A = b["alpha"][..., 0]
    full = A > 0.999
    u, v = uv[..., 0] / np.maximum(A, 1e-6), uv[..., 1] / np.maximum(A, 1e-6)
    inner = full & (u > 1.5 / n) & (u < 1 - 1.5 / n) & (v > 1.5 / n) & (v < 1 - 1.5 / n)
    assert inner.sum() > 150
    assert np.allclose(b["roughness"][..., 0][inner], u[inner], atol=2e-3)
    assert np.allclose(b["metallic"][..., 0][inner], v[inner], atol=2e-3)
    assert np.ptp(b["roughness"][..., 0][inner]) > 0.3 and np.ptp(b["metallic"][..., 0][inner]) > 0.3


def test_mesh_sphere_gbuffers_match_primitive_sphere():
    """A tessellated unit sphere (superquadric ε = 1) gives the primitive sphere's normals and depth."""
    cam = look_at([0.0, 0.0, 4.0], [0.0, 0.0, 0.0])
    env = np.ones((8, 16, 3), np.float32)
    prim = _render(_sphere_scene(env, cam), res=32, spp=1, aov_spp=8, beauty=False)
    mesh = superquadric(1.0, 1.0, 1.0, 1.0, 1.0, nu=96, nv=64)
    desc = SceneDesc(0, "objects", [Shape("mesh", WHITE, mesh=mesh, mesh_kind="superquadric")], [Camera(30.0, cam)],
                     env, np.eye(3)[None])
    tri = _render(desc, res=32, spp=1, aov_spp=8, beauty=False)
    both = (prim["alpha"][..., 0] > 0.999) & (tri["alpha"][..., 0] > 0.999)
    assert both.sum() > 200
    cos = np.sum(prim["normal"][both] * tri["normal"][both], -1)
    assert np.mean(cos) > 0.999 and np.min(cos) > 0.99
    assert np.allclose(prim["depth"][both], tri["depth"][both], atol=0.01)


def test_scene_gbuffers_facing_camera_and_depth_geometry():
    """Random v2 scenes: unit normals facing the viewer, depth that puts every surface point
    on or above the floor and floor pixels on it, buffers zero where A = 0."""
    from diffren.runtime.io.formats import Clip
    from diffren.synth.stats import object_mask, world_points

    for seed in (3, 4, 9, 12):
        desc = make_scene(seed, "mixed", frames=1, env_height=8)
        b = _render(desc, res=32, spp=1, aov_spp=4, beauty=False)
        A = b["alpha"][..., 0]
        cov, full = A > 0, A > 0.999
        n = b["normal"]
        assert np.allclose(np.linalg.norm(n, axis=-1)[cov], A[cov], atol=2e-3)
        res, cam = A.shape[0], desc.cameras[0]
        t = np.tan(np.deg2rad(cam.fov_y_deg) / 2)
        x = ((np.arange(res) + 0.5) / res * 2 - 1) * t
        ray = np.stack(np.broadcast_arrays(x[None, :], -x[:, None], -np.ones((res, res))), -1)
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        facing = -np.sum(n * ray, -1)[full]
        assert np.mean(facing > 0) > 0.99 and facing.min() > -0.3  # shading normals may tilt at silhouettes
        p = world_points(b["depth"], b["alpha"], cam.cam_to_world, cam.fov_y_deg)
        pix = 2 * t / res * b["depth"][..., 0] / np.maximum(A, 1e-6)
        assert np.all(p[..., 1][full] > -1.5 * pix[full] - 1e-3)  # nothing below the floor
        clip = Clip({k: v[None] for k, v in b.items()}, desc.cameras)
        # floor pixels (a few are object bottoms touching the floor: hence 90 %)
        floor = full & ~object_mask(clip, 0) & (np.abs(p[..., 1]) < 1e-3)
        up_cam = cam.cam_to_world[:3, :3].T @ np.array([0.0, 1.0, 0.0])  # the floor's normal in camera space
        assert floor.sum() > 20 and np.mean(np.abs(b["normal"][floor] - up_cam).max(-1) < 1e-2) > 0.9
        for name in ("albedo", "normal", "depth", "roughness", "metallic"):
            assert np.all(b[name][~cov] == 0), name


# --------------------------------------------------------------------------- env maps (more)


def test_preetham_sky_shape():
    d = equirect_directions(64, 128)
    sun = np.array([0.0, np.sin(np.deg2rad(30)), -np.cos(np.deg2rad(30))])
    sky = preetham_sky(d, sun, 2.5) @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.isfinite(sky)) and sky.min() >= 0
    up = d[..., 1] > 0.05
    toward = up & (d @ sun > 0.97)
    anti = -np.array([sun[0], 0.0, sun[2]]) / np.hypot(sun[0], sun[2])
    away = up & (d @ anti > 0.9) & (d[..., 1] < 0.3)
    assert sky[toward].mean() > 2 * sky[away].mean()  # circumsolar region is brightest
    zen = d[..., 1] > 0.97
    horizon_away = up & (d[..., 1] < 0.1) & (d @ -sun > 0.5)
    assert sky[horizon_away].mean() > sky[zen].mean()  # clear-sky horizon brightening
    rgb = preetham_sky(d[zen], sun, 2.5).mean(0)
    assert rgb[2] > rgb[0]  # clear zenith is blue


def test_env_extremes_present():
    hard, dim = 0, 0
    for s in range(120):
        _, info = make_env(np.random.default_rng(s), 128)
        hard += info["max_to_median"] >= 1e5
        dim += info["dim"] and info["exposure"] < 0.03
    assert hard >= 2 and dim >= 2, (hard, dim)


# --------------------------------------------------------------------------- version, stats, preview


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from diffren.synth.cli import main

    out = tmp_path_factory.mktemp("ds") / "d"
    main(["--out", str(out), "--clips", "3", "--seed", "21", "--res", "16", "--frames", "2", "--spp", "2",
          "--env-res", "16", "--no-progress", "--threads", "1"])
    return out


def test_resume_into_other_version_refuses_cleanly(tiny_dataset, tmp_path):
    import shutil

    from diffren.synth.cli import main

    old = tmp_path / "old"
    shutil.copytree(tiny_dataset, old)
    meta = json.loads((old / "clip_00001" / "clip.json").read_text())
    meta["synth"]["version"] = 1  # as the 400-clip training set of version 1
    (old / "clip_00001" / "clip.json").write_text(json.dumps(meta))
    before = {p.name: p.stat().st_mtime_ns for p in old.rglob("*")}
    with pytest.raises(DiffrenError, match="version 1.*version 2"):
        main(["--out", str(old), "--clips", "4", "--seed", "21", "--res", "16", "--frames", "2", "--spp", "2",
              "--env-res", "16", "--no-progress"])
    assert {p.name: p.stat().st_mtime_ns for p in old.rglob("*")} == before  # nothing written


def test_stats_and_preview_subcommands(tiny_dataset, tmp_path, capsys):
    import cv2

    from diffren.synth.cli import main

    assert main(["stats", str(tiny_dataset), "--out", str(tmp_path / "s.json")]) == 0
    st = json.loads((tmp_path / "s.json").read_text())
    assert st["clips"] == 3 and st["duplicate_seeds"] == 0 and st["counts"]["version"] == {"2": 3}
    for k in ("rgb_log10_luminance", "alpha", "albedo", "normal_x", "normal_y", "normal_z", "depth_log10",
              "roughness", "metallic", "env_log10_luminance"):
        h = st["histograms"][k]
        assert len(h["counts"]) == len(h["edges"]) - 1 and sum(h["counts"]) == h["n"] > 0, k
    for k in ("coverage", "object_coverage", "env_peak", "env_max_to_median"):
        assert st["per_clip"][k]["n"] == 3, k
    assert st["per_clip"]["normal_unit_error"]["max"] < 2e-3  # half-float storage of unit normals
    assert "object_coverage" in capsys.readouterr().out
    with pytest.raises(DiffrenError, match="share 3 scene seeds"):
        main(["stats", str(tiny_dataset), "--out", str(tmp_path / "s2.json"), "--disjoint-from", str(tiny_dataset)])
    assert main(["preview", str(tiny_dataset), "--out", str(tmp_path / "sheet.png"), "--tile", "32"]) == 0
    img = cv2.imread(str(tmp_path / "sheet.png"))
    assert img is not None and img.shape[0] > 3 * 32 and img.shape[1] > 10 * 32 and img.std() > 5
    with pytest.raises(DiffrenError):
        main(["stats", str(tmp_path / "nope")])
