"""Generator version 3: scenes like the ones people film (a pure function of an integer seed).

Version 2 (:mod:`synth.scene`) puts every object on an endless floor under a camera that looks
down at it. Version 3 keeps its objects and materials and adds what footage shows:

* **layouts** — ``floor`` (objects on a floor, as v2), ``backdrop`` (a floor and a wall close
  behind the objects), ``interior`` (a floor and two walls meeting in a corner), ``tabletop``
  (a table slab seen from the side, a wall behind it, nothing below but the room's floor far
  down), ``sky`` (no floor at all: objects in the open, seen from any side) and ``closeup`` (one
  or two objects filling and cropped by the frame, a backdrop wall or open sky behind);
* **cameras** — level, looking up as well as down (elevation −35…65°), rolled by up to ±25°,
  a field of view of 25–70° (footage is decoded with an assumed 40°);
* **materials** — metals in at least a quarter of the objects (mirror-like ones included),
  and in scenes sometimes a glossy and a rough copy of one shape side by side;
* **surface classes** — every environment surface (floor, wall, table) is a plane recorded in
  ``info["planes"]``; :func:`object_mask` tells object pixels from environment pixels through
  the clip's depth and cameras, so figures can leave the floor and walls out.

Nothing here imports Mitsuba; :mod:`synth.render` renders a :class:`synth.scene.SceneDesc` of
either version.
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.encodings import rotation_y
from diffren.runtime.io.formats import Camera

from . import meshes
from .envmaps import make_env
from .scene import (Material, SceneDesc, Shape, _affine, _direction, _random_object, _rot, _translate, fit_distance,
                    footprint, look_at, packed_spot, random_material, random_texture)
from .textures import PHOTOS, PROCEDURAL, pattern

SYNTH_VERSION_V3 = 3
#: Layouts of version 3 and their share of a ``--kind v3`` dataset.
LAYOUTS: dict[str, float] = {"floor": 0.22, "backdrop": 0.16, "interior": 0.18, "tabletop": 0.12, "sky": 0.14,
                             "closeup": 0.18}
#: The kinds ``diffren synth --kind`` accepts for version 3 (``v3`` draws a layout per seed).
V3_KINDS: tuple[str, ...] = ("v3",) + tuple(LAYOUTS)
#: Environment surfaces are planes; a pixel whose surface point lies within this fraction of its
#: depth from one of them is an environment pixel (box-filtered edge pixels mix both classes).
PLANE_TOLERANCE = 0.01
METAL_P = 0.3
MIRROR_P = 0.35


def layout_for_seed(seed: int, kind: str) -> str:
    """Resolve ``v3`` to a layout, as a pure function of the seed."""
    if kind in LAYOUTS:
        return kind
    if kind != "v3":
        raise ValueError(f"unknown version-3 kind '{kind}' ({', '.join(V3_KINDS)})")
    rng = np.random.Generator(np.random.PCG64([int(seed), 0x3A7]))
    names = list(LAYOUTS)
    p = np.array([LAYOUTS[n] for n in names])
    return str(rng.choice(names, p=p / p.sum()))


# --------------------------------------------------------------------------- materials


def v3_material(rng: np.random.Generator) -> Material:
    """v2's material draw with metals in ≥ METAL_P of the objects, MIRROR_P of them mirror-like."""
    if rng.random() < METAL_P:
        m = random_material(rng, cls="metal")
        if rng.random() < MIRROR_P and m.rough_tex is None:
            m.roughness = float(rng.uniform(0.0, 0.08))
            m.info["mirror"] = True
        return m
    return random_material(rng, cls=str(rng.choice(["diffuse", "glossy", "mixed"], p=[0.45, 0.4, 0.15])))


def surface_material(rng: np.random.Generator, cls: str, tile_world: float, extent: float) -> Material:
    """A textured dielectric for a floor, wall or table (photo textures: brick, grass, gravel
    beside the procedural ones)."""
    tex, kind = random_texture(rng, photo_p=0.45)
    if rng.random() < 0.5:
        tex = (tex * rng.uniform(0.35, 1.0)).astype(np.float32)
    rough_tex = None
    roughness = float(rng.uniform(0.25, 1.0))
    if rng.random() < 0.2:
        lo, hi = sorted(rng.uniform(0.1, 1.0, 2))
        rough_tex = (lo + (hi - lo) * pattern(rng, str(rng.choice(PROCEDURAL)))).astype(np.float32)
        roughness = float(rough_tex.mean())
    return Material(tex.mean(axis=(0, 1)), roughness, 0.0, tex, max(1.0, extent / tile_world), rough_tex, None,
                    "mirror" if kind in PHOTOS else "repeat", info={"class": cls, "pattern": kind})


def _plane(mat: Material, centre, normal, half_u: float, half_v: float, up=(0.0, 1.0, 0.0)) -> Shape:
    """Mitsuba's rectangle ([−1, 1]² in xy, normal +z) turned so its normal is ``normal``."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(np.asarray(up, float), n)
    if np.linalg.norm(u) < 1e-6:
        u = np.cross([0.0, 0.0, 1.0], n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    R = np.stack([u, v, n], axis=1)
    return Shape("plane", mat, to_world=_affine(R, np.asarray(centre, float), [half_u, half_v, 1.0]))


def _plane_record(shape: Shape, cls: str) -> dict:
    n = shape.to_world[:3, 2] / np.linalg.norm(shape.to_world[:3, 2])
    return {"class": cls, "normal": n.tolist(), "offset": float(n @ shape.to_world[:3, 3])}


# --------------------------------------------------------------------------- objects


def _pick_type(rng: np.random.Generator, floorless: bool) -> str:
    kinds = ("sphere", "cube", "cylinder", "disk") + meshes.MESH_KINDS
    p = np.array([0.11, 0.12, 0.12, 0.0 if floorless else 0.03] + [0.124] * len(meshes.MESH_KINDS))
    return str(rng.choice(kinds, p=p / p.sum()))


def _with_material(shape: Shape, mat: Material) -> Shape:
    shape.material = mat
    return shape


def _pack(rng: np.random.Generator, n_obj: int, size_range, floorless: bool) -> list[Shape]:
    """``n_obj`` objects resting on y = 0 (v2's packing); in scenes sometimes a glossy and a rough
    copy of one shape side by side; ``floorless``: each turned at random and lifted off y = 0."""
    shapes: list[Shape] = []
    placed: list[tuple[np.ndarray, float]] = []
    pair = n_obj >= 2 and rng.random() < 0.3
    for i in range(n_obj):
        size = rng.uniform(*size_range)
        if pair and i == 1:  # the same shape again, roughness far from the first one's
            import copy

            shape = copy.deepcopy(shapes[0])
            m = shape.material
            m.rough_tex = None
            m.roughness = float(np.clip(1.0 - m.roughness + rng.uniform(-0.1, 0.1), 0.02, 1.0))
            m.info = dict(m.info, pair_of=0)
            shape = _translate(shape, -np.array([placed[0][0][0], 0.0, placed[0][0][1]]))
        else:
            shape = _random_object(rng, _pick_type(rng, floorless), size)
            shape = _with_material(shape, v3_material(rng))
        c, r = footprint(shape)
        pos = -c
        if placed:
            spot = packed_spot(rng, placed, r)
            if spot is None:
                continue
            pos = spot - c
        lift = rng.uniform(0.0, 0.6) if floorless else 0.0
        shape = _translate(shape, np.array([pos[0], lift, pos[1]]))
        placed.append((c + pos, r))
        shapes.append(shape)
    return shapes


# --------------------------------------------------------------------------- cameras


def _roll(cam_to_world: np.ndarray, deg: float) -> np.ndarray:
    m = cam_to_world.copy()
    m[:3, :3] = m[:3, :3] @ _rot([0.0, 0.0, 1.0], np.deg2rad(deg))
    return m


def v3_cameras(rng: np.random.Generator, points: np.ndarray, frames: int, el_range, fill_range, min_height,
               az_centre: float | None = None, az_spread: float = np.pi, dynamic: bool = True):
    """Cameras framed on ``points``: static, orbit, dolly or pan; elevation in ``el_range`` (degrees,
    negative: looking up), rolled; kept above ``min_height`` (None: anywhere)."""
    lo, hi = points.min(0), points.max(0)
    target = (lo + hi) / 2
    fov = float(rng.uniform(25.0, 70.0))
    fill = float(rng.uniform(*fill_range))
    az0 = rng.uniform(0, 2 * np.pi) if az_centre is None else az_centre + rng.uniform(-az_spread, az_spread)
    el0 = np.deg2rad(rng.uniform(*el_range))
    roll0 = float(rng.uniform(-25.0, 25.0) if rng.random() < 0.5 else rng.uniform(-4.0, 4.0))
    droll = float(rng.uniform(-6.0, 6.0)) if rng.random() < 0.3 else 0.0
    mode = str(rng.choice(["static", "orbit", "dolly", "pan"], p=[0.3, 0.35, 0.2, 0.15] if dynamic else
                          [1.0, 0.0, 0.0, 0.0]))
    t = np.linspace(0.0, 1.0, frames)
    info = {"camera_path": mode, "fill": fill, "fov_y_deg": fov, "elevation_deg": float(np.rad2deg(el0)),
            "roll_deg": roll0}

    def place(d, f_fill):
        dist = fit_distance(points, target, d, fov, f_fill)
        o = target + dist * d
        if min_height is not None and o[1] < min_height:
            o[1] = min_height
        return o

    cams = []
    if mode in ("static", "orbit"):
        sweep = 0.0 if mode == "static" else rng.uniform(np.deg2rad(15), np.deg2rad(60)) * rng.choice([-1.0, 1.0])
        for f in range(frames):
            d = _direction(az0 + sweep * t[f], el0)
            cams.append(look_at(place(d, fill), target))
        info["sweep_deg"] = float(np.rad2deg(sweep))
    elif mode == "dolly":
        d = _direction(az0, el0)
        o_near = place(d, min(fill + 0.1, 1.6))
        s = rng.uniform(0.2, 0.6)
        inward = rng.random() < 0.5
        for f in range(frames):
            k = (1.0 - t[f]) if inward else t[f]
            cams.append(look_at(target + (o_near - target) * (1.0 + s * k), target))
        info["dolly"] = float(s if inward else -s)
    else:
        d = _direction(az0, el0)
        o = place(d, fill * 0.85)
        dist = float(np.linalg.norm(o - target))
        right = np.cross([0.0, 1.0, 0.0], d)
        right /= max(np.linalg.norm(right), 1e-9)
        amp = rng.uniform(0.1, 0.3) * dist * np.tan(np.deg2rad(fov) / 2)
        sign = rng.choice([-1.0, 1.0])
        for f in range(frames):
            cams.append(look_at(o, target + sign * amp * (2 * t[f] - 1) * right))
    out = [Camera(fov, _roll(m, roll0 + droll * t[f])) for f, m in enumerate(cams)]
    return out, info


# --------------------------------------------------------------------------- layouts


def _floor(rng, half: float = 30.0) -> Shape:
    return _plane(surface_material(rng, "floor", rng.uniform(0.4, 2.5), 2 * half), [0.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                  half, half, up=(0.0, 0.0, -1.0))


def _wall(rng, centre, normal, half: float, cls: str = "wall") -> Shape:
    return _plane(surface_material(rng, cls, rng.uniform(0.5, 3.0), 2 * half), centre, normal, half, half)


def make_scene_v3(seed: int, kind: str = "v3", frames: int = 8, env_height: int = 128) -> SceneDesc:
    """The version-3 scene of ``seed`` (pure function of its arguments)."""
    if frames < 1:
        raise ValueError("frames must be >= 1")
    layout = layout_for_seed(seed, kind)
    rng = np.random.Generator(np.random.PCG64([int(seed), SYNTH_VERSION_V3]))
    floorless = layout in ("sky",) or (layout == "closeup" and rng.random() < 0.5)
    if layout == "closeup":
        n_obj = int(rng.choice([1, 2], p=[0.7, 0.3]))
        size_range = (0.5, 0.9)
    else:
        n_obj = int(rng.choice([1, 2, 3, 4, 5], p=[0.3, 0.25, 0.2, 0.15, 0.1]))
        size_range = (0.5, 0.9) if n_obj == 1 else (0.3, 0.7)
    objects = _pack(rng, n_obj, size_range, floorless)
    if floorless:  # turn the group at random: no side is "up"
        R = _rot(rng.normal(size=3), rng.uniform(0, np.pi))
        for s in objects:
            _rotate(s, R)
    points = np.concatenate([s.points() for s in objects])
    lo, hi = points.min(0), points.max(0)
    centre, radius = (lo + hi) / 2, 0.5 * float(np.linalg.norm(hi - lo))
    env_shapes: list[tuple[Shape, str]] = []
    az_centre, min_height = None, None
    el_range, fill_range = (-10.0, 60.0), (0.7, 1.05)
    if layout == "floor":
        env_shapes.append((_floor(rng), "floor"))
        min_height = 0.05
    elif layout in ("backdrop", "interior", "tabletop"):
        az_centre = rng.uniform(0, 2 * np.pi)  # the camera looks along −d(az_centre): the wall faces it
        back = -np.array([np.sin(az_centre), 0.0, np.cos(az_centre)])
        gap = radius * rng.uniform(0.3, 1.5) + 0.05
        base_y = 0.0
        if layout == "tabletop":
            base_y = -rng.uniform(0.7, 1.0)  # objects on a table top at y = 0, the room's floor below
            top = _plane(surface_material(rng, "table", rng.uniform(0.3, 1.5), 4.0), [centre[0], -1e-3, centre[2]],
                         [0.0, 1.0, 0.0], radius + rng.uniform(0.3, 1.0), radius + rng.uniform(0.3, 1.0),
                         up=(0.0, 0.0, -1.0))
            env_shapes.append((top, "table"))
            env_shapes.append((_plane(surface_material(rng, "floor", 1.0, 30.0), [0.0, base_y, 0.0], [0.0, 1.0, 0.0],
                                      30.0, 30.0, up=(0.0, 0.0, -1.0)), "floor"))
            el_range, min_height = (-5.0, 25.0), base_y + 0.1
        else:
            env_shapes.append((_floor(rng), "floor"))
            el_range, min_height = ((-5.0, 35.0) if layout == "backdrop" else (0.0, 45.0)), 0.05
        wall_c = centre + back * (radius + gap)
        env_shapes.append((_wall(rng, [wall_c[0], base_y + 15.0, wall_c[2]], -back, 15.0), "wall"))
        if layout == "interior":  # a second wall meeting the first one in a corner
            side = np.cross([0.0, 1.0, 0.0], back) * rng.choice([-1.0, 1.0])
            side_c = centre + side * (radius + radius * rng.uniform(0.3, 2.0) + 0.05)
            env_shapes.append((_wall(rng, [side_c[0], 15.0, side_c[2]], -side, 15.0), "wall"))
        fill_range = (0.7, 1.1)
    elif layout == "sky":
        el_range, fill_range = (-35.0, 65.0), (0.65, 1.0)
    else:  # closeup
        el_range, fill_range = (-25.0, 45.0), (1.1, 1.6)
        if not floorless:
            env_shapes.append((_floor(rng), "floor"))
            min_height = 0.05
        if rng.random() < 0.6:
            az_centre = rng.uniform(0, 2 * np.pi)
            back = -np.array([np.sin(az_centre), 0.0, np.cos(az_centre)])
            wall_c = centre + back * (radius * rng.uniform(1.3, 3.0) + 0.05)
            env_shapes.append((_wall(rng, [wall_c[0], wall_c[1], wall_c[2]], -back, 15.0, "backdrop"), "backdrop"))
    cameras, cam_info = v3_cameras(rng, points, frames, el_range, fill_range, min_height,
                                   az_centre=az_centre, az_spread=np.deg2rad(50.0))
    t = np.linspace(0.0, 1.0, frames)
    a0 = rng.uniform(0, 2 * np.pi)
    if rng.random() < 0.4:
        env_angles = a0 + rng.uniform(np.pi / 6, np.pi) * rng.choice([-1.0, 1.0]) * t
    else:
        env_angles = np.full(frames, a0)
    env, env_info = make_env(rng, env_height)
    shapes = [s for s, _ in env_shapes] + objects
    info = {"layout": layout, "env": env_info, "env_rotating": bool(np.ptp(env_angles) > 0),
            "planes": [_plane_record(s, c) for s, c in env_shapes], "environment_shapes": len(env_shapes), **cam_info}
    return SceneDesc(int(seed), layout, shapes, cameras, env, np.stack([rotation_y(a) for a in env_angles]), info,
                     version=SYNTH_VERSION_V3)


def _rotate(shape: Shape, R: np.ndarray) -> None:
    """Rotate a shape about the origin in place."""
    if shape.center is not None:
        shape.center = R @ shape.center
    if shape.p0 is not None:
        shape.p0, shape.p1 = R @ shape.p0, R @ shape.p1
    if shape.to_world is not None:
        m = shape.to_world.copy()
        m[:3, :3] = R @ m[:3, :3]
        m[:3, 3] = R @ m[:3, 3]
        shape.to_world = m
    if shape.mesh is not None:
        shape.mesh = shape.mesh.transformed(R, np.zeros(3))


# --------------------------------------------------------------------------- surface classes


def object_mask(depth: np.ndarray, alpha: np.ndarray, cameras, planes: list[dict]) -> np.ndarray:
    """Object pixels ``[F, H, W]`` (bool) of a version-3 clip: covered pixels whose surface point,
    from the depth and the camera, lies off every environment plane by more than PLANE_TOLERANCE of
    its depth. Version-2 clips pass their one floor plane (y = 0)."""
    from diffren.runtime.geometry import camera_rays_world

    F, H, W = depth.shape[:3]
    out = np.zeros((F, H, W), bool)
    a = alpha[..., 0] if alpha.ndim == 4 else alpha
    for f in range(F):
        cov = a[f] > 0.5
        Z = np.where(cov, depth[f, ..., 0] / np.maximum(a[f], 1e-6), 0.0)
        o, d = camera_rays_world(cameras[f], H, W)  # d scaled so that its forward component is 1
        p = o + d * Z[..., None]
        env = np.zeros((H, W), bool)
        for pl in planes:
            n = np.asarray(pl["normal"], float)
            env |= np.abs(p @ n - pl["offset"]) < PLANE_TOLERANCE * np.maximum(Z, 1e-6)
        out[f] = cov & ~env
    return out


def clip_planes(meta: dict) -> list[dict] | None:
    """Environment planes of a clip's ``clip.json`` (``synth``): version 3 records them, version 2 has
    its one floor at y = 0; None where the clip is not synthetic."""
    s = meta.get("synth") if isinstance(meta, dict) else None
    if not s:
        return None
    if "planes" in s:
        return s["planes"]
    return [{"class": "floor", "normal": [0.0, 1.0, 0.0], "offset": 0.0}]
