"""Procedural HDR environment maps (equirect, DESIGN §3.3), numpy float32 ``[H, 2H, 3]``.

Five families drawn at random (and one on request), each a pure function of a numpy Generator:

* ``sky``      — Preetham et al. 1999 analytic daylight (Perez distribution, turbidity 2–8)
                 plus a sun disc whose horizontal irradiance is 1–12× the sky's (hard suns 20–100×); 30 % are
                 'hard' suns in a single texel (sun radiance ~1e5× the median sky);
                 the ground below the horizon is albedo × total irradiance / π;
* ``studio``   — dim backdrop and 2–4 bright area lights (discs / rectangles);
* ``overcast`` — CIE standard overcast sky, L(θ) ∝ (1 + 2 cos θ)/3 (Moon & Spencer 1942),
                 grey-ish, soft, with a faint glow where the sun hides;
* ``indoor``   — the inside of a box room seen from its centre: tinted walls, darker floor,
                 ceiling lamps (panels or discs) and windows (bright, sky-tinted);
* ``colored``  — dim, saturated gradients plus one or two coloured lights;
* ``lowsun``   — only on request: a hard sun 4–20° above the horizon (a ``sky`` variant).

Every map is normalised by its measured upper-hemisphere irradiance (so exposure is a
drawn number, not an accident of the recipe): log-uniform in [0.4, 3] (colored: [0.08,
0.6]), and 7 % of maps are near-black (exposure 0.002–0.03). Texel directions come from
:func:`runtime.encodings.equirect_directions`, the one convention the project has.
(Mitsuba 3.9's ``sunsky`` emitter — Hosek–Wilkie 2012 — loads and evaluates in
``llvm_ad_rgb``; it is not used so that maps stay a pure numpy function of the seed.)
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.encodings import equirect_directions

ENV_KINDS: tuple[str, ...] = ("sky", "studio", "overcast", "indoor", "colored")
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


# Preetham, Shirley, Smits 1999, "A Practical Analytic Model for Daylight" (SIGGRAPH),
# Appendix: Perez distribution coefficients of Y, x, y as linear functions of turbidity T,
# zenith luminance and chromaticities (the same numbers as the old Mitsuba 0.6
# ``src/luminaires/sky.cpp``).
_PEREZ = {  # (slope, offset) per coefficient A..E: coeff = slope·T + offset
    "Y": [(0.1787, -1.4630), (-0.3554, 0.4275), (-0.0227, 5.3251), (0.1206, -2.5771), (-0.0670, 0.3703)],
    "x": [(-0.0193, -0.2592), (-0.0665, 0.0008), (-0.0004, 0.2125), (-0.0641, -0.8989), (-0.0033, 0.0452)],
    "y": [(-0.0167, -0.2608), (-0.0950, 0.0092), (-0.0079, 0.2102), (-0.0441, -1.6537), (-0.0109, 0.0529)],
}
_ZENITH_X = np.array([[0.00166, -0.00375, 0.00209, 0.0], [-0.02903, 0.06377, -0.03202, 0.00394],
                      [0.11693, -0.21196, 0.06052, 0.25886]])
_ZENITH_Y = np.array([[0.00275, -0.00610, 0.00317, 0.0], [-0.04214, 0.08970, -0.04153, 0.00516],
                      [0.15346, -0.26756, 0.06670, 0.26688]])
_XYZ_TO_SRGB = np.array([[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560],
                         [0.0556434, -0.2040259, 1.0572252]])


def _perez(theta, gamma, c):
    A, B, C, D, E = c
    return (1.0 + A * np.exp(B / np.maximum(np.cos(theta), 1e-3))) * (1.0 + C * np.exp(D * gamma) + E * np.cos(gamma) ** 2)


def preetham_sky(d: np.ndarray, sun: np.ndarray, turbidity: float) -> np.ndarray:
    """Preetham sky radiance (linear sRGB, relative units) in directions ``d [..., 3]`` (+Y up)
    for a sun in unit direction ``sun``; directions below the horizon get the horizon's value.

    Y(θ, γ) = Y_z · F(θ, γ) / F(0, θ_s) and likewise x, y, with the Perez function
    F(θ, γ) = (1 + A e^{B / cos θ})(1 + C e^{D γ} + E cos² γ); Y_z = (4.0453 T − 4.9710) tan χ
    − 0.2155 T + 2.4192, χ = (4/9 − T/120)(π − 2θ_s); x_z, y_z = [T² T 1] M [θ_s³ θ_s² θ_s 1]ᵀ.
    """
    T = float(turbidity)
    theta_s = float(np.arccos(np.clip(sun[1], -1.0, 1.0)))
    cos_t = np.clip(d[..., 1], 0.0, 1.0)
    theta = np.arccos(cos_t)
    gamma = np.arccos(np.clip(d @ (sun / np.linalg.norm(sun)), -1.0, 1.0))
    coef = {k: [s * T + o for s, o in v] for k, v in _PEREZ.items()}
    chi = (4.0 / 9.0 - T / 120.0) * (np.pi - 2.0 * theta_s)
    Yz = (4.0453 * T - 4.9710) * np.tan(chi) - 0.2155 * T + 2.4192
    tv, sv = np.array([T * T, T, 1.0]), np.array([theta_s ** 3, theta_s ** 2, theta_s, 1.0])
    xz, yz = tv @ _ZENITH_X @ sv, tv @ _ZENITH_Y @ sv
    Y = Yz * _perez(theta, gamma, coef["Y"]) / _perez(0.0, theta_s, coef["Y"])
    x = xz * _perez(theta, gamma, coef["x"]) / _perez(0.0, theta_s, coef["x"])
    y = yz * _perez(theta, gamma, coef["y"]) / _perez(0.0, theta_s, coef["y"])
    XYZ = np.stack([x / y * Y, Y, (1.0 - x - y) / y * Y], -1)
    return np.maximum(XYZ @ _XYZ_TO_SRGB.T, 0.0)


def _sky(rng, d, texel, elevation=(3.0, 75.0), hard_p=0.3):
    """Preetham sky + sun disc at ``elevation`` degrees. The sun's radiance is set by the ratio of its
    horizontal irradiance to the sky's (1–12; 20–100 for 'hard' suns — a share ``hard_p`` — which fill a
    single texel: that puts the sun at 1e4–1e6× the median sky radiance); ground = albedo × (sky + sun
    irradiance)/π."""
    sun_elev = np.deg2rad(rng.uniform(*elevation))
    sun = _dir(sun_elev, rng.uniform(0, 2 * np.pi))
    turbidity = rng.uniform(2.0, 8.0)
    sky = preetham_sky(d, sun, turbidity)
    H, W = d.shape[:2]
    omega = texel_solid_angle(H, W)
    hard = rng.random() < hard_p
    radius = np.deg2rad(rng.uniform(1.0, 3.0))
    ratio = float(np.exp(rng.uniform(np.log(20.0), np.log(100.0)))) if hard else rng.uniform(1.0, 12.0)
    warm = np.clip(1.0 - sun_elev / np.deg2rad(35.0), 0.0, 1.0)  # redder sun near the horizon
    sun_col = np.array([1.0, 1.0 - 0.35 * warm, 1.0 - 0.7 * warm]) * np.array([1.0, 0.97, 0.92])
    sun_col = sun_col / (sun_col @ _LUMA)
    if hard:  # the whole sun in the one texel its direction falls in (the texel is ~1.4° at H = 128)
        from diffren.runtime.encodings import direction_to_uv

        u, v = direction_to_uv(sun[None])
        mask = np.zeros(d.shape[:2])
        mask[min(int(float(v[0]) * H), H - 1), min(int(float(u[0]) * W), W - 1)] = 1.0
        radius = float(np.sqrt(texel_solid_angle(H, W).max() / np.pi))
    else:
        mask = _disc(d, sun, radius, texel)
    up = d[..., 1] > 0
    env = np.where(up[..., None], sky, 0.0)
    e_sky = horizontal_irradiance(env)
    e_unit = float(np.sum(mask * np.maximum(d[..., 1], 0) * omega))
    sun_rad = ratio * e_sky / max(e_unit, 1e-12)
    albedo = rng.uniform(0.05, 0.35) * np.array([1.0, 0.9, 0.75]) * rng.uniform(0.7, 1.2, 3)
    ground = albedo * (1.0 + ratio) * e_sky / np.pi
    below = np.clip(-d[..., 1] / 0.03, 0.0, 1.0)[..., None]  # soft horizon
    env = sky * (1 - below) + ground * below + mask[..., None] * sun_col * sun_rad
    return env, {"model": "preetham", "turbidity": float(turbidity), "sun_dir": sun.tolist(),
                 "sun_to_sky": float(ratio), "hard_sun": bool(hard), "sun_radius_deg": float(np.rad2deg(radius))}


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


def _indoor(rng, d, texel):
    """A box room [−w, w] × [−h0, h1] × [−l, l] seen from the origin (the objects' spot)."""
    half = np.array([rng.uniform(2.0, 6.0), 1.0, rng.uniform(2.0, 6.0)])
    lo, hi = np.array([-half[0], -rng.uniform(0.5, 1.5), -half[2]]), np.array([half[0], rng.uniform(1.5, 3.5), half[2]])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axes = np.where(d > 0, hi / d, np.where(d < 0, lo / d, np.inf))
    axis = np.argmin(t_axes, axis=-1)
    t = np.take_along_axis(t_axes, axis[..., None], -1)
    p = d * t  # hit point on the room's box
    wall_col = _tint(rng, rng.uniform(0.0, 0.35)) * rng.uniform(0.15, 0.5)
    floor_col = _tint(rng, rng.uniform(0.0, 0.5)) * rng.uniform(0.05, 0.25)
    ceil_col = _tint(rng, rng.uniform(0.0, 0.1)) * rng.uniform(0.2, 0.6)
    h = np.clip((p[..., 1] - lo[1]) / (hi[1] - lo[1]), 0.0, 1.0)[..., None]
    env = wall_col * (0.6 + 0.4 * h) * (1.0 + 0.1 * _smooth_noise(rng, d)[..., None])
    is_floor = (axis == 1) & (d[..., 1] < 0)
    is_ceil = (axis == 1) & (d[..., 1] > 0)
    env = np.where(is_floor[..., None], floor_col, env)
    env = np.where(is_ceil[..., None], ceil_col, env)
    lights = []
    lamp_col = _tint(rng, rng.uniform(0.0, 0.25))
    for _ in range(int(rng.integers(1, 4))):  # ceiling lamps
        c = np.array([rng.uniform(lo[0], hi[0]) * 0.7, hi[1], rng.uniform(lo[2], hi[2]) * 0.7])
        sx, sz = rng.uniform(0.15, 0.6, 2)
        inside = is_ceil & (np.abs(p[..., 0] - c[0]) < sx) & (np.abs(p[..., 2] - c[2]) < sz)
        env = np.where(inside[..., None], lamp_col * rng.uniform(15.0, 60.0), env)
        lights.append({"type": "lamp", "pos": c.tolist()})
    win_col = _tint(rng, rng.uniform(0.0, 0.3))
    for _ in range(int(rng.integers(0, 3))):  # windows on the side walls (daylight)
        ax = int(rng.choice([0, 2]))
        side = hi if rng.random() < 0.5 else lo
        on = (axis == ax) & (np.sign(d[..., ax]) == np.sign(side[ax]))
        other = 2 - ax
        cu, cy = rng.uniform(lo[other], hi[other]) * 0.6, rng.uniform(0.3, 0.7) * (hi[1] - lo[1]) + lo[1]
        wu, wy = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.8)
        inside = on & (np.abs(p[..., other] - cu) < wu) & (np.abs(p[..., 1] - cy) < wy)
        env = np.where(inside[..., None], win_col * rng.uniform(5.0, 40.0), env)
        lights.append({"type": "window", "axis": ax})
    return env, {"lights": lights}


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


def _lowsun(rng, d, texel):
    """A low, hard sun (4–20° above the horizon, one texel, 20–100× the sky's horizontal irradiance): long
    hard shadows with sky-lit interiors, the case screen-space visibility gets wrong most easily. Drawn
    only when asked for (``diffren synth --env-kind lowsun``), never by the random mix."""
    return _sky(rng, d, texel, elevation=(4.0, 20.0), hard_p=1.0)


_MAKERS = {"sky": _sky, "studio": _studio, "overcast": _overcast, "indoor": _indoor, "colored": _colored,
           "lowsun": _lowsun}
#: Every family ``make_env(kind=…)`` accepts (ENV_KINDS, the random mix, plus the ones drawn only on request).
ENV_KIND_CHOICES: tuple[str, ...] = tuple(_MAKERS)


def make_env(rng: np.random.Generator, height: int = 128, kind: str | None = None,
             exposure: float | None = None) -> tuple[np.ndarray, dict]:
    """A procedural HDR env map ``[height, 2·height, 3]`` float32 and a dict describing it.

    ``kind``: one of :data:`ENV_KINDS` (drawn if None; sky most often).
    ``exposure``: the upper-hemisphere horizontal irradiance divided by π — the radiance a
    white Lambertian floor would have (drawn log-uniformly if None; dim for 'colored').
    """
    if kind is None:
        kind = str(rng.choice(ENV_KINDS, p=[0.35, 0.2, 0.15, 0.15, 0.15]))
    if kind not in _MAKERS:
        raise ValueError(f"unknown env kind '{kind}' (choose from {', '.join(ENV_KIND_CHOICES)})")
    W = 2 * height
    d = equirect_directions(height, W)
    env, info = _MAKERS[kind](rng, d, np.pi / height)
    env = np.maximum(env, 0.0)
    dim = False
    if exposure is None:
        lo, hi = (0.08, 0.6) if kind == "colored" else (0.4, 3.0)
        if rng.random() < 0.07:  # near-black maps (night, an unlit room)
            lo, hi, dim = 0.002, 0.03, True
        exposure = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    env = env * (exposure * np.pi / horizontal_irradiance(env))
    lum = env @ _LUMA
    info = {"kind": kind, "exposure": exposure, "dim": dim,
            "max_to_median": float(lum.max() / max(np.median(lum), 1e-12)), "peak": float(lum.max()), **info}
    return env.astype(np.float32), info


def patch_env(height: int, direction, radius_deg: float = 12.0, radiance: float = 50.0) -> np.ndarray:
    """A black map with one bright disc around ``direction`` (for convention tests)."""
    d = equirect_directions(height, 2 * height)
    c = np.asarray(direction, dtype=np.float64)
    c = c / np.linalg.norm(c)
    mask = _disc(d, c, np.deg2rad(radius_deg), np.pi / height)
    return (mask[..., None] * np.full(3, radiance)).astype(np.float32)
