"""Camera geometry, one definition (OpenGL cameras: x right, y up, looking down −Z; DESIGN §3.2).

Pixel-centre rays in camera space, rays in world space with unit forward component (so that a
view-space depth Z gives the surface point ``o + Z·d``), used by the classic renderer, the
inverse network's ray input and the surface-class masks of synthetic clips.
"""
from __future__ import annotations

import numpy as np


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
