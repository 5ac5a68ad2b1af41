"""Camera geometry, one definition (OpenGL cameras: x right, y up, looking down −Z; DESIGN §3.2).

Pixel-centre rays in camera space, rays in world space with unit forward component (so that a
view-space depth Z gives the surface point ``o + Z·d``), used by the classic renderer, the
inverse network's ray input and the surface-class masks of synthetic clips.
"""
from __future__ import annotations

import numpy as np

from diffren.runtime.errors import DiffrenError
from diffren.runtime.io.formats import Camera


def camera_plane_rays(height: int, width: int, fov_y_deg: float) -> np.ndarray:
    """Camera-space ray directions of pixel centres with z = −1, ``[H, W, 3]`` (not unit length):
    a view-space depth Z puts the surface point at ``Z·d``."""
    t = np.tan(np.radians(fov_y_deg) / 2.0)
    aspect = width / height
    x = ((np.arange(width) + 0.5) / width * 2.0 - 1.0) * t * aspect
    y = (1.0 - (np.arange(height) + 0.5) / height * 2.0) * t
    return np.stack(np.broadcast_arrays(x[None, :], y[:, None], -np.ones((height, width))), axis=-1)


def camera_rays(height: int, width: int, fov_y_deg: float) -> np.ndarray:
    """OpenGL camera-space unit ray directions of pixel centres, ``[H, W, 3]`` (looks down −Z)."""
    d = camera_plane_rays(height, width, fov_y_deg)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def camera_rays_world(camera, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(origin ``[3]``, world-space rays ``[H, W, 3]`` with unit forward component) of a
    :class:`runtime.formats.Camera`: the surface at view-space depth Z is ``origin + Z·rays``."""
    C = np.asarray(camera.cam_to_world, np.float64)
    return C[:3, 3], camera_plane_rays(height, width, camera.fov_y_deg) @ C[:3, :3].T


def project(camera, H: int, W: int, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points ``[..., 3]`` → (x, y) pixel positions in ``camera`` and their view-space depth."""
    C = np.asarray(camera.cam_to_world, np.float64)
    q = (p - C[:3, 3]) @ C[:3, :3]  # camera coordinates
    Z = -q[..., 2]
    t = np.tan(np.radians(camera.fov_y_deg) / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = q[..., 0] / Z / (t * W / H)
        v = q[..., 1] / Z / t
    return (u + 1.0) / 2.0 * W - 0.5, (1.0 - v) / 2.0 * H - 0.5, Z


def camera_matrices(cameras, F: int) -> np.ndarray:
    """Cameras (list of :class:`Camera` or ``[F, 4, 4]`` / one ``[4, 4]``) → ``[F, 4, 4]``."""
    if cameras is None:
        return np.repeat(np.eye(4)[None], F, axis=0)
    if isinstance(cameras, np.ndarray):
        m = cameras.astype(np.float64)
    else:
        m = np.stack([np.asarray(c.cam_to_world if isinstance(c, Camera) else c, np.float64) for c in cameras])
    if m.shape == (4, 4):
        m = np.repeat(m[None], F, axis=0)
    if m.shape != (F, 4, 4):
        raise DiffrenError(f"cameras: need {F} 4x4 cam_to_world matrices, got shape {m.shape}")
    return m


def env_rotations(env_to_world, F: int) -> np.ndarray:
    """``env_to_world`` (None, one 3×3 or ``[F, 3, 3]``) → ``[F, 3, 3]``."""
    if env_to_world is None:
        return np.repeat(np.eye(3)[None], F, axis=0)
    r = np.asarray(env_to_world, np.float64)
    if r.shape == (3, 3):
        r = np.repeat(r[None], F, axis=0)
    if r.shape != (F, 3, 3):
        raise DiffrenError(f"env_to_world: need {F} 3x3 rotations, got shape {r.shape}")
    return r


#: Vertical field of view assumed for hints when cameras come as bare matrices (DESIGN §3.1 default).
DEFAULT_FOV_Y_DEG = 40.0


def camera_fovs(cameras, F: int) -> np.ndarray:
    """Per-frame vertical field of view: from :class:`Camera` objects, else :data:`DEFAULT_FOV_Y_DEG`."""
    if cameras is not None and not isinstance(cameras, np.ndarray) and len(cameras) == F \
            and all(isinstance(c, Camera) for c in cameras):
        return np.asarray([float(c.fov_y_deg) for c in cameras])
    return np.full(F, DEFAULT_FOV_Y_DEG)


def camera_rotations(cameras, frames: int) -> np.ndarray | None:
    """``[F, 3, 3]`` camera-to-world rotations of ``cameras`` (list of runtime.formats.Camera or
    ``[F, 4, 4]``), or None where they are not given for every frame."""

    if cameras is None:
        return None
    n = np.asarray(cameras).reshape(-1, 4, 4).shape[0] if isinstance(cameras, np.ndarray) else len(cameras)
    return camera_matrices(cameras, frames)[:, :3, :3] if n == frames else None


def cameras_have_baseline(cameras) -> bool:
    """True when ``cameras`` (list of runtime.formats.Camera) are more than one and not all at the first one's
    centre: what triangulation needs (a pure rotation turns without a baseline)."""
    if cameras is None or len(cameras) < 2:
        return False
    c = np.stack([np.asarray(cam.cam_to_world, np.float64)[:3, 3] for cam in cameras])
    return not np.allclose(c, c[0], atol=1e-9)


def cameras_static(cameras, atol: float = 1e-6) -> bool:
    """True when ``cameras`` (list of runtime.formats.Camera, or ``[F, 4, 4]``) are known, more than
    one, and identical (pose and field of view)."""

    if cameras is None:
        return False
    n = np.asarray(cameras).reshape(-1, 4, 4).shape[0] if isinstance(cameras, np.ndarray) else len(cameras)
    if n < 2:
        return False
    m, fov = camera_matrices(cameras, n), camera_fovs(cameras, n)
    return bool(np.allclose(m, m[0], atol=atol) and np.allclose(fov, fov[0], atol=atol))
