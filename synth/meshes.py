"""Procedural closed triangle meshes (pure numpy; :mod:`synth.render` turns them into ``mi.Mesh``).

Every generator returns a :class:`MeshData` centred near the origin, +Y up, **closed**
(watertight as a union of parts), faces wound counter-clockwise seen from outside, with
area-weighted vertex normals welded by position inside each part (so uv seams shade
smoothly) and kept separate between parts (so cap rims and prism edges stay sharp).

* ``torus``         — R, r;
* ``superquadric``  — superellipsoid of Barr (1981, "Superquadrics and angle-preserving
                      transformations", IEEE CG&A 1(1)): x = a·C(η)^ε₁·C(ω)^ε₂,
                      y = b·S(η)^ε₁, z = c·C(η)^ε₁·S(ω)^ε₂ with C(x)^ε = sgn(cos x)|cos x|^ε;
* ``blob``          — a sphere displaced along its normal by smooth noise on the sphere;
* ``revolution``    — a lathe (vase, bottle, bowl…) from a random smooth profile r(y), capped;
* ``extrusion``     — a prism of a star / regular / random star-shaped polygon / gear,
                      optionally tapered and twisted, capped.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MESH_KINDS: tuple[str, ...] = ("torus", "superquadric", "blob", "revolution", "extrusion")


@dataclass
class MeshData:
    positions: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64, CCW seen from outside
    uv: np.ndarray  # [V, 2]
    normals: np.ndarray  # [V, 3] unit

    def transformed(self, R: np.ndarray, t) -> "MeshData":
        return MeshData(self.positions @ R.T + np.asarray(t, float), self.faces, self.uv, self.normals @ R.T)

    def signed_volume(self) -> float:
        a, b, c = (self.positions[self.faces[:, k]] for k in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def face_normals(self) -> np.ndarray:
        a, b, c = (self.positions[self.faces[:, k]] for k in range(3))
        return np.cross(b - a, c - a)


# --------------------------------------------------------------------------- parts


def _vertex_normals(pos: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals, welded over vertices that share a position."""
    key = np.round(pos, 7)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    fn = np.cross(pos[faces[:, 1]] - pos[faces[:, 0]], pos[faces[:, 2]] - pos[faces[:, 0]])
    acc = np.zeros((inv.max() + 1, 3))
    for k in range(3):
        np.add.at(acc, inv[faces[:, k]], fn)
    n = acc[inv]
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-20)


@dataclass
class _Part:
    pos: np.ndarray
    faces: np.ndarray
    uv: np.ndarray


def _grid_part(P: np.ndarray, uv: np.ndarray, inside: np.ndarray) -> _Part:
    """Triangulate a parametric grid ``P [nu, nv, 3]``; orient faces away from ``inside``
    (an interior reference point per grid vertex, same shape as P)."""
    nu, nv = P.shape[:2]
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    pos, ref = P.reshape(-1, 3), inside.reshape(-1, 3)
    fn = np.cross(pos[faces[:, 1]] - pos[faces[:, 0]], pos[faces[:, 2]] - pos[faces[:, 0]])
    out = pos[faces].mean(1) - ref[faces].mean(1)
    area = np.linalg.norm(fn, axis=1)
    keep = area > 1e-14  # drop the degenerate triangles at poles
    faces, fn, out = faces[keep], fn[keep], out[keep]
    if np.sum(np.einsum("ij,ij->i", fn, out)) < 0:
        faces = faces[:, [0, 2, 1]]
    return _Part(pos, faces, uv.reshape(-1, 2))


def _fan_part(ring: np.ndarray, centre: np.ndarray, outward: np.ndarray, uv_scale: float) -> _Part:
    """A cap: triangle fan from ``centre`` over the closed polygon ``ring [n, 3]``, facing ``outward``."""
    n = len(ring)
    pos = np.concatenate([centre[None], ring])
    faces = np.stack([np.zeros(n, int), 1 + np.arange(n), 1 + (np.arange(n) + 1) % n], -1)
    fn = np.cross(pos[faces[:, 1]] - pos[faces[:, 0]], pos[faces[:, 2]] - pos[faces[:, 0]])
    if np.sum(fn @ outward) < 0:
        faces = faces[:, [0, 2, 1]]
    uv = 0.5 + pos[:, [0, 2]] / (2.0 * uv_scale)
    return _Part(pos, faces, uv)


def _assemble(parts: list[_Part]) -> MeshData:
    pos, faces, uv, nrm, off = [], [], [], [], 0
    for p in parts:
        pos.append(p.pos)
        faces.append(p.faces + off)
        uv.append(p.uv)
        nrm.append(_vertex_normals(p.pos, p.faces))
        off += len(p.pos)
    m = MeshData(np.concatenate(pos).astype(np.float64), np.concatenate(faces).astype(np.int64),
                 np.concatenate(uv).astype(np.float64), np.concatenate(nrm))
    if m.signed_volume() < 0:  # safety net: the construction above orients every part outward
        m.faces = m.faces[:, [0, 2, 1]]
        m.normals = -m.normals
    return m


def _spow(x: np.ndarray, e: float) -> np.ndarray:
    """sgn(x)|x|^e, with |x| < 1e-12 taken as 0 (cos(π/2) is 6e-17 in floats, and 6e-17^0.2
    is 5e-4: without this the poles and the seam would not close)."""
    x = np.where(np.abs(x) < 1e-12, 0.0, x)
    return np.sign(x) * np.abs(x) ** e


# --------------------------------------------------------------------------- generators


def torus(R: float, r: float, nu: int = 48, nv: int = 24) -> MeshData:
    u = np.linspace(0.0, 2 * np.pi, nu + 1)[:, None]
    v = np.linspace(0.0, 2 * np.pi, nv + 1)[None, :]
    ring = np.stack([R * np.cos(u) * np.ones_like(v), 0 * u * v, R * np.sin(u) * np.ones_like(v)], -1)
    P = np.stack([(R + r * np.cos(v)) * np.cos(u), r * np.sin(v) * np.ones_like(u), (R + r * np.cos(v)) * np.sin(u)], -1)
    uv = np.stack(np.broadcast_arrays(u / (2 * np.pi), v / (2 * np.pi)), -1)
    return _assemble([_grid_part(P, uv, ring)])


def superquadric(a: float, b: float, c: float, e1: float, e2: float, nu: int = 48, nv: int = 32) -> MeshData:
    w = np.linspace(-np.pi, np.pi, nu + 1)[:, None]
    eta = np.linspace(-np.pi / 2, np.pi / 2, nv + 1)[None, :]
    ce, se = _spow(np.cos(eta), e1), _spow(np.sin(eta), e1)
    P = np.stack([a * ce * _spow(np.cos(w), e2), b * se * np.ones_like(w), c * ce * _spow(np.sin(w), e2)], -1)
    uv = np.stack(np.broadcast_arrays((w + np.pi) / (2 * np.pi), (eta + np.pi / 2) / np.pi), -1)
    return _assemble([_grid_part(P, uv, np.zeros_like(P))])


def blob(rng: np.random.Generator, amp: float, freq: float, waves: int = 6, nu: int = 48, nv: int = 32) -> MeshData:
    phi = np.linspace(0.0, 2 * np.pi, nu + 1)[:, None]
    th = np.linspace(0.0, np.pi, nv + 1)[None, :]
    d = np.stack([np.sin(th) * np.cos(phi), np.cos(th) * np.ones_like(phi), np.sin(th) * np.sin(phi)], -1)
    noise = np.zeros(d.shape[:2])
    for _ in range(waves):
        k = rng.normal(size=3) * freq
        noise += np.sin(d @ k + rng.random() * 2 * np.pi)
    noise /= np.sqrt(waves / 2.0)
    r = np.clip(1.0 + amp * noise, 0.45, 1.8)
    P = d * r[..., None]
    P[:, 0] = P[0, 0]  # poles: one position (θ = 0 is the same point for every φ)
    P[:, -1] = P[0, -1]
    uv = np.stack(np.broadcast_arrays(phi / (2 * np.pi), th / np.pi), -1)
    return _assemble([_grid_part(P, uv, np.zeros_like(P))])


def revolution(rng: np.random.Generator, height: float, radius: float, nu: int = 48, nv: int = 40) -> MeshData:
    """A capped solid of revolution about +Y, base at y = 0, with a random smooth profile."""
    t = np.linspace(0.0, 1.0, nv + 1)
    prof = np.ones_like(t) * rng.uniform(0.5, 1.0)
    for k in range(1, 4):  # a few low-frequency bumps: vases, bottles, bowls, spindles
        prof += rng.uniform(-0.35, 0.35) / k * np.sin(np.pi * k * t + rng.uniform(0, 2 * np.pi))
    prof += rng.uniform(-0.4, 0.2) * t  # taper
    prof = np.clip(prof, 0.12, 1.0) * radius
    phi = np.linspace(0.0, 2 * np.pi, nu + 1)[:, None]
    y = (t * height)[None, :]
    P = np.stack([prof[None] * np.cos(phi), y * np.ones_like(phi), prof[None] * np.sin(phi)], -1)
    axis = np.stack([0 * P[..., 0], P[..., 1], 0 * P[..., 2]], -1)
    uv = np.stack(np.broadcast_arrays(phi / (2 * np.pi), t[None]), -1)
    side = _grid_part(P, uv, axis)
    ring0, ring1 = P[:-1, 0], P[:-1, -1]
    bottom = _fan_part(ring0, np.array([0.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]), radius)
    top = _fan_part(ring1, np.array([0.0, height, 0.0]), np.array([0.0, 1.0, 0.0]), radius)
    return _assemble([side, bottom, top])


def _polygon(rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """A star-shaped (around the origin) closed polygon ``[n, 2]`` of outer radius ≈ 1, CCW."""
    kind = str(rng.choice(["star", "ngon", "random", "gear"]))
    if kind == "star":
        n = int(rng.integers(4, 9))
        ang = np.arange(2 * n) * np.pi / n
        r = np.where(np.arange(2 * n) % 2 == 0, 1.0, rng.uniform(0.35, 0.7))
    elif kind == "ngon":
        n = int(rng.integers(3, 9))
        ang = np.arange(n) * 2 * np.pi / n
        r = np.ones(n)
    elif kind == "random":
        n = int(rng.integers(5, 10))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        r = rng.uniform(0.55, 1.0, n)
    else:  # gear: teeth as pairs of points on the outer radius
        n = int(rng.integers(6, 13))
        base = np.arange(n) * 2 * np.pi / n
        w = np.pi / n * 0.5
        ang = np.stack([base - w, base + w, base + np.pi / n - w * 0.8, base + np.pi / n + w * 0.8], 1).reshape(-1)
        r = np.tile([1.0, 1.0, 0.78, 0.78], n)
    return np.stack([r * np.cos(ang), r * np.sin(ang)], 1), kind


def extrusion(rng: np.random.Generator, height: float, radius: float, levels: int = 10) -> tuple[MeshData, str]:
    """A capped prism of a random polygon about +Y (base at y = 0), maybe tapered and twisted.

    Each polygon edge is its own strip of vertices, so prism edges stay sharp."""
    poly, kind = _polygon(rng)
    poly = poly * radius
    twist = rng.uniform(-np.pi / 2, np.pi / 2) if rng.random() < 0.4 else 0.0
    taper = rng.uniform(0.5, 1.0) if rng.random() < 0.4 else 1.0
    lv = levels if twist else 1
    t = np.linspace(0.0, 1.0, lv + 1)

    def section(k):
        a, s = twist * t[k], 1.0 + (taper - 1.0) * t[k]
        c, sn = np.cos(a), np.sin(a)
        x, z = s * (c * poly[:, 0] - sn * poly[:, 1]), s * (sn * poly[:, 0] + c * poly[:, 1])
        return np.stack([x, np.full_like(x, t[k] * height), z], 1)

    rings = np.stack([section(k) for k in range(lv + 1)])  # [lv+1, n, 3]
    n = poly.shape[0]
    parts = []
    perim = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(np.vstack([poly, poly[:1]]), axis=0), axis=1))])
    for e in range(n):  # strip of edge e: grid over (edge end, level)
        P = np.stack([rings[:, e], rings[:, (e + 1) % n]], 0)  # [2, lv+1, 3]
        axis = np.stack([0 * P[..., 0], P[..., 1], 0 * P[..., 2]], -1)
        uu = np.array([perim[e], perim[e + 1]])[:, None] / max(perim[-1], 1e-9)
        uv = np.stack(np.broadcast_arrays(uu, t[None, :]), -1)
        parts.append(_grid_part(P, uv, axis))
    parts.append(_fan_part(rings[0], np.array([0.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]), radius))
    parts.append(_fan_part(rings[-1], np.array([0.0, height, 0.0]), np.array([0.0, 1.0, 0.0]), radius))
    return _assemble(parts), kind
