"""Mitsuba 3 rendering of a :class:`synth.scene.SceneDesc` into a :class:`runtime.formats.Clip`.

Per frame, three passes share one sensor (box reconstruction filter everywhere, so every
sample lands in exactly one pixel and all buffers are plain per-pixel sample averages):

1. beauty — ``path`` integrator (max_depth 6, env visible) → ``R, G, B``;
2. albedo — ``aov`` integrator on the same scene → base colour of the principled BSDFs;
3. substitute scene — the same shapes with ``diffuse`` BSDFs of reflectance
   (roughness, metallic, 1) — a bitmap of those three channels, with the material's uv
   transform, wrap mode and bilinear filter, where roughness or metallic are textured —:
   its ``albedo`` AOV gives roughness, metallic and (third channel) coverage ``A``; its
   ``sh_normal`` and ``position`` AOVs give normals and depth.

Procedural meshes become ``mi.Mesh`` objects (vertex normals and uvs from
:mod:`synth.meshes`) carrying a loaded BSDF; the disk plate is Mitsuba's ``disk``.

Passes 2 and 3 use the same seed, spp and sensor, so they trace identical primary rays and
their coverage agrees. Conversions to the clip convention (DESIGN §3.2):

* normal: world → OpenGL camera space (Rᵀ n with R the OpenGL cam_to_world rotation; equal
  to (−n_c.x, n_c.y, −n_c.z) of Mitsuba's look_at frame), then A × unit(mean normal);
* depth: Z = (p̄ − o)·forward from the mean hit position p̄ (Mitsuba's ``depth`` AOV is
  the ray distance t, not view-space Z), premultiplied by A;
* env: Mitsuba's ``envmap`` puts column i at u = (i + 0.5)/W (as §3.3) but row j at
  v = j/(H − 1). We hand it a (2H + 1) × W map sampled from the clip's map with
  :func:`runtime.encodings.sample_env` at exactly those (u, v): its bilinear lookup then
  reproduces the runtime's bilinear lookup of the stored map (rows land on texel centres
  and midpoints), so the half-texel shift is gone, not merely small. ``env_to_world`` is
  the emitter's ``to_world``.
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.encodings import sample_env
from diffren.runtime.io.formats import Clip

from .scene import SceneDesc, Shape, _frame_z_to

#: OpenGL camera frame (x right, y up, z back) ↔ Mitsuba look_at frame (x left, y up, z forward).
_GL_TO_MI = np.diag([-1.0, 1.0, -1.0, 1.0])
BLOCK_SIZE = 32
MAX_DEPTH = 6

_mi = None


def mitsuba(threads: int | None = None):
    """Import Mitsuba with variant ``llvm_ad_rgb`` (``scalar_rgb`` if that fails to set)."""
    global _mi
    import mitsuba as mi

    if _mi is None:
        try:
            mi.set_variant("llvm_ad_rgb")
        except Exception:  # no LLVM on this machine: the scalar CPU variant always exists
            mi.set_variant("scalar_rgb")
        _mi = mi
    if threads:
        import drjit as dr

        dr.set_thread_count(int(threads))
    return _mi


# --------------------------------------------------------------------------- env


def mitsuba_env_grid(env: np.ndarray) -> np.ndarray:
    """The ``[2H + 1, W, 3]`` map to give Mitsuba's envmap so it shows ``env`` as §3.3 says."""
    env = np.asarray(env, dtype=np.float32)
    H, W = env.shape[:2]
    Hm = 2 * H + 1
    v = np.arange(Hm, dtype=np.float64) / (Hm - 1)
    v[0], v[-1] = 1e-9, 1.0 - 1e-9  # keep φ defined at the poles (the value is clamped to row 0 / H−1)
    u = (np.arange(W, dtype=np.float64) + 0.5) / W
    theta, phi = np.pi * v[:, None], 2.0 * np.pi * u[None, :]
    d = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta) * np.ones_like(phi), -np.sin(theta) * np.cos(phi)], -1)
    return np.ascontiguousarray(sample_env(env, d), dtype=np.float32)


def _transform(mi, m: np.ndarray):
    return mi.ScalarTransform4f(np.asarray(m, dtype=np.float64).tolist())


def _rot4(R: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = R
    return m


# --------------------------------------------------------------------------- scene dicts


def _texture(mi, tex: np.ndarray, repeat: float, wrap: str = "repeat") -> dict:
    tex = np.asarray(tex, dtype=np.float32)
    if tex.ndim == 2:
        tex = tex[..., None]  # one channel: a float texture (roughness, metallic)
    return {
        "type": "bitmap",
        "bitmap": mi.Bitmap(np.ascontiguousarray(tex)),
        "raw": True,
        "filter_type": "bilinear",
        "wrap_mode": wrap,
        "to_uv": mi.ScalarTransform4f().scale([repeat, repeat, 1.0]),
    }


def substitute_tile(m) -> np.ndarray | None:
    """The (roughness, metallic, 1) tile of a material with textured roughness or metallic."""
    if not m.textured_params:
        return None
    ref = m.rough_tex if m.rough_tex is not None else m.metal_tex
    rough = m.rough_tex if m.rough_tex is not None else np.full(ref.shape, m.roughness, np.float32)
    metal = m.metal_tex if m.metal_tex is not None else np.full(ref.shape, m.metallic, np.float32)
    if rough.shape != metal.shape:
        raise ValueError(f"roughness tile {rough.shape} and metallic tile {metal.shape} differ in size")
    return np.stack([rough, metal, np.ones_like(rough)], -1).astype(np.float32)


def _bsdf(mi, shape: Shape, substitute: bool) -> dict:
    """The shape's BSDF; ``substitute``: a diffuse BSDF whose albedo AOV is (roughness,
    metallic, 1) — looked up in the same tiles, with the same uv transform and filter, as
    the principled BSDF's parameters, so the G-buffer holds what was shaded."""
    m = shape.material
    if substitute:  # roughness, metallic, coverage read through the albedo AOV
        tile = substitute_tile(m)
        refl = {"type": "rgb", "value": [m.roughness, m.metallic, 1.0]} if tile is None else \
            _texture(mi, tile, m.tex_repeat, m.wrap)
        return {"type": "diffuse", "reflectance": refl}
    base = _texture(mi, m.texture, m.tex_repeat, m.wrap) if m.texture is not None else {
        "type": "rgb", "value": [float(c) for c in m.base_color]}
    if m.model == "diffuse":
        return {"type": "diffuse", "reflectance": base}
    rough = _texture(mi, m.rough_tex, m.tex_repeat, m.wrap) if m.rough_tex is not None else float(m.roughness)
    metal = _texture(mi, m.metal_tex, m.tex_repeat, m.wrap) if m.metal_tex is not None else float(m.metallic)
    return {"type": "principled", "base_color": base, "roughness": rough, "metallic": metal, "specular": 0.5}


def mi_mesh(mi, name: str, mesh, bsdf):
    """A Mitsuba triangle mesh (vertex normals and uvs) of :class:`synth.meshes.MeshData`."""
    props = mi.Properties()
    props["bsdf"] = bsdf
    m = mi.Mesh(name, len(mesh.positions), len(mesh.faces), props, has_vertex_normals=True, has_vertex_texcoords=True)
    p = mi.traverse(m)
    for key, arr, dt in (("vertex_positions", mesh.positions, np.float32), ("faces", mesh.faces, np.uint32),
                         ("vertex_normals", mesh.normals, np.float32), ("vertex_texcoords", mesh.uv, np.float32)):
        p[key] = type(p[key])(np.ascontiguousarray(arr, dt).ravel())  # the variant's own array type
    p.update()
    return m


def _shape_dicts(mi, shape: Shape, bsdf_id: str, bsdf_obj=None) -> dict:
    ref = {"type": "ref", "id": bsdf_id}
    if shape.type == "mesh":
        return {"": mi_mesh(mi, bsdf_id + "_mesh", shape.mesh, bsdf_obj)}
    if shape.type == "disk":
        return {"": {"type": "disk", "to_world": _transform(mi, shape.to_world), "bsdf": ref}}
    if shape.type == "sphere":
        return {"": {"type": "sphere", "center": shape.center.tolist(), "radius": float(shape.radius), "bsdf": ref}}
    if shape.type == "cube":
        return {"": {"type": "cube", "to_world": _transform(mi, shape.to_world), "bsdf": ref}}
    if shape.type == "plane":
        return {"": {"type": "rectangle", "to_world": _transform(mi, shape.to_world), "bsdf": ref}}
    if shape.type == "cylinder":
        out = {"": {"type": "cylinder", "p0": shape.p0.tolist(), "p1": shape.p1.tolist(),
                    "radius": float(shape.radius), "bsdf": ref}}
        axis = shape.p1 - shape.p0
        for k, (end, outward, cap) in enumerate(((shape.p0, -axis, shape.caps[0]), (shape.p1, axis, shape.caps[1]))):
            if cap:  # Mitsuba's disk: unit radius in xy, normal +z
                m = _rot4(_frame_z_to(outward)) @ np.diag([shape.radius, shape.radius, 1.0, 1.0])
                m[:3, 3] = end
                out[f"_cap{k}"] = {"type": "disk", "to_world": _transform(mi, m), "bsdf": ref}
        return out
    raise ValueError(f"unknown shape type '{shape.type}'")


def scene_dict(mi, desc: SceneDesc, substitute: bool = False, env_to_world: np.ndarray | None = None,
               env_grid: np.ndarray | None = None) -> dict:
    """Mitsuba scene dict of ``desc`` (no sensor, no integrator: both are passed to render)."""
    d: dict = {"type": "scene"}
    for i, s in enumerate(desc.shapes):
        bsdf = _bsdf(mi, s, substitute)
        if s.type == "mesh":  # an mi.Mesh object takes a loaded BSDF, not a reference
            sd = _shape_dicts(mi, s, f"mat{i}", mi.load_dict(bsdf))
        else:
            d[f"mat{i}"] = {**bsdf, "id": f"mat{i}"}
            sd = _shape_dicts(mi, s, f"mat{i}")
        for suffix, v in sd.items():
            d[f"shape{i}{suffix}"] = v
    if not substitute:
        grid = mitsuba_env_grid(desc.env) if env_grid is None else env_grid
        R = np.eye(3) if env_to_world is None else np.asarray(env_to_world, float)
        d["env"] = {"type": "envmap", "bitmap": mi.Bitmap(grid), "to_world": _transform(mi, _rot4(R))}
    return d


def sensor_dict(mi, cam_to_world: np.ndarray, fov_y_deg: float, res: int | tuple[int, int], spp: int) -> dict:
    """A perspective sensor equivalent to the OpenGL camera (``fov`` along y, box filter)."""
    W, H = (res, res) if isinstance(res, int) else res
    return {
        "type": "perspective",
        "fov": float(fov_y_deg),
        "fov_axis": "y",
        "near_clip": 1e-3,
        "far_clip": 1e4,
        "to_world": _transform(mi, np.asarray(cam_to_world, float) @ _GL_TO_MI),
        "film": {"type": "hdrfilm", "width": int(W), "height": int(H), "rfilter": {"type": "box"},
                 "pixel_format": "rgb", "component_format": "float32"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


# --------------------------------------------------------------------------- rendering


def _frame_seed(seed: int, f: int, salt: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(f), int(salt)]).generate_state(1)[0])


def gbuffers_from_aovs(rma: np.ndarray, albedo: np.ndarray, n_world: np.ndarray, pos: np.ndarray,
                       cam_to_world: np.ndarray) -> dict[str, np.ndarray]:
    """Box-filtered AOVs ``[H, W, C]`` (background 0) → clip buffers (DESIGN §3.2)."""
    A = np.clip(rma[..., 2:3], 0.0, 1.0)
    cov = A > 0
    C = np.asarray(cam_to_world, dtype=np.float64)
    R, o = C[:3, :3], C[:3, 3]
    n_cam = n_world.astype(np.float64) @ R  # row-vector form of Rᵀ n
    length = np.linalg.norm(n_cam, axis=-1, keepdims=True)
    normal = np.where(cov & (length > 1e-8), A * n_cam / np.maximum(length, 1e-12), 0.0)
    forward = -R[:, 2]
    Z = np.where(cov, ((pos.astype(np.float64) - A * o) @ forward)[..., None], 0.0)
    Z = np.maximum(Z, 0.0)
    return {
        "alpha": A,
        "albedo": np.where(cov, np.clip(albedo, 0.0, A), 0.0),
        "normal": normal,
        "depth": Z,
        "roughness": np.where(cov, np.clip(rma[..., 0:1], 0.0, A), 0.0),
        "metallic": np.where(cov, np.clip(rma[..., 1:2], 0.0, A), 0.0),
    }


def render_frame(mi, scene_main, scene_sub, integrators: dict, cam_to_world: np.ndarray, fov_y_deg: float,
                 res, spp: int, aov_spp: int, seed: int, beauty: bool = True) -> dict[str, np.ndarray]:
    """All buffers of one frame, float32 ``[H, W, C]``."""
    sensor = mi.load_dict(sensor_dict(mi, cam_to_world, fov_y_deg, res, aov_spp))
    out = {}
    if beauty:
        img = mi.render(scene_main, sensor=sensor, integrator=integrators["path"], spp=spp, seed=seed)
        out["rgb"] = np.nan_to_num(np.array(img, dtype=np.float32)[..., :3], nan=0.0, posinf=0.0, neginf=0.0)
    aseed = (seed ^ 0x5BD1E995) & 0xFFFFFFFF
    alb = np.array(mi.render(scene_main, sensor=sensor, integrator=integrators["albedo"], spp=aov_spp, seed=aseed))
    sub = np.array(mi.render(scene_sub, sensor=sensor, integrator=integrators["sub"], spp=aov_spp, seed=aseed))
    names = list(integrators["sub"].aov_names())
    idx = {n: i for i, n in enumerate(names)}
    pick = lambda a, ch: a[..., [idx[c] for c in ch]]  # noqa: E731
    bufs = gbuffers_from_aovs(pick(sub, ("rma.R", "rma.G", "rma.B")), alb[..., :3],
                              pick(sub, ("nn.X", "nn.Y", "nn.Z")), pick(sub, ("pos.X", "pos.Y", "pos.Z")), cam_to_world)
    out.update(bufs)
    return {k: np.nan_to_num(np.asarray(v, dtype=np.float32)) for k, v in out.items()}


def make_integrators(mi, max_depth: int = MAX_DEPTH) -> dict:
    return {
        "path": mi.load_dict({"type": "path", "max_depth": int(max_depth), "hide_emitters": False,
                              "block_size": BLOCK_SIZE}),
        "albedo": mi.load_dict({"type": "aov", "aovs": "alb:albedo", "block_size": BLOCK_SIZE}),
        "sub": mi.load_dict({"type": "aov", "aovs": "rma:albedo,nn:sh_normal,pos:position",
                             "block_size": BLOCK_SIZE}),
    }


def render_clip(desc: SceneDesc, res: int = 128, spp: int = 32, aov_spp: int | None = None,
                fps: float = 8.0, threads: int | None = None) -> Clip:
    """Render every frame of ``desc``: a clip with rgb, alpha and the five G-buffers."""
    mi = mitsuba(threads)
    aov_spp = int(aov_spp or min(spp, 16))
    integrators = make_integrators(mi)
    grid = mitsuba_env_grid(desc.env)
    scene_sub = mi.load_dict(scene_dict(mi, desc, substitute=True))
    scene_main = None
    frames: list[dict] = []
    prev_R = None
    for f, cam in enumerate(desc.cameras):
        R = desc.env_to_world[f]
        if scene_main is None or not np.array_equal(R, prev_R):
            scene_main = mi.load_dict(scene_dict(mi, desc, env_to_world=R, env_grid=grid))
            prev_R = R
        frames.append(render_frame(mi, scene_main, scene_sub, integrators, cam.cam_to_world, cam.fov_y_deg,
                                   res, spp, aov_spp, _frame_seed(desc.seed, f, 1)))
    buffers = {k: np.stack([fr[k] for fr in frames]) for k in frames[0]}
    meta = {"synth": {**desc.describe(), "spp": int(spp), "aov_spp": aov_spp, "max_depth": MAX_DEPTH,
                      "mitsuba_variant": mi.variant(), "mitsuba_version": mi.__version__}}
    return Clip(buffers, list(desc.cameras), fps, env=desc.env, env_to_world=desc.env_to_world, meta=meta)
