"""Relight controls (issue 13 part 3): env-map rotation, turntable spin, exposure, LDR panoramas.

``--rotate AZ[,EL]`` (degrees), ``--spin DEG_PER_FRAME`` and ``--env-exposure EV`` of
``render`` / ``relight`` / ``edit``. The user rotation of frame ``f`` is

    R_user(f) = R_y(f · spin) · R_h(f)(EL) · R_y(AZ)

(right-handed rotations: first AZ about world up +Y, then EL about the camera's horizontal
axis — frame f's camera +X in world coordinates, so +X for the identity camera of footage
— then the turntable about +Y), and it composes with the clip's own rotation in world space:

    env_to_world[f] = R_user(f) · clip_env_to_world[f]

so a texel of world direction d shows E(env_to_world[f]⁻¹ d) (runtime/encodings.py
``resample_env``). Positive AZ turns the map counter-clockwise seen from above (the light
that was behind the subject, at −Z, moves to −X, the camera's left); positive EL tips the
part of the map the camera looks at (−Z) upward. ``--spin 45`` over 9 frames: frame 8 is
a full turn, the same light as frame 0.

Env maps: ``.exr`` and ``.hdr`` are read as linear HDR (runtime/formats.py ``read_env``).
An LDR panorama (``.png``, ``.jpg``, ``.jpeg``, ``.tif``, ``.tiff`` with 8/16-bit values) is
accepted with a warning: decoded from sRGB (colour-science, runtime/encodings.py
``srgb_decode``), then the inverse of the Reinhard tone curve, x = y / (1 − y), with y capped
at 1 − 1/64 (so a clipped white becomes 63, not infinity). It cannot recover the true
intensity of the sun or lamps; an HDR map is always better. ``--env-exposure EV`` multiplies
the map by 2^EV (after the inverse tone curve for an LDR map).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from diffren.runtime.encodings import rotation_y
from diffren.runtime.errors import ClipError, OptionsError

#: LDR panorama suffixes accepted with a warning (HDR: .exr, .hdr).
LDR_ENV_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
#: HDR env-map suffixes (runtime/io/formats.py ``read_env``).
HDR_ENV_SUFFIXES = (".exr", ".hdr")
#: Largest rotation accepted, degrees (``--rotate`` azimuth and elevation, ``--spin`` per frame): a
#: turn either way; beyond it a value is a typo, and far beyond it float precision is gone.
MAX_DEGREES = 360.0
#: Largest tone-mapped value the inverse Reinhard curve takes: y ≤ 1 − 1/64 → x ≤ 63.
LDR_Y_MAX = 1.0 - 1.0 / 64.0


def parse_rotate(s: str) -> tuple[float, float]:
    """``"AZ"`` or ``"AZ,EL"`` (degrees) → (az, el); ValueError with a clear message."""
    parts = [p.strip() for p in str(s).split(",")]
    if len(parts) not in (1, 2) or not all(parts):
        raise ValueError(f"expected AZ or AZ,EL in degrees, got '{s}'")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"expected AZ or AZ,EL in degrees, got '{s}'") from None
    if not all(math.isfinite(v) and abs(v) <= MAX_DEGREES for v in vals):
        raise ValueError(f"expected angles in [-{MAX_DEGREES:g}, {MAX_DEGREES:g}] degrees, got '{s}'")
    return vals[0], (vals[1] if len(vals) == 2 else 0.0)


def check_spin(deg: float) -> float:
    """``--spin`` degrees per frame, finite and within a turn either way; ValueError with a clear message."""
    v = float(deg)
    if not math.isfinite(v) or abs(v) > MAX_DEGREES:
        raise ValueError(f"expected degrees per frame in [-{MAX_DEGREES:g}, {MAX_DEGREES:g}], got '{deg}'")
    return v


def axis_rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Right-handed rotation by ``angle_rad`` about the unit ``axis`` (Rodrigues)."""
    a = np.asarray(axis, np.float64)
    a = a / max(float(np.linalg.norm(a)), 1e-12)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1.0 - math.cos(angle_rad)) * (K @ K)


def user_rotations(frames: int, cam_to_world: np.ndarray | None = None, rotate: tuple[float, float] = (0.0, 0.0),
                   spin: float = 0.0) -> np.ndarray:
    """R_user(f) for every frame, ``[F, 3, 3]`` (module docstring). ``cam_to_world``: ``[F, 4, 4]``
    (identity cameras if None); only the cameras' +X axes are used (for EL)."""
    az, el = rotate
    cams = np.repeat(np.eye(4)[None], frames, 0) if cam_to_world is None else np.asarray(cam_to_world, np.float64)
    R_az = rotation_y(math.radians(az))
    out = np.empty((frames, 3, 3))
    for f in range(frames):
        R = R_az
        if el:
            R = axis_rotation(cams[f, :3, 0], math.radians(el)) @ R
        if spin:
            R = rotation_y(math.radians(spin * f)) @ R
        out[f] = R
    return out


def compose_env_to_world(clip_env_to_world, frames: int, cam_to_world=None, rotate=None, spin: float | None = None):
    """The clip's env_to_world with the user rotation applied in world space, ``[F, 3, 3]``;
    the clip's own value unchanged (possibly None) when no rotation is asked for."""
    rotate = tuple(rotate) if rotate is not None else (0.0, 0.0)
    spin = float(spin or 0.0)
    if rotate == (0.0, 0.0) and spin == 0.0:
        return clip_env_to_world
    base = np.repeat(np.eye(3)[None], frames, 0) if clip_env_to_world is None else np.asarray(clip_env_to_world, np.float64)
    if base.shape == (3, 3):
        base = np.repeat(base[None], frames, 0)
    return np.einsum("fij,fjk->fik", user_rotations(frames, cam_to_world, rotate, spin), base)


def ldr_to_hdr(y: np.ndarray) -> np.ndarray:
    """An LDR panorama, already decoded from sRGB to linear [0, 1], → HDR by the inverse
    Reinhard curve x = y / (1 − y), y capped at :data:`LDR_Y_MAX`."""
    y = np.clip(np.asarray(y, np.float32), 0.0, LDR_Y_MAX)
    return (y / (1.0 - y)).astype(np.float32)


def read_ldr_env(path: Path) -> np.ndarray:
    """An 8/16-bit panorama → linear HDR ``[H, W, 3]`` (sRGB decode, inverse Reinhard)."""
    import cv2

    from diffren.runtime.encodings import srgb_decode

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ClipError(f"{path}: not a readable image")
    if img.dtype == np.uint8:
        y = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        y = img.astype(np.float32) / 65535.0
    else:
        raise ClipError(f"{path}: an LDR env map must hold 8- or 16-bit values, not {img.dtype}; "
                        f"give a linear HDR map as .exr or .hdr")
    if y.ndim == 2:
        y = np.repeat(y[..., None], 3, -1)
    elif y.shape[-1] in (1, 2):
        y = np.repeat(y[..., :1], 3, -1)
    else:
        y = y[..., 2::-1]  # BGR(A) → RGB, alpha dropped
    if y.shape[0] < 2 or y.shape[1] < 2:
        raise ClipError(f"{path}: env map of size {y.shape[1]}x{y.shape[0]} is too small")
    return ldr_to_hdr(srgb_decode(np.ascontiguousarray(y)))


def read_env_any(path, warn=None, exposure_ev: float = 0.0) -> np.ndarray:
    """An env map from ``.exr`` / ``.hdr`` (HDR) or an LDR panorama (``warn(message)`` is
    called once), times 2^``exposure_ev``."""
    from diffren.runtime.io.formats import read_env

    path = Path(path)
    if path.suffix.lower() not in HDR_ENV_SUFFIXES + LDR_ENV_SUFFIXES:
        raise ClipError(f"{path}: an env map must be HDR ({' or '.join(HDR_ENV_SUFFIXES)}) or an LDR panorama "
                        f"({', '.join(LDR_ENV_SUFFIXES)}, accepted with a warning), not '{path.suffix}'")
    if path.suffix.lower() in LDR_ENV_SUFFIXES:
        if not path.is_file():
            raise ClipError(f"{path}: env map not found")
        env = read_ldr_env(path)
        if warn is not None:
            warn(f"{path}: an LDR panorama, not HDR: decoded from sRGB and expanded by the inverse Reinhard "
                 f"curve y/(1-y) (capped at {1.0 / (1.0 - LDR_Y_MAX) - 1:.0f}); lights will be dimmer than in "
                 f"an HDR map")
    else:
        env = read_env(path)
    if exposure_ev:
        env = (env * np.float32(2.0 ** exposure_ev)).astype(np.float32)
        if not np.all(np.isfinite(env)):
            raise ClipError(f"{path}: --env-exposure {exposure_ev:g} overflows the env map")
    return env


@dataclass(frozen=True)
class LightOptions:
    """The light a command renders under, validated when made: ``env`` (an env map file; None: the clip's
    own), ``rotate`` (azimuth, elevation in degrees), ``spin`` (degrees per frame), ``exposure`` (EV)."""

    env: Path | None = None
    rotate: tuple | None = None
    spin: float | None = None
    exposure: float = 0.0

    def __post_init__(self):
        try:
            if self.rotate is not None:
                parse_rotate(",".join(str(v) for v in self.rotate))
            if self.spin is not None:
                check_spin(self.spin)
        except ValueError as e:
            raise OptionsError(f"env-map rotation: {e}") from None
        if not math.isfinite(self.exposure) or abs(self.exposure) > 64:
            raise OptionsError(f"env exposure must be a number of stops in [-64, 64], got {self.exposure}")

    def read(self, path=None, say=None, exposed: bool = True) -> np.ndarray:
        """The env map at ``path`` (default ``env``; an LDR one with a warning to ``say(line)``), times
        2^``exposure`` where ``exposed``; what C libraries print meanwhile is muted."""
        from diffren.runtime.io.formats import c_output_muted

        warnings: list[str] = []
        with c_output_muted():  # the warning is said once the C libraries are done
            env = read_env_any(self.env if path is None else path, warn=warnings.append,
                               exposure_ev=(self.exposure or 0.0) if exposed else 0.0)
        for w in warnings:
            if say is not None:
                say(f"warning: {w}")
        return env

    def expose(self, env: np.ndarray | None) -> np.ndarray | None:
        """A clip's own env map times 2^``exposure``."""
        ev = self.exposure or 0.0
        return env if not ev or env is None else (env * np.float32(2.0 ** ev)).astype(np.float32)

    def env_to_world(self, clip) -> np.ndarray | None:
        """The clip's env_to_world with ``rotate`` / ``spin`` composed in world space."""
        cams = np.stack([np.asarray(c.cam_to_world, np.float64) for c in clip.cameras])
        return compose_env_to_world(clip.env_to_world, clip.frames, cams, self.rotate, self.spin)

    def record(self) -> dict:
        """``rotate`` / ``spin`` / ``exposure`` as given, for clip.json (``env_controls``; nothing if none)."""
        rec = {}
        if self.rotate is not None:
            rec["rotate_deg"] = {"azimuth": self.rotate[0], "elevation": self.rotate[1]}
        if self.spin:
            rec["spin_deg_per_frame"] = self.spin
        if self.exposure:
            rec["env_exposure_ev"] = self.exposure
        return {"env_controls": rec} if rec else {}


__all__ = ("HDR_ENV_SUFFIXES", "LDR_ENV_SUFFIXES", "LDR_Y_MAX", "MAX_DEGREES", "LightOptions", "axis_rotation",
           "check_spin", "compose_env_to_world", "ldr_to_hdr", "parse_rotate", "read_env_any", "read_ldr_env",
           "user_rotations")
