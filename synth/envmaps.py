"""Procedural HDR environment maps (equirect, DESIGN §3.3), numpy float32 ``[H, 2H, 3]``.

Four families, each a pure function of a numpy Generator:

* ``sky``      — zenith/horizon gradient, dim ground, a sun disc whose radiance is set so
                 that the sun gives 2–12× the sky's horizontal irradiance (10³–10⁵× sky);
* ``studio``   — dim backdrop and 2–4 bright area lights (discs / rectangles);
* ``overcast`` — CIE overcast sky (1 + 2 cos θ)/3, grey-ish, soft;
* ``colored``  — dim, saturated gradients plus one or two coloured lights.

Every map is normalised by its measured upper-hemisphere irradiance (so exposure is a
drawn number, not an accident of the recipe). Texel directions come from
:func:`runtime.encodings.equirect_directions`, the one convention the project has.
"""
from __future__ import annotations

import numpy as np

from runtime.encodings import equirect_directions

ENV_KINDS: tuple[str, ...] = ("sky", "studio", "overcast", "colored")
_LUMA = np.array([0.2126, 0.7152, 0.0722])


def texel_solid_angle(height: int, width: int) -> np.ndarray:
    """Solid angle of every texel ``[H, 1]`` (sums to 4π over the map)."""
    theta = np.pi * (np.arange(height) + 0.5) / height
    return ((2.0 * np.pi / width) * (np.pi / height) * np.sin(theta))[:, None]


def horizontal_irradiance(env: np.ndarray, up: bool = True) -> float:
    """Luminance irradiance on a horizontal plane facing +Y (``up``) or −Y."""
    H, W = env.shape[:2]
    d = equirect_directions(H, W)
    cos = np.maximum(d[..., 1] if up else -d[..., 1], 0.0)
    return float(np.sum((env @ _LUMA) * cos * texel_solid_angle(H, W)))


def _dir(elev: float, azim: float) -> np.ndarray:
    """World direction from elevation above the horizon and azimuth (φ of §3.3)."""
    return np.array([np.cos(elev) * np.sin(azim), np.sin(elev), -np.cos(elev) * np.cos(azim)])


def _disc(d: np.ndarray, centre: np.ndarray, radius: float, texel: float) -> np.ndarray:
    """Antialiased disc mask of angular ``radius`` around ``centre`` (edge ramp one texel wide)."""
    ang = np.arccos(np.clip(d @ centre, -1.0, 1.0))
    return np.clip((radius - ang) / texel + 0.5, 0.0, 1.0)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def _tint(rng: np.random.Generator, sat: float) -> np.ndarray:
    c = _hsv(rng.random(), sat, 1.0)
    return c / (c @ _LUMA)


def _smooth_noise(rng: np.random.Generator, d: np.ndarray, n: int = 6, freq: float = 3.0) -> np.ndarray:
    """Smooth noise on the sphere in [−1, 1]: a few random plane waves of the direction."""
    out = np.zeros(d.shape[:-1])
    for _ in range(n):
        k = rng.normal(size=3) * freq
        out += np.sin(d @ k + rng.random() * 2 * np.pi)
    return out / np.sqrt(n / 2.0) / 2.0


def _sky(rng, d, texel):
    up = np.clip(d[..., 1], 0.0, 1.0)[..., None]
    zenith = np.array([0.25, 0.45, 1.0]) * rng.uniform(0.6, 1.2) + rng.uniform(0, 0.15, 3)
    horizon = np.array([0.9, 0.92, 1.0]) * rng.uniform(0.8, 1.5) + rng.uniform(0, 0.2, 3)
    sky = horizon + (zenith - horizon) * up ** rng.uniform(0.3, 0.8)
    sun_elev = np.deg2rad(rng.uniform(4.0, 70.0))
    sun = _dir(sun_elev, rng.uniform(0, 2 * np.pi))
    # forward-scattering glow around the sun, stronger near the horizon
    glow = np.exp(-np.arccos(np.clip(d @ sun, -1, 1)) / rng.uniform(0.15, 0.4))[..., None]
    sky = sky * (1.0 + rng.uniform(0.5, 3.0) * glow)
    ground = rng.uniform(0.05, 0.3) * np.array([1.0, 0.9, 0.75]) * rng.uniform(0.7, 1.2, 3)
    below = np.clip(-d[..., 1] / 0.03, 0.0, 1.0)[..., None]  # soft horizon
    env = sky * (1 - below) + ground * below
    # sun: warm near the horizon, radiance set by the irradiance ratio sun : sky
    warm = np.clip(1.0 - sun_elev / np.deg2rad(35.0), 0.0, 1.0)
    sun_col = np.array([1.0, 1.0 - 0.35 * warm, 1.0 - 0.7 * warm]) * np.array([1.0, 0.97, 0.92])
    sun_col = sun_col / (sun_col @ _LUMA)
    mask = _disc(d, sun, np.deg2rad(rng.uniform(1.5, 3.0)), texel)
    e_sky = horizontal_irradiance(env)
    H, W = d.shape[:2]
    e_unit = float(np.sum(mask * np.maximum(d[..., 1], 0) * texel_solid_angle(H, W)))
    ratio = rng.uniform(2.0, 12.0)
    env = env + mask[..., None] * sun_col * (ratio * e_sky / max(e_unit, 1e-9))
    return env, {"sun_dir": sun.tolist(), "sun_to_sky": ratio}


def _studio(rng, d, texel):
    base = rng.uniform(0.02, 0.12) * (0.6 + 0.4 * np.clip(d[..., 1], -1, 1)[..., None]) * _tint(rng, 0.1)
    env = np.broadcast_to(base, d.shape).copy()
    H, W = d.shape[:2]
    omega = texel_solid_angle(H, W)
    lights = []
    for _ in range(rng.integers(2, 5)):
        c = _dir(np.deg2rad(rng.uniform(-5.0, 75.0)), rng.uniform(0, 2 * np.pi))
        if rng.random() < 0.5:
            mask = _disc(d, c, np.deg2rad(rng.uniform(5.0, 20.0)), texel)
        else:  # rectangle in the light's tangent frame (a softbox)
            t = np.cross(c, [0.0, 1.0, 0.0])
            t /= np.linalg.norm(t)
            b = np.cross(t, c)
            a, bb = np.deg2rad(rng.uniform(5, 25)), np.deg2rad(rng.uniform(5, 25))
            x, y, z = d @ t, d @ b, d @ c
            with np.errstate(divide="ignore", invalid="ignore"):
                ax, ay = np.arctan2(x, z), np.arctan2(y, z)
            mask = np.clip((a - np.abs(ax)) / texel + 0.5, 0, 1) * np.clip((bb - np.abs(ay)) / texel + 0.5, 0, 1)
            mask = mask * (z > 0)
        power = rng.uniform(0.3, 1.0)  # share of the irradiance of this light (relative)
        solid = float(np.sum(mask * omega))
        col = _tint(rng, rng.uniform(0.0, 0.25))
        env += mask[..., None] * col * (power / max(solid, 1e-6))
        lights.append({"dir": c.tolist(), "solid_angle": solid})
    return env, {"lights": lights}


def _overcast(rng, d, texel):
    cos = np.clip(d[..., 1], 0.0, 1.0)
    lum = (1.0 + 2.0 * cos) / 3.0
    lum = lum * (1.0 + rng.uniform(0.0, 0.25) * _smooth_noise(rng, d))
    col = _tint(rng, rng.uniform(0.0, 0.08))
    sky = lum[..., None] * col
    ground = rng.uniform(0.05, 0.25) * _tint(rng, 0.15)
    below = np.clip(-d[..., 1] / 0.05, 0.0, 1.0)[..., None]
    # a faint brighter patch where the sun hides behind the clouds
    spot = _dir(np.deg2rad(rng.uniform(20, 70)), rng.uniform(0, 2 * np.pi))
    glow = rng.uniform(0.0, 2.0) * np.exp(-np.arccos(np.clip(d @ spot, -1, 1)) / 0.3)[..., None]
    return sky * (1 + glow) * (1 - below) + ground * below, {}


def _colored(rng, d, texel):
    c1, c2 = _tint(rng, rng.uniform(0.4, 0.9)), _tint(rng, rng.uniform(0.4, 0.9))
    t = (0.5 + 0.5 * np.clip(d[..., 1] + 0.3 * _smooth_noise(rng, d, 4, 2.0), -1, 1))[..., None]
    env = 0.2 * (c1 * t + c2 * (1 - t))
    H, W = d.shape[:2]
    omega = texel_solid_angle(H, W)
    for _ in range(rng.integers(1, 3)):
        c = _dir(np.deg2rad(rng.uniform(0.0, 60.0)), rng.uniform(0, 2 * np.pi))
        mask = _disc(d, c, np.deg2rad(rng.uniform(4.0, 15.0)), texel)
        env += mask[..., None] * _tint(rng, rng.uniform(0.3, 0.9)) * (rng.uniform(1.0, 4.0) / max(float(np.sum(mask * omega)), 1e-6))
    return env, {}


_MAKERS = {"sky": _sky, "studio": _studio, "overcast": _overcast, "colored": _colored}


def make_env(rng: np.random.Generator, height: int = 128, kind: str | None = None,
             exposure: float | None = None) -> tuple[np.ndarray, dict]:
    """A procedural HDR env map ``[height, 2·height, 3]`` float32 and a dict describing it.

    ``kind``: one of :data:`ENV_KINDS` (drawn if None; sky most often).
    ``exposure``: the upper-hemisphere horizontal irradiance divided by π — the radiance a
    white Lambertian floor would have (drawn log-uniformly if None; dim for 'colored').
    """
    if kind is None:
        kind = str(rng.choice(ENV_KINDS, p=[0.4, 0.25, 0.2, 0.15]))
    if kind not in _MAKERS:
        raise ValueError(f"unknown env kind '{kind}' (choose from {', '.join(ENV_KINDS)})")
    W = 2 * height
    d = equirect_directions(height, W)
    env, info = _MAKERS[kind](rng, d, np.pi / height)
    env = np.maximum(env, 0.0)
    if exposure is None:
        lo, hi = (0.08, 0.6) if kind == "colored" else (0.4, 3.0)
        exposure = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    env = env * (exposure * np.pi / horizontal_irradiance(env))
    info = {"kind": kind, "exposure": exposure, "max_to_median": float(env.max() / max(np.median(env), 1e-12)), **info}
    return env.astype(np.float32), info


def patch_env(height: int, direction, radius_deg: float = 12.0, radiance: float = 50.0) -> np.ndarray:
    """A black map with one bright disc around ``direction`` (for convention tests)."""
    d = equirect_directions(height, 2 * height)
    c = np.asarray(direction, dtype=np.float64)
    c = c / np.linalg.norm(c)
    mask = _disc(d, c, np.deg2rad(radius_deg), np.pi / height)
    return (mask[..., None] * np.full(3, radiance)).astype(np.float32)
