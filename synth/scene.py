"""Procedural scene descriptions: a pure function of an integer seed.

A scene is a textured ground plane (y = 0, +Y up), 1–3 primitives resting on it (Mitsuba
built-in sphere, cube, cylinder with disc caps) that do not interpenetrate, a principled
material per shape, a camera path over F frames (OpenGL ``cam_to_world``, as in
``runtime.formats.Camera``) and an HDR env map with its per-frame ``env_to_world``.

Two kinds (DESIGN §6):
* ``objects`` — one object, static camera, rotating environment;
* ``scenes``  — 2–3 objects, orbiting / dollying camera, mostly static environment.

Nothing here imports Mitsuba; :mod:`synth.render` turns a :class:`SceneDesc` into frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from runtime.encodings import rotation_y
from runtime.formats import Camera

from .envmaps import make_env

SCENE_KINDS: tuple[str, ...] = ("objects", "scenes")
SHAPE_TYPES: tuple[str, ...] = ("sphere", "cube", "cylinder")
#: Version of the generator: recorded in every clip, bumped whenever a seed's scene changes.
SYNTH_VERSION = 1


@dataclass
class Material:
    """Principled material. ``texture``: optional linear base-colour tile ``[h, w, 3]``
    in [0, 1] (replaces ``base_color``), repeated ``tex_repeat`` times across the uv range."""

    base_color: np.ndarray
    roughness: float
    metallic: float
    texture: np.ndarray | None = None
    tex_repeat: float = 1.0

    def describe(self) -> dict:
        return {
            "base_color": [float(c) for c in self.base_color],
            "roughness": float(self.roughness),
            "metallic": float(self.metallic),
            "textured": self.texture is not None,
        }


@dataclass
class Shape:
    """One shape. ``type``: plane | sphere | cube | cylinder.

    plane: ``to_world`` of Mitsuba's rectangle; sphere: ``center``, ``radius``;
    cube: ``to_world`` of Mitsuba's [−1, 1]³ cube; cylinder: ``p0``, ``p1``, ``radius``
    (caps are added by the renderer where ``caps`` says).
    """

    type: str
    material: Material
    to_world: np.ndarray | None = None
    center: np.ndarray | None = None
    radius: float = 1.0
    p0: np.ndarray | None = None
    p1: np.ndarray | None = None
    caps: tuple[bool, bool] = (True, True)

    def describe(self) -> dict:
        d = {"type": self.type, "material": self.material.describe()}
        if self.type == "sphere":
            d.update(center=self.center.tolist(), radius=float(self.radius))
        elif self.type == "cylinder":
            d.update(p0=self.p0.tolist(), p1=self.p1.tolist(), radius=float(self.radius))
        else:
            d.update(to_world=self.to_world.tolist())
        return d


@dataclass
class SceneDesc:
    seed: int
    kind: str
    shapes: list[Shape]
    cameras: list[Camera]
    env: np.ndarray  # [He, 2He, 3] float32
    env_to_world: np.ndarray  # [F, 3, 3]
    info: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return len(self.cameras)

    def describe(self) -> dict:
        return {
            "version": SYNTH_VERSION,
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


def _affine(R: np.ndarray, t, s=(1.0, 1.0, 1.0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = R @ np.diag(np.asarray(s, float))
    m[:3, 3] = t
    return m


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def random_color(rng: np.random.Generator, lo: float = 0.05, hi: float = 0.95, sat=(0.0, 0.9)) -> np.ndarray:
    """Linear RGB colour drawn in HSV (sRGB-encoded value in [lo, hi])."""
    h, s, v = rng.random(), rng.uniform(*sat), rng.uniform(lo, hi)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    srgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return _srgb_to_linear(srgb)


def random_texture(rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """A tileable linear base-colour tile ``[size, size, 3]``: checker, stripes or noise."""
    c1, c2 = random_color(rng), random_color(rng)
    y, x = (np.mgrid[0:size, 0:size] + 0.5) / size
    kind = rng.choice(["checker", "stripes", "noise"], p=[0.45, 0.2, 0.35])
    if kind == "checker":
        n = int(rng.choice([2, 4]))
        t = ((np.floor(x * n) + np.floor(y * n)) % 2).astype(float)
    elif kind == "stripes":
        n = int(rng.integers(2, 6))
        t = (np.sin(2 * np.pi * n * (x if rng.random() < 0.5 else x + y)) > 0).astype(float)
    else:  # periodic smooth noise: random integer-frequency Fourier series
        t = np.zeros_like(x)
        for _ in range(8):
            fx, fy = rng.integers(-4, 5, size=2)
            t += np.sin(2 * np.pi * (fx * x + fy * y) + rng.random() * 2 * np.pi) / max(1.0, np.hypot(fx, fy))
        t = np.clip(0.5 + t / (2.0 * max(np.abs(t).max(), 1e-6)) * rng.uniform(1.0, 2.0), 0.0, 1.0)
    tex = c1 * t[..., None] + c2 * (1.0 - t[..., None])
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def random_material(rng: np.random.Generator, allow_texture: bool = True) -> Material:
    u = rng.random()
    metallic = 0.0 if u < 0.5 else (1.0 if u < 0.85 else float(rng.uniform(0.0, 1.0)))
    roughness = float(rng.uniform(0.05, 1.0))
    base = random_color(rng, lo=0.45, hi=1.0) if metallic >= 0.5 else random_color(rng)
    tex = random_texture(rng) if allow_texture and rng.random() < 0.25 else None
    return Material(base.astype(np.float32), roughness, metallic, tex, float(rng.integers(1, 4)))


def _random_object(rng: np.random.Generator, kind: str, size: float) -> tuple[Shape, float, float]:
    """An object centred on the origin's vertical axis resting on y = 0.

    Returns the shape (positions relative to (0, 0, 0)), its footprint radius in the xz
    plane, and its height.
    """
    mat = random_material(rng)
    if kind == "sphere":
        r = size
        return Shape("sphere", mat, center=np.array([0.0, r, 0.0]), radius=r), r, 2 * r
    if kind == "cube":
        s = size * rng.uniform(0.55, 0.9, size=3)
        R = rotation_y(rng.uniform(0, np.pi / 2))
        return Shape("cube", mat, to_world=_affine(R, [0.0, s[1], 0.0], s)), float(np.hypot(s[0], s[2])), 2 * s[1]
    # cylinder: upright (no bottom cap, it sits on the floor) or lying on its side
    r = size * rng.uniform(0.4, 0.8)
    h = size * rng.uniform(0.8, 2.2)
    if rng.random() < 0.65:
        shape = Shape("cylinder", mat, p0=np.array([0.0, 0.0, 0.0]), p1=np.array([0.0, h, 0.0]), radius=r,
                      caps=(False, True))
        return shape, r, h
    a = rng.uniform(0, 2 * np.pi)
    axis = np.array([np.cos(a), 0.0, np.sin(a)]) * (h / 2)
    c = np.array([0.0, r, 0.0])
    shape = Shape("cylinder", mat, p0=c - axis, p1=c + axis, radius=r, caps=(True, True))
    return shape, float(np.hypot(h / 2, r)), 2 * r


def _translate(shape: Shape, offset: np.ndarray) -> Shape:
    if shape.center is not None:
        shape.center = shape.center + offset
    if shape.p0 is not None:
        shape.p0, shape.p1 = shape.p0 + offset, shape.p1 + offset
    if shape.to_world is not None:
        shape.to_world = shape.to_world.copy()
        shape.to_world[:3, 3] += offset
    return shape


def _ground(rng: np.random.Generator, half: float = 30.0) -> Shape:
    tile_world = rng.uniform(0.4, 2.0)  # world size of one texture tile
    tex = random_texture(rng)
    if rng.random() < 0.5:  # tone the floor down so objects stand out more often
        tex = (tex * rng.uniform(0.3, 1.0)).astype(np.float32)
    mat = Material(tex.mean(axis=(0, 1)), float(rng.uniform(0.3, 1.0)),
                   0.0 if rng.random() < 0.9 else float(rng.uniform(0.0, 1.0)), tex, 2 * half / tile_world)
    # Mitsuba's rectangle is [−1, 1]² in xy with normal +z: rotate +z onto +y
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    return Shape("plane", mat, to_world=_affine(Rx, [0.0, 0.0, 0.0], [half, half, 1.0]))


# --------------------------------------------------------------------------- the scene


def kind_for_seed(seed: int, kind: str) -> str:
    """Resolve 'mixed' to a kind, as a pure function of the seed (40 % objects)."""
    if kind in SCENE_KINDS:
        return kind
    if kind != "mixed":
        raise ValueError(f"unknown scene kind '{kind}' (objects, scenes or mixed)")
    rng = np.random.Generator(np.random.PCG64([int(seed), 7]))
    return "objects" if rng.random() < 0.4 else "scenes"


def make_scene(seed: int, kind: str = "scenes", frames: int = 8, env_height: int = 128) -> SceneDesc:
    """The scene of ``seed`` (pure function of its arguments)."""
    kind = kind_for_seed(seed, kind)
    if frames < 1:
        raise ValueError("frames must be >= 1")
    rng = np.random.Generator(np.random.PCG64(int(seed)))
    n_obj = 1 if kind == "objects" else int(rng.integers(2, 4))

    shapes = [_ground(rng)]
    placed: list[tuple[np.ndarray, float]] = []
    heights = []
    for i in range(n_obj):
        size = rng.uniform(0.5, 0.8) if kind == "objects" else rng.uniform(0.3, 0.6)
        shape, foot, height = _random_object(rng, str(rng.choice(SHAPE_TYPES)), size)
        pos = np.zeros(3)
        if i > 0:  # rejection-sample a spot whose footprint clears every placed one
            spread = 0.6 + 0.5 * n_obj
            for _attempt in range(200):
                pos = np.array([rng.uniform(-spread, spread), 0.0, rng.uniform(-spread, spread)])
                if all(np.linalg.norm(pos - p) > foot + f + 0.05 for p, f in placed):
                    break
            else:
                continue  # no room: fewer objects
        placed.append((pos, foot))
        heights.append(height)
        shapes.append(_translate(shape, pos))

    centres = np.array([p for p, _ in placed])
    centre = centres.mean(axis=0)
    # radius of a sphere around (centre, mid-height) holding every object's bounding cylinder
    extent = max(np.linalg.norm(p - centre) + np.hypot(f, h / 2) for (p, f), h in zip(placed, heights))
    target = centre + np.array([0.0, 0.45 * max(heights), 0.0])

    fov = float(rng.uniform(30.0, 50.0))
    half = np.deg2rad(fov) / 2
    dist0 = extent / np.sin(half) * (rng.uniform(1.1, 1.5) if kind == "objects" else rng.uniform(0.85, 1.2))
    az0 = rng.uniform(0, 2 * np.pi)
    el0 = np.deg2rad(rng.uniform(8.0, 35.0))
    t = np.linspace(0.0, 1.0, frames)
    if kind == "objects":
        az, el, dist = np.full(frames, az0), np.full(frames, el0), np.full(frames, dist0)
        sweep = rng.uniform(np.pi / 3, np.pi) * rng.choice([-1.0, 1.0])  # env rotation over the clip
        env_angles = rng.uniform(0, 2 * np.pi) + sweep * t
    else:
        az = az0 + rng.uniform(np.deg2rad(15), np.deg2rad(60)) * rng.choice([-1.0, 1.0]) * t
        el = np.clip(el0 + np.deg2rad(rng.uniform(-8, 8)) * t, np.deg2rad(5.0), np.deg2rad(45.0))
        dist = dist0 * (1.0 + rng.uniform(-0.15, 0.15) * t)
        a0 = rng.uniform(0, 2 * np.pi)
        if rng.random() < 0.3:
            env_angles = a0 + rng.uniform(np.pi / 6, np.pi / 2) * rng.choice([-1.0, 1.0]) * t
        else:
            env_angles = np.full(frames, a0)
    cameras = []
    for f in range(frames):
        o = target + dist[f] * np.array([np.cos(el[f]) * np.sin(az[f]), np.sin(el[f]), np.cos(el[f]) * np.cos(az[f])])
        cameras.append(Camera(fov, look_at(o, target)))

    env, env_info = make_env(rng, env_height)
    env_to_world = np.stack([rotation_y(a) for a in env_angles])
    info = {"env": env_info, "env_rotating": bool(np.ptp(env_angles) > 0)}
    return SceneDesc(int(seed), kind, shapes, cameras, env, env_to_world, info)
