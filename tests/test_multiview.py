"""Depth from the clip's own motion (runtime/stages/multiview.py) on constructed scenes with known
geometry: a textured disk floor and a sphere, ray-cast from cameras with a known baseline."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("cv2")

from diffren.runtime.geometry import camera_rays_world  # noqa: E402
from diffren.runtime.io.formats import Camera  # noqa: E402
from diffren.runtime.stages.poses import pose_errors  # noqa: E402
from diffren.runtime.stages.multiview import (MultiViewConfig, MultiViewDepth, pixel_to_ray, project,  # noqa: E402
                                              triangulate)
from diffren.synth.scene import look_at  # noqa: E402

H = W = 96


def _look(origin, target=(0.0, 0.5, 0.0)):
    return Camera(40.0, look_at(origin, target))


def _scene(cams):
    """Frames (a solid texture: view-independent radiance) and the true view-space depth (0: background)."""
    rgbs, Zs = [], []
    for cam in cams:
        o, d = camera_rays_world(cam, H, W)
        tf = np.where(d[..., 1] < -1e-9, -o[1] / np.minimum(d[..., 1], -1e-9), np.inf)
        pf = o + d * np.where(np.isfinite(tf), tf, 0)[..., None]
        tf = np.where(np.hypot(pf[..., 0], pf[..., 2]) < 3.0, tf, np.inf)
        oc = o - np.array([0.0, 0.6, 0.0])
        a, b, c = (d * d).sum(-1), 2 * (d @ oc), oc @ oc - 0.36
        disc = b * b - 4 * a * c
        ts = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        t = np.minimum(tf, ts)
        p = o + d * np.where(np.isfinite(t), t, 0)[..., None]
        tex = (0.5 + 0.25 * np.sin(7 * p[..., 0]) * np.cos(5 * p[..., 2] + 3 * p[..., 1])
               + 0.25 * np.sin(23 * p[..., 0] + 17 * p[..., 2] + 11 * p[..., 1]))
        rgbs.append(np.where(np.isfinite(t)[..., None], np.repeat(tex[..., None], 3, -1) * 0.8, 0.05))
        Zs.append(np.where(np.isfinite(t), t, 0.0))
    return np.stack(rgbs).astype(np.float32), np.stack(Zs)


def _orbit(deg_span, frames=6, radius=3.5):
    return [_look([np.sin(a) * radius, 1.6, np.cos(a) * radius]) for a in np.radians(np.linspace(-1, 1, frames) *
                                                                                        deg_span / 2)]


def test_rays_projection_and_triangulation_are_exact():
    cam_i, cam_j = _look([0.0, 1.5, 3.0]), _look([0.8, 1.4, 2.8])
    rng = np.random.default_rng(0)
    p = rng.uniform([-0.5, 0.0, -0.5], [0.5, 1.0, 0.5], (50, 3))
    xi, yi, zi = project(cam_i, H, W, p)
    xj, yj, _ = project(cam_j, H, W, p)
    d_i, d_j = pixel_to_ray(cam_i, H, W, xi, yi), pixel_to_ray(cam_j, H, W, xj, yj)
    o_i, o_j = cam_i.cam_to_world[:3, 3], cam_j.cam_to_world[:3, 3]
    s, _ = triangulate(o_i, d_i, o_j, d_j)
    np.testing.assert_allclose(s, zi, rtol=1e-9)  # the ray parameter is the view-space depth
    np.testing.assert_allclose(o_i + d_i * s[:, None], p, atol=1e-9)
    # pixel centres: the ray through index (x, y) is camera_rays_world's
    _, grid = camera_rays_world(cam_i, H, W)
    np.testing.assert_allclose(pixel_to_ray(cam_i, H, W, np.array([7.0]), np.array([11.0]))[0], grid[11, 7], atol=1e-12)


@pytest.mark.parametrize("method", ["sweep", "flow"])
def test_triangulated_depth_matches_the_truth_within_the_correspondence_bound(method):
    """Mean abs-rel on confident pixels ≤ δ / (f·θ): δ = 0.5 px of correspondence error (DIS at 2×; the
    sweep's planes are finer), f the focal length in pixels, θ the baseline angle of the nearest neighbour
    frame (stereo's δZ/Z ≈ δ·Z/(f·b))."""
    span, frames = 30.0, 6
    cams = _orbit(span, frames)
    rgb, Z = _scene(cams)
    hint, rec = MultiViewDepth(MultiViewConfig(method=method, consistent_views=0))(rgb, cams)  # the fusion alone
    assert hint is not None and rec["hint"]
    cov = Z > 0
    conf = (hint.confidence >= 0.5) & cov
    assert conf.sum() >= 0.4 * cov.sum()
    rel = np.abs(hint.depth - Z) / np.maximum(Z, 1e-9)
    f = H / (2 * np.tan(np.radians(40.0) / 2))
    theta = np.radians(span / (frames - 1))  # neighbours: at least one step of the orbit apart
    bound = 0.5 / (f * theta)
    assert rel[conf].mean() <= bound, (rel[conf].mean(), bound)
    assert np.median(rel[cov]) <= bound  # filled pixels included
    assert ((hint.confidence >= 0) & (hint.confidence <= 1)).all()
    logz, c = hint.network_hint()
    for k in range(frames):
        assert abs(float(np.median(logz[k][c[k] > 0.5]))) < 0.2


@pytest.mark.parametrize("method", ["sweep", "flow"])
def test_the_hint_does_not_depend_on_the_exposure(method):
    """The stage meters the clip itself: a clip 100× darker (as dim as some rendered clips, where DIS saw
    no texture in the tone-mapped frames as they came) or 8× brighter gives the same hint; the scale is a
    power of two, so the metered frames are the same floats."""
    cams = _orbit(30.0, 6)
    rgb, Z = _scene(cams)
    ref, _ = MultiViewDepth(MultiViewConfig(method=method))(rgb, cams)
    for k in (2.0 ** -7, 8.0):
        h, _ = MultiViewDepth(MultiViewConfig(method=method))(rgb * np.float32(k), cams)
        np.testing.assert_array_equal(h.depth, ref.depth)
        np.testing.assert_array_equal(h.confidence, ref.confidence)
    assert (ref.confidence[Z > 0] >= 0.5).mean() >= 0.25  # a quarter of the surface: the equality compares a real hint


@pytest.mark.parametrize("chain", [False, True])
def test_each_pair_of_frames_costs_one_flow_each_way(monkeypatch, chain):
    """The stage computes a pair's DIS flow once for both frames' estimates (ClipFlows): without ``chain``
    2 flows per pair of frames within reach, with it 2 per neighbouring pair, 2(F − 1), whatever the
    partners; and the composed flows give the same depth within the correspondence bound above."""
    import diffren.runtime.stages.multiview as mv

    span, frames = 30.0, 6
    cams = _orbit(span, frames)
    rgb, Z = _scene(cams)
    calls = []
    real = mv._flow
    monkeypatch.setattr(mv, "_flow", lambda a, b, up, dis=None: calls.append((a.sum(), b.sum())) or real(a, b, up, dis))
    cfg = MultiViewConfig(neighbours=3, chain=chain, consistent_views=0)  # the fusion alone
    hint, _ = MultiViewDepth(cfg)(rgb, cams)
    pairs = sum(1 for i in range(frames) for j in range(i + 1, frames) if j - i <= cfg.neighbours)
    assert len(calls) == (2 * (frames - 1) if chain else 2 * pairs)
    cov, conf = Z > 0, (hint.confidence >= 0.5) & (Z > 0)
    rel = np.abs(hint.depth - Z) / np.maximum(Z, 1e-9)
    bound = 0.5 / (H / (2 * np.tan(np.radians(40.0) / 2)) * np.radians(span / (frames - 1)))
    assert conf.sum() >= 0.4 * cov.sum() and rel[conf].mean() <= bound, (rel[conf].mean(), bound)


@pytest.mark.parametrize("case", ["static", "rotation", "tiny baseline", "single image", "no cameras"])
def test_no_hint_rather_than_a_wrong_one(case):
    if case == "static":
        cams = [_look([0.0, 1.6, 3.5])] * 4
    elif case == "rotation":  # the camera turns about its centre: every ray pair meets at infinity
        cams = [_look([0.0, 1.6, 3.5], (np.sin(a) * 2, 0.5, 0.0)) for a in np.radians([-4, -1, 1, 4])]
    elif case == "tiny baseline":
        cams = [_look([x, 1.6, 3.5]) for x in (0.0, 0.004, 0.008, 0.012)]
    else:
        cams = [_look([0.0, 1.6, 3.5])]
    rgb, _ = _scene(cams)
    hint, rec = MultiViewDepth()(rgb, None if case == "no cameras" else cams)
    assert hint is None and rec["hint"] is False and rec["why"]
    if case == "tiny baseline":
        assert rec["median_parallax_deg"] < MultiViewConfig().min_parallax_deg


def test_footage_poses_follow_the_true_ones_up_to_scale():
    """runtime/stages/poses.py on frames of a moving camera, given the field of view: each frame's rotation
    error is under 15 % of its true rotation from the first frame, its translation direction within 10°, and
    depth triangulated from those poses matches the truth after one scale for the clip."""
    from diffren.runtime.stages.poses import estimate_poses

    cams = _orbit(30.0, 5)
    rgb, Z = _scene(cams)
    est, rec = estimate_poses(rgb, 40.0)
    assert est is not None and rec["estimated"], rec
    for rot_err, rot, dir_err in pose_errors(cams, est):
        assert rot_err < 0.15 * rot and dir_err < 10.0
    hint, _ = MultiViewDepth()(rgb, est)
    cov = (Z > 0) & (hint.confidence >= 0.5)
    s = np.median(Z[cov] / hint.depth[cov])
    assert np.median(np.abs(s * hint.depth[cov] - Z[cov]) / Z[cov]) < 0.1


def test_footage_poses_with_a_named_reference_frame():
    """``reference=`` names the reference pair's second frame: the default's own gives the same cameras, another
    frame gives a pose set of its own, still within the bounds above."""
    from diffren.runtime.stages.poses import estimate_poses

    cams = _orbit(30.0, 5)
    rgb, _ = _scene(cams)
    est, rec = estimate_poses(rgb, 40.0)
    same, rec_same = estimate_poses(rgb, 40.0, reference=rec["reference_frame"])
    assert rec_same["reference_frame"] == rec["reference_frame"]
    assert all(np.array_equal(a.cam_to_world, b.cam_to_world) for a, b in zip(est, same))
    other = 4 if rec["reference_frame"] != 4 else 3
    alt, rec_alt = estimate_poses(rgb, 40.0, reference=other)
    assert alt is not None and rec_alt["reference_frame"] == other, rec_alt
    assert not np.allclose(alt[2].cam_to_world, est[2].cam_to_world, atol=1e-9)
    for rot_err, rot, dir_err in pose_errors(cams, alt):
        assert rot_err < 0.15 * rot and dir_err < 10.0


@pytest.mark.xfail(strict=True, reason="the issue's target (rotation within 1°, translation direction within 3°) "
                                       "is not met at 30° (1.5°): the tracks drift, and the bundle adjustment "
                                       "fits the drifted tracks (runtime/stages/poses.py docstring)")
def test_footage_poses_meet_the_absolute_target():
    from diffren.runtime.stages.poses import estimate_poses

    cams = _orbit(30.0, 5)
    rgb, _ = _scene(cams)
    est, _ = estimate_poses(rgb, 40.0)
    assert all(r < 1.0 and d < 3.0 for r, _, d in pose_errors(cams, est))


@pytest.mark.parametrize("case", ["static", "rotation"])
def test_footage_without_a_baseline_gets_no_poses(case):
    from diffren.runtime.stages.poses import estimate_poses

    if case == "static":
        cams = [_look([0.0, 1.6, 3.5])] * 4
    else:
        cams = [_look([0.0, 1.6, 3.5], (np.sin(a) * 2, 0.5, 0.0)) for a in np.radians([-6, -2, 2, 6])]
    rgb, _ = _scene(cams)
    est, rec = estimate_poses(rgb, 40.0)
    assert est is None and not rec["estimated"] and rec["why"]


def test_decompose_fuses_the_multiview_depth_where_cameras_move(bundle_dir):
    """--multiview-depth on: where confident the decomposition's depth is the triangulated, metric one
    (whatever the network's relative depth was), recorded in the output; a static camera keeps the
    network's depth and says why."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.decompose import DecomposeOptions
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(bundle_dir))
    cams = _orbit(30.0, 4)
    rgb, Z = _scene(cams)
    ones = np.ones(rgb.shape[:3] + (1,), np.float32)
    out = r.run_decompose(rgb, DecomposeOptions(det=True, multiview_depth="on"), alpha=ones, cameras=cams)
    rec = out.records_json()["multiview_depth"]
    assert rec["depth"].startswith("metric") and rec["confident_pixels"] > 0.2
    hint, _ = MultiViewDepth()(rgb, cams)
    sure = (hint.confidence >= 0.99) & (Z > 0)
    rel = np.abs(out.buffers["depth"][..., 0] - Z) / np.maximum(Z, 1e-9)
    f = H / (2 * np.tan(np.radians(40.0) / 2))
    assert np.median(rel[sure]) <= 0.5 / (f * np.radians(30.0 / 3))  # the correspondence bound
    off = r.run_decompose(rgb, DecomposeOptions(det=True), alpha=ones, cameras=cams)
    assert "multiview_depth" not in off.records_json()
    static = [cams[0]] * 4
    rgb_s, _ = _scene(static)
    st = r.run_decompose(rgb_s, DecomposeOptions(det=True, multiview_depth="on"), alpha=ones, cameras=static)
    assert st.records_json()["multiview_depth"]["why"]
    ref = r.run_decompose(rgb_s, DecomposeOptions(det=True), alpha=ones, cameras=static)
    np.testing.assert_array_equal(st.buffers["depth"], ref.buffers["depth"])


def test_footage_gets_estimated_poses_for_its_multiview_depth(bundle_dir):
    """poses="estimate" on footage of a moving camera (the identity camera for every frame): the multi-view
    stages get the poses estimated from the frames, recorded in the output, and the fused depth follows the
    truth up to one scale for the clip (the estimated poses' unit is the reference baseline); with "off" the
    identity cameras give no hint, and a static shot gets no poses and says why."""
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.decompose import DecomposeOptions
    from diffren.runtime.pipelines.renderer import Renderer

    r = Renderer(load_bundle(bundle_dir))
    cams = _orbit(30.0, 5)
    rgb, Z = _scene(cams)
    ident = [Camera(40.0, np.eye(4))] * len(cams)
    ones = np.ones(rgb.shape[:3] + (1,), np.float32)
    out = r.run_decompose(rgb, DecomposeOptions(det=True, multiview_depth="on", poses="estimate"), alpha=ones,
                          cameras=ident)
    rec = out.records_json()
    assert rec["poses"]["cameras"].startswith("estimated") and rec["poses"]["reprojection_rmse_px"] < 1.0
    assert rec["multiview_depth"]["depth"].startswith("metric")
    d = out.buffers["depth"][..., 0]
    cov = Z > 0
    s = np.median(Z[cov] / d[cov])
    assert np.median(np.abs(s * d[cov] - Z[cov]) / Z[cov]) < 0.1
    off = r.run_decompose(rgb, DecomposeOptions(det=True, multiview_depth="on"), alpha=ones, cameras=ident)
    assert "poses" not in off.records_json() and off.records_json()["multiview_depth"]["why"]
    still, _ = _scene([cams[0]] * 5)
    st = r.run_decompose(still, DecomposeOptions(det=True, poses="estimate"), alpha=ones, cameras=ident)
    assert st.records_json()["poses"]["why"]


def test_cli_poses_auto_estimates_for_footage_with_multiview_depth(tmp_path):
    from types import SimpleNamespace

    from diffren.runtime.cli import _poses

    img = tmp_path / "frame.png"
    import cv2

    cv2.imwrite(str(img), np.zeros((8, 8, 3), np.uint8))
    clip_dir = tmp_path / "clip"
    clip_dir.mkdir()
    (clip_dir / "clip.json").write_text("{}")
    assert _poses(SimpleNamespace(poses="auto", clip=str(img), multiview_depth="on")) == "estimate"
    assert _poses(SimpleNamespace(poses="auto", clip=str(img), multiview_depth="off")) == "off"
    assert _poses(SimpleNamespace(poses="auto", clip=str(clip_dir), multiview_depth="on")) == "off"
    assert _poses(SimpleNamespace(poses="off", clip=str(img), multiview_depth="on")) == "off"
    assert _poses(SimpleNamespace(poses="estimate", clip=str(clip_dir))) == "estimate"


def test_multiview_eval_fits():
    """runtime/eval/multiview_eval.py: an affine (or scaled) copy of the truth scores 0 after its fit, and
    the metric score sees the scale."""
    from diffren.runtime.eval.multiview_eval import _absrel

    t = np.linspace(1.0, 5.0, 100)
    m = np.ones(100, bool)
    assert _absrel(2.0 * t + 0.5, t, m, "scale-shift") < 1e-9
    assert _absrel(3.0 * t, t, m, "scale") < 1e-9
    assert abs(_absrel(1.1 * t, t, m, "none") - 0.1) < 1e-9


def test_plane_sweep_depth_is_within_half_a_plane_of_the_truth():
    """runtime/stages/plane_sweep.py alone: on confident pixels the depth is off by less than half the sweep's
    plane spacing (before the sub-plane refinement): |Δ(1/Z)| ≤ step/2, i.e. abs-rel ≤ step·Z/2 per pixel, the
    planes being uniform in 1/Z with step = 1/Z_near / planes; and most covered pixels are confident."""
    from diffren.runtime.stages.multiview import _gray8
    from diffren.runtime.stages.plane_sweep import SweepConfig, _inverse_depths, _neighbours, plane_sweep_depth

    cams = _orbit(12.0, 6)
    rgb, Z = _scene(cams)
    cfg = SweepConfig()
    depth, conf, par = plane_sweep_depth([_gray8(f).astype(np.float32) / 255.0 for f in rgb], cams, cfg)
    cov = Z > 0
    ok = cov & (conf >= 0.5)
    assert ok.sum() >= 0.4 * cov.sum() and par.size and (conf >= 0).all() and (conf <= 1).all()
    rel = np.abs(depth - Z) / np.maximum(Z, 1e-9)
    for i in range(len(cams)):
        step = _inverse_depths(cams, i, _neighbours(i, len(cams), cfg.neighbours), H, W, cfg)[0]
        bound = 0.5 * step * Z[i][ok[i]]
        assert np.mean(rel[i][ok[i]] <= bound) >= 0.9, i  # occlusion boundaries may miss
        assert rel[i][ok[i]].mean() <= bound.mean(), (rel[i][ok[i]].mean(), bound.mean())



def _floor_depth(cams):
    """View-space depth of the plane y = 0 (NaN where a pixel's ray misses it or it is 50 units away)."""
    Zs = []
    for cam in cams:
        o, d = camera_rays_world(cam, H, W)
        t = np.where(d[..., 1] < -1e-9, -o[1] / np.minimum(d[..., 1], -1e-9), np.nan)
        Zs.append(np.where(t < 50.0, t, np.nan))
    return np.stack(Zs).astype(np.float32)


def test_geometric_consistency_confirms_true_depth_and_rejects_an_error_no_other_frame_shares():
    """The fusion check (runtime/stages/multiview.py geometric_consistency) on a plane seen from an orbit (no
    occlusion): with the true depth in every frame, every pixel whose point lies inside ``need`` other frames
    (1 px from their borders, where bilinear sampling has all four neighbours) is confirmed; the depth's
    bilinear interpolation error is second order, far below ``rel``. One frame's depth 10 % too far, ten
    times the tolerance, is confirmed by no other frame, while the others keep theirs where all five
    others see them (four remain); no depth: 0."""
    from diffren.runtime.stages.multiview import geometric_consistency

    cams = _orbit(30.0, 6)
    depth = _floor_depth(cams)
    cov = np.isfinite(depth)
    conf = cov.astype(np.float32)
    in_view = np.zeros(depth.shape)
    for i, cam in enumerate(cams):
        o, d = camera_rays_world(cam, H, W)
        p = o + d * np.nan_to_num(depth[i])[..., None]
        for j, other in enumerate(cams):
            if j != i:
                x, y, _ = project(other, H, W, p)
                in_view[i] += (x >= 1) & (x <= W - 2) & (y >= 1) & (y <= H - 2)
    seen = cov & (in_view >= 4)
    assert seen.sum() >= 0.5 * cov.sum()
    g = geometric_consistency(depth, conf, cams, need=4, rel=0.01)
    assert g.shape == depth.shape and ((g >= 0) & (g <= 1)).all()
    assert (g[seen] == 1).mean() >= 0.99
    assert (g[~cov] == 0).all()
    bad = depth.copy()
    bad[2] *= 1.10
    g = geometric_consistency(bad, conf, cams, need=4, rel=0.01)
    assert (g[2][cov[2]] > 0).mean() <= 0.01
    everywhere = cov & (in_view == 5)  # in view of all five others: four good ones remain
    for k in (0, 1, 3, 4, 5):
        assert (g[k][everywhere[k]] == 1).mean() >= 0.99


def test_the_cross_frame_check_keeps_most_confident_pixels_and_lowers_their_error():
    """The stage's default cross-frame check against the fusion alone on the constructed orbit (a scene whose
    radiance does not depend on the view, so the fusion's errors are correspondence noise, not occlusion):
    the pixels it keeps are a subset of the fusion's confident ones, at least half of them, and their mean
    depth error is lower (the check's purpose)."""
    cams = _orbit(30.0, 6)
    rgb, Z = _scene(cams)
    cov = Z > 0
    plain, _ = MultiViewDepth(MultiViewConfig(consistent_views=0))(rgb, cams)
    checked, rec = MultiViewDepth()(rgb, cams)
    assert rec["config"]["consistent_views"] > 0
    a, b = (plain.confidence >= 0.5) & cov, (checked.confidence >= 0.5) & cov
    assert not (b & ~a).any() and b.sum() >= 0.5 * a.sum()
    rel = lambda h, m: float((np.abs(h.depth - Z) / np.maximum(Z, 1e-9))[m].mean())  # noqa: E731
    assert rel(checked, b) < rel(plain, a)


def test_pose_errors_measure_rotation_and_direction_up_to_scale():
    """runtime/stages/poses.py pose_errors: the truth scores 0 whatever the estimate's scale and world; a
    rotation added to one camera is its rotation error; a translation turned in the plane is its angle."""
    import cv2

    from diffren.runtime.encodings import rotation_y

    cams = _orbit(30.0, 4)
    M0 = np.linalg.inv(cams[0].cam_to_world)
    rel = [M0 @ c.cam_to_world for c in cams]  # the estimate's world is the first camera's
    scaled = []
    for m in rel:
        m = m.copy()
        m[:3, 3] *= 0.37
        scaled.append(Camera(40.0, m))
    for r_err, rot, d_err in pose_errors(cams, scaled):  # arccos near 1: float64 resolves ~1e-5°
        assert r_err < 1e-5 and d_err < 1e-5 and rot > 0
    turned = list(scaled)
    m = turned[3].cam_to_world.copy()
    m[:3, :3] = m[:3, :3] @ rotation_y(np.radians(2.0))[:3, :3]
    turned[3] = Camera(40.0, m)
    assert abs(pose_errors(cams, turned)[2][0] - 2.0) < 1e-6
    m = scaled[1].cam_to_world.copy()
    axis = np.cross(m[:3, 3], [0.0, 1.0, 0.0])
    axis /= np.linalg.norm(axis)
    m[:3, 3] = cv2.Rodrigues(axis * np.radians(5.0))[0] @ m[:3, 3]  # about an axis perpendicular to it
    turned = [scaled[0], Camera(40.0, m)] + scaled[2:]
    assert abs(pose_errors(cams, turned)[0][2] - 5.0) < 1e-6
