"""Generator version 3 (synth/layouts.py): layouts, cameras, materials and the object masks."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.geometry import camera_rays_world
from diffren.runtime.io.formats import Camera
from diffren.synth.layouts import LAYOUTS, PLANE_TOLERANCE, clip_planes, layout_for_seed, make_scene_v3, object_mask
from diffren.synth.scene import look_at


def test_scene_is_a_pure_function_of_the_seed():
    a, b = make_scene_v3(11, "v3", frames=3), make_scene_v3(11, "v3", frames=3)
    assert a.describe() == b.describe() and a.describe()["version"] == 3
    assert np.array_equal(a.env, b.env) and all(np.array_equal(x.cam_to_world, y.cam_to_world)
                                                for x, y in zip(a.cameras, b.cameras))


def test_layout_mix_cameras_and_materials():
    """Over 120 seeds: every layout appears, floorless layouts have no floor plane, cameras above a floor
    stay above it, some look up, some are rolled by 10–25°, fields of view span 25–70°, and at least a
    quarter of the objects are metal."""
    seen, metals, objects, ups, rolls, fovs = set(), 0, 0, 0, 0, []
    for seed in range(120):
        d = make_scene_v3(seed, "v3", frames=2)
        lay = d.info["layout"]
        seen.add(lay)
        assert lay == layout_for_seed(seed, "v3")
        classes = [p["class"] for p in d.info["planes"]]
        if lay == "sky":
            assert classes == []
        if "floor" in classes and lay != "tabletop":
            assert all(c.cam_to_world[1, 3] > 0.0 for c in d.cameras)
        env_n = d.info["environment_shapes"]
        for s in d.shapes[env_n:]:
            objects += 1
            metals += s.material.metallic >= 0.5
        ups += d.info["elevation_deg"] < 0
        rolls += abs(d.info["roll_deg"]) > 10
        fovs.append(d.info["fov_y_deg"])
    assert seen == set(LAYOUTS)
    assert metals / objects >= 0.25
    assert ups > 0 and rolls > 0
    assert min(fovs) < 30 and max(fovs) > 60


def _raycast(cam: Camera, H: int, W: int, centre, radius):
    """View-space depth of a floor (y = 0) and a sphere, and the truth of which pixels see the sphere."""
    o, d = camera_rays_world(cam, H, W)
    t_floor = np.where(d[..., 1] < -1e-9, -o[1] / np.minimum(d[..., 1], -1e-9), np.inf)
    oc = o - np.asarray(centre)
    a = (d * d).sum(-1)
    b = 2 * (d @ oc)
    c = oc @ oc - radius ** 2
    disc = b * b - 4 * a * c
    t_sph = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    t = np.minimum(t_floor, t_sph)
    hit = np.isfinite(t)
    return np.where(hit, t, 0.0), hit, hit & (t_sph <= t_floor)


def test_object_mask_separates_objects_from_environment_planes():
    cam = Camera(40.0, look_at([0.0, 1.5, 4.0], [0.0, 0.5, 0.0]))
    H = W = 64
    Z, hit, sphere = _raycast(cam, H, W, [0.0, 0.6, 0.0], 0.6)
    depth = Z[None, ..., None].astype(np.float32)
    alpha = hit[None, ..., None].astype(np.float32)
    planes = clip_planes({"synth": {"planes": [{"class": "floor", "normal": [0, 1, 0], "offset": 0.0}]}})
    m = object_mask(depth, alpha, [cam], planes)[0]
    # exact except where the sphere meets the floor within the tolerance band
    o, d = camera_rays_world(cam, H, W)
    y = (o + d * Z[..., None])[..., 1]
    band = sphere & (np.abs(y) < PLANE_TOLERANCE * np.maximum(Z, 1e-6))
    assert np.array_equal(m | band, sphere) and not (m & ~sphere).any()
    assert sphere.sum() > 200 and band.sum() < 0.05 * sphere.sum()
    # version-2 clips: their one floor
    assert clip_planes({"synth": {"version": 2}}) == [{"class": "floor", "normal": [0.0, 1.0, 0.0], "offset": 0.0}]
    assert clip_planes({}) is None


@pytest.mark.parametrize("layout", ["interior", "sky"])
def test_version_3_clip_renders_with_its_planes(layout, tmp_path):
    pytest.importorskip("mitsuba")
    from diffren.runtime.io.formats import read_clip, write_clip
    from diffren.synth.render import render_clip

    clip = render_clip(make_scene_v3(5, layout, frames=2, env_height=16), res=24, spp=2, aov_spp=2, threads=1)
    write_clip(tmp_path / "c", clip)
    back = read_clip(tmp_path / "c")
    s = back.meta["synth"]
    assert s["version"] == 3 and s["layout"] == layout
    m = object_mask(back.buffers["depth"], back.buffers["alpha"], back.cameras, clip_planes(back.meta))
    cov = back.buffers["alpha"][..., 0] > 0.5
    assert m.shape == cov.shape and not (m & ~cov).any()
    if layout == "sky":  # nothing but objects
        assert np.array_equal(m, cov)
    else:
        assert (cov & ~m).any()
