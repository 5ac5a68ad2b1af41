"""Procedural scene descriptions: a pure function of an integer seed.

A scene is a textured ground plane (y = 0, +Y up), 1–5 objects resting on it that do not
interpenetrate, a principled material per shape, a camera path over F frames (OpenGL
``cam_to_world``, as in ``runtime.formats.Camera``) and an HDR env map with its per-frame
``env_to_world``.

Objects: Mitsuba primitives (sphere, cube, cylinder, disk — a plate lying on the floor)
and procedural meshes (:mod:`synth.meshes`: torus, superquadric, displaced blob, solid of
revolution, extruded polygon), at random size, yaw, tilt and placement. Placement packs
objects next to each other (bounding circles in the xz plane never overlap, objects rest
on y = 0). Materials (:func:`random_material`): diffuse, glossy dielectric, metal or mixed;
base colour constant or textured (:mod:`synth.textures`: procedural patterns and the
photographs scikit-image ships); roughness and metallic constant or textured.

Cameras are framed on the objects: the camera distance is solved per frame so that the
objects' points span a drawn fraction ``fill`` of the half-frame (their farthest point
projects at |ndc| = fill). Two kinds (DESIGN §6):

* ``objects`` — one object, static camera, rotating environment;
* ``scenes``  — 2–5 objects, camera on an orbit, a dolly or a pan, mostly static environment.

Nothing here imports Mitsuba; :mod:`synth.render` turns a :class:`SceneDesc` into frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from diffren.runtime.encodings import rotation_y
from diffren.runtime.io.formats import Camera

from . import meshes
from .envmaps import make_env
from .textures import MAX_BASE_COLOR, PHOTOS, PROCEDURAL, TEX_SIZE, color_tile, pattern

SCENE_KINDS: tuple[str, ...] = ("objects", "scenes")
PRIMITIVES: tuple[str, ...] = ("sphere", "cube", "cylinder", "disk")
SHAPE_TYPES: tuple[str, ...] = PRIMITIVES + meshes.MESH_KINDS
CAMERA_PATHS: tuple[str, ...] = ("static", "orbit", "dolly", "pan")
MATERIAL_CLASSES: tuple[str, ...] = ("diffuse", "glossy", "metal", "mixed")
#: Version of the generator: recorded in every clip, bumped whenever a seed's scene changes.
#: 1: primitives only, loose framing. 2: meshes, disk, textured roughness/metallic, photo
#: textures, Preetham sky + indoor + near-black maps, framed cameras with orbit/dolly/pan.
SYNTH_VERSION = 2
#: The plate (disk) floats this far above the floor (no z-fighting with the ground).
DISK_LIFT = 2e-3


@dataclass
class Material:
    """Principled material (or ``model`` 'diffuse': Mitsuba's Lambertian, for furnace tests).

    ``texture``: optional linear base-colour tile ``[h, w, 3]`` (replaces ``base_color``);
    ``rough_tex`` / ``metal_tex``: optional scalar tiles ``[h, w]`` (replace ``roughness`` /
    ``metallic``; the constants then hold their means). All tiles share the uv transform:
    repeated ``tex_repeat`` times across the uv range, wrapped by ``wrap`` (repeat|mirror).
    """

    base_color: np.ndarray
    roughness: float
    metallic: float
    texture: np.ndarray | None = None
    tex_repeat: float = 1.0
    rough_tex: np.ndarray | None = None
    metal_tex: np.ndarray | None = None
    wrap: str = "repeat"
    model: str = "principled"
    info: dict = field(default_factory=dict)

    @property
    def textured_params(self) -> bool:
        return self.rough_tex is not None or self.metal_tex is not None

    def describe(self) -> dict:
        return {
            "base_color": [float(c) for c in self.base_color],
            "roughness": float(self.roughness),
            "metallic": float(self.metallic),
            "textured": self.texture is not None,
            "rough_textured": self.rough_tex is not None,
            "metal_textured": self.metal_tex is not None,
            **({"model": self.model} if self.model != "principled" else {}),
            **self.info,
        }


@dataclass
class Shape:
    """One shape. ``type``: plane | sphere | cube | cylinder | disk | mesh.

    plane / cube / disk: ``to_world`` of Mitsuba's rectangle / [−1, 1]³ cube / unit disk;
    sphere: ``center``, ``radius``; cylinder: ``p0``, ``p1``, ``radius`` (caps are added by
    the renderer where ``caps`` says); mesh: ``mesh`` in world space, ``mesh_kind``.
    """

    type: str
    material: Material
    to_world: np.ndarray | None = None
    center: np.ndarray | None = None
    radius: float = 1.0
    p0: np.ndarray | None = None
    p1: np.ndarray | None = None
    caps: tuple[bool, bool] = (True, True)
    mesh: meshes.MeshData | None = None
    mesh_kind: str = ""
    params: dict = field(default_factory=dict)

    def describe(self) -> dict:
        d = {"type": self.type, "material": self.material.describe()}
        if self.type == "sphere":
            d.update(center=self.center.tolist(), radius=float(self.radius))
        elif self.type == "cylinder":
            d.update(p0=self.p0.tolist(), p1=self.p1.tolist(), radius=float(self.radius))
        elif self.type == "mesh":
            d.update(mesh_kind=self.mesh_kind, vertices=int(len(self.mesh.positions)), faces=int(len(self.mesh.faces)),
                     bbox=[self.mesh.positions.min(0).tolist(), self.mesh.positions.max(0).tolist()])
        else:
            d.update(to_world=self.to_world.tolist())
        if self.params:
            d["params"] = self.params
        return d

    def points(self) -> np.ndarray:
        """Points ``[N, 3]`` whose convex hull contains the shape (exact extremes in every direction
        up to the sampling of curved primitives, whose samples lie on the surface)."""
        if self.type == "sphere":
            return self.center + self.radius * _fibonacci(400)
        if self.type == "cube":
            c = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
            return c @ self.to_world[:3, :3].T + self.to_world[:3, 3]
        if self.type == "cylinder":
            axis = self.p1 - self.p0
            R = _frame_z_to(axis)
            a = np.linspace(0, 2 * np.pi, 128, endpoint=False)
            ring = self.radius * (np.cos(a)[:, None] * R[:, 0] + np.sin(a)[:, None] * R[:, 1])
            return np.concatenate([self.p0 + ring, self.p1 + ring])
        if self.type in ("disk", "plane"):
            a = np.linspace(0, 2 * np.pi, 128, endpoint=False)
            local = np.stack([np.cos(a), np.sin(a), 0 * a], 1) if self.type == "disk" else \
                np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
            return local @ self.to_world[:3, :3].T + self.to_world[:3, 3]
        if self.type == "mesh":
            return self.mesh.positions
        raise ValueError(f"unknown shape type '{self.type}'")


@dataclass
class SceneDesc:
    seed: int
    kind: str
    shapes: list[Shape]
    cameras: list[Camera]
    env: np.ndarray  # [He, 2He, 3] float32
    env_to_world: np.ndarray  # [F, 3, 3]
    info: dict = field(default_factory=dict)
    version: int = SYNTH_VERSION  # the generator version that made it (synth.layouts: 3)

    @property
    def frames(self) -> int:
        return len(self.cameras)

    def describe(self) -> dict:
        return {
            "version": int(self.version),
            "seed": int(self.seed),
            "kind": self.kind,
            "shapes": [s.describe() for s in self.shapes],
            **self.info,
        }


# --------------------------------------------------------------------------- helpers


def look_at(origin, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """OpenGL cam_to_world [4, 4]: camera at ``origin`` looking at ``target`` (−Z forward)."""
    o, t = np.asarray(origin, float), np.asarray(target, float)
    back = o - t
    back /= np.linalg.norm(back)
    right = np.cross(np.asarray(up, float), back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, back, o
    return m


def _fibonacci(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    y = 1 - 2 * i / n
    r = np.sqrt(1 - y * y)
    a = np.pi * (3 - np.sqrt(5)) * i
    return np.stack([r * np.cos(a), y, r * np.sin(a)], 1)


def _frame_z_to(axis: np.ndarray) -> np.ndarray:
    """A rotation [3, 3] taking +z to the unit vector along ``axis`` (columns x, y, z)."""
    z = np.asarray(axis, float) / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _rot(axis, angle: float) -> np.ndarray:
    """Rodrigues rotation about a unit ``axis``."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def _affine(R: np.ndarray, t, s=(1.0, 1.0, 1.0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = R @ np.diag(np.asarray(s, float))
    m[:3, 3] = t
    return m


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def random_color(rng: np.random.Generator, lo: float = 0.05, hi: float = 0.95, sat=(0.0, 0.9)) -> np.ndarray:
    """Linear RGB colour drawn in HSV (sRGB-encoded value in [lo, hi]), ≤ MAX_BASE_COLOR."""
    h, s, v = rng.random(), rng.uniform(*sat), rng.uniform(lo, hi)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    srgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.minimum(_srgb_to_linear(srgb), MAX_BASE_COLOR)


def random_texture(rng: np.random.Generator, size: int = TEX_SIZE, photo_p: float = 0.3) -> tuple[np.ndarray, str]:
    """A linear base-colour tile ``[size, size, 3]`` and its pattern name."""
    kind = str(rng.choice(PHOTOS)) if rng.random() < photo_p else str(rng.choice(PROCEDURAL))
    c1, c2 = random_color(rng), random_color(rng)
    if kind in PHOTOS and rng.random() < 0.6:  # photographic look: one hue, the photo's contrast
        c2 = c1 * rng.uniform(0.05, 0.4)
    return color_tile(rng, kind, c1, c2, size), kind


def random_material(rng: np.random.Generator, allow_texture: bool = True, cls: str | None = None) -> Material:
    """Diffuse, glossy dielectric, metal or mixed; textures where ``allow_texture``."""
    cls = cls or str(rng.choice(MATERIAL_CLASSES, p=[0.3, 0.3, 0.28, 0.12]))
    if cls == "diffuse":
        metallic, roughness = 0.0, float(rng.uniform(0.6, 1.0))
    elif cls == "glossy":
        metallic, roughness = 0.0, float(rng.uniform(0.05, 0.45))
    elif cls == "metal":
        metallic, roughness = 1.0, float(rng.uniform(0.05, 0.7))
    else:
        metallic, roughness = float(rng.uniform(0.0, 1.0)), float(rng.uniform(0.05, 1.0))
    base = random_color(rng, lo=0.45, hi=1.0) if metallic >= 0.5 else random_color(rng)
    tex = rough_tex = metal_tex = None
    info = {"class": cls}
    wrap = "repeat"
    if allow_texture and rng.random() < 0.45:
        tex, info["pattern"] = random_texture(rng)
        wrap = "mirror" if info["pattern"] in PHOTOS else "repeat"
    if allow_texture and rng.random() < 0.25:  # textured roughness: a pattern between two values
        kind = str(rng.choice(PHOTOS + PROCEDURAL))
        lo, hi = sorted(rng.uniform(0.05, 1.0, 2))
        rough_tex = (lo + (hi - lo) * pattern(rng, kind)).astype(np.float32)
        roughness = float(rough_tex.mean())
        info["rough_pattern"] = kind
        wrap = "mirror" if kind in PHOTOS else wrap
    if allow_texture and cls in ("mixed", "metal") and rng.random() < 0.3:  # metal / dielectric regions
        kind = str(rng.choice(["checker", "stripes", "dots", "cracks", "noise", "grid"]))
        t = pattern(rng, kind)
        metal_tex = (t > 0.5).astype(np.float32) if rng.random() < 0.7 else t
        metallic = float(metal_tex.mean())
        info["metal_pattern"] = kind
    return Material(base.astype(np.float32), roughness, metallic, tex, float(rng.integers(1, 4)), rough_tex, metal_tex,
                    wrap, info=info)


def _rest(points: np.ndarray) -> np.ndarray:
    """Offset putting the points' lowest point on y = 0 and their xz bounding-box centre at 0."""
    lo, hi = points.min(0), points.max(0)
    return np.array([-(lo[0] + hi[0]) / 2, -lo[1], -(lo[2] + hi[2]) / 2])


def _random_tilt(rng: np.random.Generator, p: float, max_deg: float) -> np.ndarray:
    R = rotation_y(rng.uniform(0, 2 * np.pi))
    if rng.random() < p:
        a = rng.uniform(0, 2 * np.pi)
        R = _rot([np.cos(a), 0.0, np.sin(a)], np.deg2rad(rng.uniform(10.0, max_deg))) @ R
    return R


def _mesh_object(rng: np.random.Generator, kind: str, size: float) -> tuple[meshes.MeshData, dict, np.ndarray]:
    """A procedural mesh of ``kind`` (object space) and its parameters, plus its rotation."""
    if kind == "torus":
        r_ratio = rng.uniform(0.2, 0.5)
        m = meshes.torus(size * 0.75, size * 0.75 * r_ratio)
        p = {"R": size * 0.75, "r": size * 0.75 * r_ratio}
        R = _random_tilt(rng, 0.6, 90.0)
    elif kind == "superquadric":
        e1, e2 = rng.uniform(0.2, 2.2, 2)
        a, b, c = size * rng.uniform(0.5, 1.0, 3)
        m = meshes.superquadric(a, b, c, e1, e2)
        p = {"abc": [a, b, c], "e1": e1, "e2": e2}
        R = _random_tilt(rng, 0.3, 45.0)
    elif kind == "blob":
        amp, freq = rng.uniform(0.1, 0.35), rng.uniform(1.5, 4.0)
        m = meshes.blob(rng, amp, freq)
        s = size * 0.8
        m = meshes.MeshData(m.positions * s, m.faces, m.uv, m.normals)
        p = {"amp": amp, "freq": freq}
        R = _random_tilt(rng, 0.5, 90.0)
    elif kind == "revolution":
        h, r = size * rng.uniform(1.0, 2.5), size * rng.uniform(0.4, 0.8)
        m = meshes.revolution(rng, h, r)
        p = {"height": h, "radius": r}
        R = _random_tilt(rng, 0.15, 90.0)
    elif kind == "extrusion":
        h, r = size * rng.uniform(0.3, 1.8), size * rng.uniform(0.5, 0.9)
        m, poly = meshes.extrusion(rng, h, r)
        p = {"height": h, "radius": r, "polygon": poly}
        R = _random_tilt(rng, 0.15, 90.0)
    else:
        raise ValueError(f"unknown mesh kind '{kind}'")
    p = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in p.items()}
    if "abc" in p:
        p["abc"] = [float(x) for x in p["abc"]]
    return m, p, R


def _random_object(rng: np.random.Generator, kind: str, size: float) -> Shape:
    """An object of ``kind`` resting on y = 0 with its xz bounding-box centre at the origin."""
    mat = random_material(rng)
    if kind == "sphere":
        return Shape("sphere", mat, center=np.array([0.0, size, 0.0]), radius=size)
    if kind == "cube":
        s = size * rng.uniform(0.45, 0.9, size=3)
        R = _random_tilt(rng, 0.25, 45.0)
        m = _affine(R, [0.0, 0.0, 0.0], s)
        shape = Shape("cube", mat, to_world=m)
    elif kind == "cylinder":  # upright (no bottom cap: it sits on the floor), lying or tilted
        r, h = size * rng.uniform(0.3, 0.8), size * rng.uniform(0.5, 2.2)
        u = rng.random()
        if u < 0.55:
            shape = Shape("cylinder", mat, p0=np.zeros(3), p1=np.array([0.0, h, 0.0]), radius=r, caps=(False, True))
            return shape
        if u < 0.85:  # lying on its side
            axis = rotation_y(rng.uniform(0, 2 * np.pi)) @ np.array([1.0, 0.0, 0.0])
        else:  # tilted 10–60° from upright
            axis = _random_tilt(rng, 1.0, 60.0) @ np.array([0.0, 1.0, 0.0])
        shape = Shape("cylinder", mat, p0=-axis * h / 2, p1=axis * h / 2, radius=r, caps=(True, True))
    elif kind == "disk":  # a plate lying on the floor
        r = size * rng.uniform(0.8, 1.4)
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # +z → +y
        return Shape("disk", mat, to_world=_affine(Rx, [0.0, DISK_LIFT, 0.0], [r, r, 1.0]))
    else:
        mesh, params, R = _mesh_object(rng, kind, size)
        mesh = mesh.transformed(R, np.zeros(3))
        shape = Shape("mesh", mat, mesh=mesh, mesh_kind=kind, params=params)
    return _translate(shape, _rest(shape.points()))


def _translate(shape: Shape, offset: np.ndarray) -> Shape:
    if shape.center is not None:
        shape.center = shape.center + offset
    if shape.p0 is not None:
        shape.p0, shape.p1 = shape.p0 + offset, shape.p1 + offset
    if shape.to_world is not None:
        shape.to_world = shape.to_world.copy()
        shape.to_world[:3, 3] += offset
    if shape.mesh is not None:
        shape.mesh = shape.mesh.transformed(np.eye(3), offset)
    return shape


def packed_spot(rng: np.random.Generator, placed: list[tuple[np.ndarray, float]], r: float) -> np.ndarray | None:
    """Compact packing: along 8 random rays from the placed footprints' centre, the nearest spot (x, z) where a
    footprint of radius ``r`` clears every placed one by a drawn gap; the nearest of them (None: no room)."""
    centre = np.mean([q for q, _ in placed], axis=0)
    gap = rng.uniform(0.03, 0.3)
    best = None
    for a in rng.uniform(0, 2 * np.pi, 8):
        u = np.array([np.cos(a), np.sin(a)])
        for s in np.arange(0.0, 8.0, 0.02):
            cand = centre + s * u
            if all(np.linalg.norm(cand - q) > qr + r + gap for q, qr in placed):
                break
        else:
            continue
        if best is None or s < best[0]:
            best = (s, cand)
    return None if best is None else best[1]


def footprint(shape: Shape) -> tuple[np.ndarray, float]:
    """Centre (x, z) of the shape's xz bounding box and the radius of a circle around it
    holding the shape's xz projection."""
    if shape.type == "sphere":
        return shape.center[[0, 2]].astype(float), float(shape.radius)
    p = shape.points()[:, [0, 2]]
    c = (p.min(0) + p.max(0)) / 2
    return c, float(np.linalg.norm(p - c, axis=1).max())


def _ground(rng: np.random.Generator, half: float = 30.0) -> Shape:
    tile_world = rng.uniform(0.4, 2.5)  # world size of one texture tile
    tex, kind = random_texture(rng, photo_p=0.4)
    if rng.random() < 0.5:  # tone the floor down so objects stand out more often
        tex = (tex * rng.uniform(0.3, 1.0)).astype(np.float32)
    rough_tex = None
    roughness = float(rng.uniform(0.3, 1.0))
    if rng.random() < 0.2:
        lo, hi = sorted(rng.uniform(0.1, 1.0, 2))
        rough_tex = (lo + (hi - lo) * pattern(rng, str(rng.choice(PROCEDURAL)))).astype(np.float32)
        roughness = float(rough_tex.mean())
    mat = Material(tex.mean(axis=(0, 1)), roughness, 0.0 if rng.random() < 0.9 else float(rng.uniform(0.0, 1.0)), tex,
                   2 * half / tile_world, rough_tex, None, "mirror" if kind in PHOTOS else "repeat",
                   info={"class": "ground", "pattern": kind})
    # Mitsuba's rectangle is [−1, 1]² in xy with normal +z: rotate +z onto +y
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    return Shape("plane", mat, to_world=_affine(Rx, [0.0, 0.0, 0.0], [half, half, 1.0]))


# --------------------------------------------------------------------------- cameras


def projected_extent(points: np.ndarray, cam_to_world: np.ndarray, fov_y_deg: float) -> float:
    """max over points of max(|x_ndc|, |y_ndc|) for a square frame (inf if a point is behind)."""
    C = np.asarray(cam_to_world, float)
    q = (points - C[:3, 3]) @ C[:3, :3]  # camera coordinates (OpenGL: looks down −z)
    z = -q[:, 2]
    if np.any(z <= 1e-6):
        return float("inf")
    return float(np.max(np.maximum(np.abs(q[:, 0]), np.abs(q[:, 1])) / z) / np.tan(np.deg2rad(fov_y_deg) / 2))


def fit_distance(points: np.ndarray, target: np.ndarray, direction: np.ndarray, fov_y_deg: float, fill: float) -> float:
    """Distance d along the unit ``direction`` from ``target`` at which the camera looking at
    ``target`` sees the points' farthest projection at |ndc| = ``fill`` (bisection; the
    extent decreases monotonically with d once every point is in front)."""
    R = float(np.linalg.norm(points - target, axis=1).max())
    lo, hi = R * 1.001 + 1e-6, R * 1e3 + 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if projected_extent(points, look_at(target + mid * direction, target), fov_y_deg) > fill:
            lo = mid
        else:
            hi = mid
    return hi


def _direction(az: float, el: float) -> np.ndarray:
    return np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])


def camera_path(rng: np.random.Generator, kind: str, points: np.ndarray, frames: int) -> tuple[list[Camera], dict]:
    """Cameras framed on ``points`` (the objects): static for 'objects', orbit / dolly / pan for 'scenes'."""
    lo, hi = points.min(0), points.max(0)
    target = (lo + hi) / 2
    fov = float(rng.uniform(30.0, 50.0))
    fill = float(rng.uniform(0.65, 0.92) if kind == "objects" else rng.uniform(0.8, 1.05))  # > 1: cropped a little
    az0 = rng.uniform(0, 2 * np.pi)
    el0 = np.deg2rad(rng.uniform(6.0, 40.0) if rng.random() < 0.85 else rng.uniform(40.0, 65.0))
    t = np.linspace(0.0, 1.0, frames)
    mode = "static" if kind == "objects" else str(rng.choice(CAMERA_PATHS[1:], p=[0.45, 0.3, 0.25]))
    cams, info = [], {"camera_path": mode, "fill": fill, "fov_y_deg": fov}
    if mode in ("static", "orbit"):
        sweep = 0.0 if mode == "static" else rng.uniform(np.deg2rad(15), np.deg2rad(70)) * rng.choice([-1.0, 1.0])
        del_ = 0.0 if mode == "static" else np.deg2rad(rng.uniform(-10, 10))
        for f in range(frames):
            el = float(np.clip(el0 + del_ * t[f], np.deg2rad(4.0), np.deg2rad(70.0)))
            d = _direction(az0 + sweep * t[f], el)
            cams.append(Camera(fov, look_at(target + fit_distance(points, target, d, fov, fill) * d, target)))
        info["sweep_deg"] = float(np.rad2deg(sweep))
    elif mode == "dolly":
        d = _direction(az0, el0)
        near = fit_distance(points, target, d, fov, min(fill + 0.1, 1.1))
        s = rng.uniform(0.25, 0.7)
        inward = rng.random() < 0.5
        for f in range(frames):
            k = (1.0 - t[f]) if inward else t[f]
            cams.append(Camera(fov, look_at(target + near * (1.0 + s * k) * d, target)))
        info["dolly"] = float(s if inward else -s)
    else:  # pan: the camera turns about its vertical axis, the objects slide across the frame
        d = _direction(az0, el0)
        dist = fit_distance(points, target, d, fov, fill * 0.85)
        o = target + dist * d
        right = np.cross([0.0, 1.0, 0.0], d)
        right /= np.linalg.norm(right)
        amp = rng.uniform(0.1, 0.3) * dist * np.tan(np.deg2rad(fov) / 2)
        sign = rng.choice([-1.0, 1.0])
        for f in range(frames):
            cams.append(Camera(fov, look_at(o, target + sign * amp * (2 * t[f] - 1) * right)))
        info["pan_deg"] = float(np.rad2deg(2 * np.arctan(amp / dist)))
    return cams, info


# --------------------------------------------------------------------------- the scene


def kind_for_seed(seed: int, kind: str) -> str:
    """Resolve 'mixed' to a kind, as a pure function of the seed (40 % objects)."""
    if kind in SCENE_KINDS:
        return kind
    if kind != "mixed":
        raise ValueError(f"unknown scene kind '{kind}' (objects, scenes or mixed)")
    rng = np.random.Generator(np.random.PCG64([int(seed), 7]))
    return "objects" if rng.random() < 0.4 else "scenes"


def _pick_type(rng: np.random.Generator, n_obj: int) -> str:
    p = np.array([0.12, 0.12, 0.12, 0.04 if n_obj > 1 else 0.0, 0.12, 0.12, 0.12, 0.12, 0.12])
    return str(rng.choice(SHAPE_TYPES, p=p / p.sum()))


def make_scene(seed: int, kind: str = "scenes", frames: int = 8, env_height: int = 128) -> SceneDesc:
    """The scene of ``seed`` (pure function of its arguments)."""
    kind = kind_for_seed(seed, kind)
    if frames < 1:
        raise ValueError("frames must be >= 1")
    rng = np.random.Generator(np.random.PCG64([int(seed), SYNTH_VERSION]))
    n_obj = 1 if kind == "objects" else int(rng.choice([2, 3, 4, 5], p=[0.35, 0.35, 0.2, 0.1]))

    shapes = [_ground(rng)]
    placed: list[tuple[np.ndarray, float]] = []
    for i in range(n_obj):
        size = rng.uniform(0.5, 0.9) if kind == "objects" else rng.uniform(0.3, 0.7)
        shape = _random_object(rng, _pick_type(rng, n_obj), size)
        c, r = footprint(shape)
        pos = -c
        if placed:
            spot = packed_spot(rng, placed, r)
            if spot is None:
                continue  # no room: fewer objects
            pos = spot - c
        shape = _translate(shape, np.array([pos[0], 0.0, pos[1]]))
        placed.append((c + pos, r))
        shapes.append(shape)

    points = np.concatenate([s.points() for s in shapes[1:]])
    cameras, cam_info = camera_path(rng, kind, points, frames)
    t = np.linspace(0.0, 1.0, frames)
    a0 = rng.uniform(0, 2 * np.pi)
    if kind == "objects":
        sweep = rng.uniform(np.pi / 3, np.pi) * rng.choice([-1.0, 1.0])  # env rotation over the clip
        env_angles = a0 + sweep * t
    elif rng.random() < 0.3:
        env_angles = a0 + rng.uniform(np.pi / 6, np.pi / 2) * rng.choice([-1.0, 1.0]) * t
    else:
        env_angles = np.full(frames, a0)
    env, env_info = make_env(rng, env_height)
    env_to_world = np.stack([rotation_y(a) for a in env_angles])
    info = {"env": env_info, "env_rotating": bool(np.ptp(env_angles) > 0), **cam_info}
    return SceneDesc(int(seed), kind, shapes, cameras, env, env_to_world, info)
