"""The full-resolution inverse network (train/pixel_inverse.py) and its conventions
(runtime/pixel_inverse.py): input layout, exposure invariance, the per-frame variant, the hint's zero
start, output decoding."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.pixel_inverse import (IN, INPUT_CHANNELS, OUT, OUTPUT_CHANNELS, decode_outputs,
                                           network_inputs)

torch = pytest.importorskip("torch")

from diffren.train.pixel_inverse import PixelInverseConfig, PixelInverseNet, activate  # noqa: E402

SMALL = PixelInverseConfig(widths=(8, 16, 16, 32, 32), enc_blocks=(1, 1, 1, 1, 1), dec_blocks=(1, 1, 1, 1, 1),
                           head_channels=8)


def _frames(F=3, H=32, W=48, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((F, H, W, 3)) ** 3 * 4).astype(np.float32)


def test_inputs_layout_and_exposure_invariance():
    rgb = _frames()
    x = network_inputs(rgb, np.array([30.0, 40.0, 60.0]))
    assert x.shape == (3, INPUT_CHANNELS, 32, 48) and x.dtype == np.float32
    rays = x[:, IN["rays"]]
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-6)
    assert (rays[:, 2] < 0).all()  # OpenGL: looking down −z
    # a wider field of view spreads the rays further from the axis
    assert np.abs(rays[2, 0]).max() > np.abs(rays[0, 0]).max()
    assert not x[:, IN["hint_depth"]].any() and not x[:, IN["hint_confidence"]].any()
    for k in (1e-3, 7.0, 1e4):
        np.testing.assert_allclose(network_inputs(rgb * k, np.full(3, 40.0)), network_inputs(rgb, np.full(3, 40.0)),
                                   atol=2e-5)
    with pytest.raises(ValueError):
        network_inputs(rgb, np.full(3, 40.0), hint_depth=np.zeros((3, 32, 48)))


def test_network_shapes_per_frame_variant_and_temporal_mixing():
    torch.manual_seed(0)
    net = PixelInverseNet(SMALL).eval()
    x = torch.from_numpy(network_inputs(_frames(4), np.full(4, 40.0)))
    with torch.no_grad():
        y = net(x, 2)  # two clips of two frames
        assert y.shape == (4, OUTPUT_CHANNELS, 32, 48)
        single = torch.cat([net(x[i:i + 1], 1) for i in range(4)])
        np.testing.assert_allclose(net(x, 1).numpy(), single.numpy(), atol=1e-5)  # F = 1: frame by frame
        # frames of one clip see each other; frames of another clip do not
        x2 = x.clone()
        x2[1] = x2[1] * 0.5
        y2 = net(x2, 2)
        assert (y2[0] - y[0]).abs().max() > 1e-6
        np.testing.assert_allclose(y2[2:].numpy(), y[2:].numpy(), atol=1e-6)


def test_hint_channels_start_at_zero():
    net = PixelInverseNet(SMALL).eval()
    x = torch.from_numpy(network_inputs(_frames(2), np.full(2, 40.0)))
    x_h = x.clone()
    x_h[:, IN["hint_depth"]] = torch.randn_like(x_h[:, IN["hint_depth"]])
    x_h[:, IN["hint_confidence"]] = 1.0
    with torch.no_grad():
        np.testing.assert_array_equal(net(x, 2).numpy(), net(x_h, 2).numpy())


def test_decode_outputs_numpy_matches_torch_activation():
    rng = np.random.default_rng(1)
    raw = rng.normal(size=(2, OUTPUT_CHANNELS, 16, 16)).astype(np.float32) * 3
    b = decode_outputs(raw)
    t = activate(torch.from_numpy(raw))
    assert np.allclose(np.linalg.norm(b["normal"], axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(b["normal"], t["normal"].permute(0, 2, 3, 1).numpy(), atol=1e-5)
    np.testing.assert_allclose(b["roughness"], t["roughness"].permute(0, 2, 3, 1).numpy(), atol=1e-6)
    np.testing.assert_allclose(b["metallic"], torch.sigmoid(t["metallic_logit"]).permute(0, 2, 3, 1).numpy(),
                               atol=1e-6)
    assert ((b["albedo"] >= 0) & (b["albedo"] <= 1)).all()
    med = np.median(np.log(b["depth"]).reshape(2, -1), axis=1)  # depth relative to its median
    np.testing.assert_allclose(med, 0.0, atol=1e-5)
    # depth: a per-frame shift of the log depth changes nothing
    raw2 = raw.copy()
    raw2[:, OUT["depth"]] += 3.0
    np.testing.assert_allclose(decode_outputs(raw2)["depth"], b["depth"], rtol=1e-5)


@pytest.mark.parametrize("F", [1, 3])
def test_onnx_export_parity(tmp_path, F):
    """The pixel_inverse graph on onnxruntime equals torch at clip lengths and sizes other than the
    traced ones (the frame count is an input)."""
    pytest.importorskip("onnxruntime")
    from diffren.export.onnx_export import example_inputs, export_graph, run_onnx, run_torch

    torch.manual_seed(0)
    models = {"pixel_inverse": PixelInverseNet(SMALL).eval()}
    path = export_graph("pixel_inverse", models, tmp_path / "pixel_inverse.onnx")
    for B, h, w in ((1, 2, 2), (2, 4, 6)):
        inp = example_inputs("pixel_inverse", models, B=B, F=F, h=h, w=w)
        ref = run_torch("pixel_inverse", models, inp)[0]
        got = run_onnx(path, "pixel_inverse", 1, inp)[0]
        assert got.shape == ref.shape
        assert np.abs(got - ref).max() <= 1e-4 * max(1.0, np.abs(ref).max())


def test_estimator_through_an_exported_bundle(tmp_path):
    """The runtime part (runtime/models/pixel_estimator.py: numpy inputs, padding to the network's
    multiple, windows, decoding) on onnxruntime equals the torch network on the same frames, and
    decompose(c·V) = decompose(V)."""
    from diffren.export.bundle import export_bundle, make_tiny_checkpoints
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.models.pixel_estimator import PixelInverseEstimator, premultiplied
    from diffren.train.checkpoint import load_checkpoint

    ckpt = make_tiny_checkpoints(tmp_path / "ckpt", 7, with_pixel_inverse=True)
    export_bundle(ckpt, tmp_path / "bundle", verify=False, log=lambda *a: None)  # parity: checked here
    bundle = load_bundle(tmp_path / "bundle")
    assert bundle.has_graph("pixel_inverse")
    rgb = _frames(F=5, H=40, W=56)  # not multiples of 16: padded and cropped
    fovs = np.full(5, 40.0)
    est = PixelInverseEstimator(bundle, window=3)
    out = est(rgb, fovs)
    assert out["normal"].shape == (5, 40, 56, 3) and out["alpha"].shape == (5, 40, 56, 1)
    net = load_checkpoint(ckpt, "pixel_inverse")[0]
    from diffren.runtime.diffusion.windows import crop_frames, pad_frames
    from diffren.runtime.pixel_inverse import MULTIPLE

    x = network_inputs(rgb, fovs).transpose(0, 2, 3, 1)
    xp, pads = pad_frames(x, MULTIPLE)
    with torch.no_grad():
        xt = torch.from_numpy(np.ascontiguousarray(xp.transpose(0, 3, 1, 2)))
        raw = torch.cat([net(xt[i:i + 3], min(3, 5 - i)) for i in range(0, 5, 3)]).numpy()
    ref = decode_outputs(np.ascontiguousarray(crop_frames(raw.transpose(0, 2, 3, 1), pads).transpose(0, 3, 1, 2)))
    for k in ("albedo", "normal", "roughness", "metallic", "alpha"):
        np.testing.assert_allclose(out[k], ref[k], atol=1e-4)
    np.testing.assert_allclose(np.log(out["depth"]), np.log(ref["depth"]), atol=1e-3)
    scaled = est(rgb * 37.0, fovs)
    for k in ("albedo", "normal", "roughness", "metallic"):
        np.testing.assert_allclose(scaled[k], out[k], atol=1e-4)
    pm = premultiplied(out)
    assert set(np.unique(pm["alpha"])) <= {0.0, 1.0}
    assert np.array_equal(pm["normal"], out["normal"] * pm["alpha"])


@pytest.fixture(scope="module")
def pixel_bundle(tmp_path_factory, bundle_dir):
    """The tiny bundle grown by a random pixel_inverse graph (export/add_graph.py), and its checkpoint dir."""
    from diffren.export.add_graph import add_graph
    from diffren.export.bundle import make_tiny_checkpoints

    base = tmp_path_factory.mktemp("pixel_bundle")
    ckpt = make_tiny_checkpoints(base / "ckpt", 9, with_pixel_inverse=True)
    add_graph(bundle_dir, ckpt, "pixel_inverse", base / "bundle", log=lambda *a: None)
    return base / "bundle"


def test_add_graph_grows_a_bundle_without_touching_its_graphs(pixel_bundle, bundle_dir):
    """export/add_graph.py: the new graph is added (parity-checked, its training recorded); every other
    graph's file and manifest entry are unchanged; the grown bundle loads and runs the estimator."""
    import json

    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.models.pixel_estimator import PixelInverseEstimator

    before = json.loads((bundle_dir / "manifest.json").read_text())
    out = json.loads((pixel_bundle / "manifest.json").read_text())
    assert set(out["graphs"]) == set(before["graphs"]) | {"pixel_inverse"}
    for g, e in before["graphs"].items():
        assert out["graphs"][g]["sha256"] == e["sha256"]
    assert out["training"]["pixel_inverse"]["class"] == "PixelInverseNet"
    b = load_bundle(pixel_bundle)
    y = PixelInverseEstimator(b)(_frames(F=2, H=32, W=32), np.full(2, 40.0))
    assert y["normal"].shape == (2, 32, 32, 3) and np.isfinite(y["normal"]).all()


def test_decompose_with_the_pixel_estimator(pixel_bundle, bundle_dir, tmp_path):
    """--estimator pixel: the Python API and the CLI decompose with the full-resolution network (its
    buffers, premultiplied by its coverage, through the post-stages); a bundle without the graph refuses
    it before any work."""
    from diffren.runtime.cli import main
    from diffren.runtime.errors import DiffrenError
    from diffren.runtime.io.formats import read_clip
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    from conftest import make_clip

    rgb = _frames(F=3, H=32, W=48)
    r = Renderer(load_bundle(pixel_bundle))
    out = r.decompose(rgb, estimator="pixel")
    assert set(out) >= {"albedo", "normal", "depth", "roughness", "metallic", "alpha"}
    a = out["alpha"]
    assert set(np.unique(a)) <= {0.0, 1.0}
    n = np.linalg.norm(out["normal"], axis=-1)
    assert np.allclose(n[a[..., 0] > 0], 1.0, atol=1e-3) and np.all(n[a[..., 0] == 0] == 0)
    with pytest.raises(DiffrenError, match="pixel_inverse"):
        Renderer(load_bundle(bundle_dir)).decompose(rgb, estimator="pixel")
    clip = make_clip(tmp_path / "clip", seed=4)
    assert main(["decompose", str(clip), "--out", str(tmp_path / "out"), "--bundle", str(pixel_bundle),
                 "--estimator", "pixel", "--preview", "none"]) == 0
    assert read_clip(tmp_path / "out").buffers["normal"].shape[:3] == (2, 40, 24)


def test_auto_estimator_and_the_multiview_hint(pixel_bundle, bundle_dir, monkeypatch):
    """estimator "auto" (the default) is the pixel network where the bundle has it and the latent model
    where not; the pixel network gets the clip's multi-view depth as its hint exactly where the cameras
    move (runtime/stages/multiview.py, as the campaign trains it), computed once: the mirror ensemble's second
    pass (mirrored frames) gets it mirrored, the mirrored scene's depth."""
    from diffren.runtime.models import pixel_estimator
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer
    from diffren.runtime.stages.multiview import MultiViewDepth

    from test_multiview import _orbit, _scene

    cams = _orbit(30.0, 4)
    rgb, _ = _scene(cams)
    ones = np.ones(rgb.shape[:3] + (1,), np.float32)
    seen = []
    call = pixel_estimator.PixelInverseEstimator.__call__

    def spy(self, x, fovs, hint_depth=None, hint_confidence=None):
        seen.append(None if hint_depth is None else (hint_depth, hint_confidence))
        return call(self, x, fovs, hint_depth, hint_confidence)

    monkeypatch.setattr(pixel_estimator.PixelInverseEstimator, "__call__", spy)
    rp = Renderer(load_bundle(pixel_bundle))
    auto = rp.decompose(rgb, det=True, alpha=ones, cameras=cams, ensemble="none")
    pixel = rp.decompose(rgb, det=True, alpha=ones, cameras=cams, estimator="pixel", ensemble="none")
    for b in auto:
        np.testing.assert_array_equal(auto[b], pixel[b])
    assert len(seen) == 2 and seen[0] is not None
    d, _ = MultiViewDepth()(rgb, cams)[0].network_hint()
    assert seen[0][0].shape == d.shape and (seen[0][1] > 0).mean() > 0.2
    rp.decompose(rgb, det=True, alpha=ones, cameras=[cams[0]] * 4, ensemble="none")  # a static camera: no hint
    rp.decompose(rgb, det=True, alpha=ones, ensemble="none")  # no cameras: no hint
    rp.decompose(rgb, det=True, alpha=ones, cameras=cams, ensemble="mirror")
    assert seen[2] is None and seen[3] is None  # static camera, no cameras
    assert seen[4] is not None and seen[5] is not None  # the ensemble: both passes hinted, the second mirrored
    for direct, mirrored in zip(seen[4], seen[5]):
        np.testing.assert_array_equal(mirrored, direct[:, :, ::-1])
    np.testing.assert_array_equal(seen[4][0], seen[0][0])
    default = rp.decompose(rgb, det=True, alpha=ones, cameras=cams)  # ensemble "auto": the mirror, for this network
    mirrored = rp.decompose(rgb, det=True, alpha=ones, cameras=cams, ensemble="mirror")
    assert len(seen) == 10
    for b in default:
        np.testing.assert_array_equal(default[b], mirrored[b])
    sampled = rp.decompose(rgb, steps=1, alpha=ones, cameras=cams)  # sampling asked for: the latent model
    assert len(seen) == 10 and sampled["normal"].shape == auto["normal"].shape
    rl = Renderer(load_bundle(bundle_dir))
    a, lat = rl.decompose(rgb, det=True, alpha=ones), rl.decompose(rgb, det=True, alpha=ones, estimator="latent")
    for b in a:
        np.testing.assert_array_equal(a[b], lat[b])
    one = rl.decompose(rgb, det=True, alpha=ones, ensemble="none")  # "auto" is one pass for the latent model
    for b in a:
        np.testing.assert_array_equal(a[b], one[b])
    assert len(seen) == 10  # the latent bundle never ran the pixel network


def test_decompose_hardens_the_coverage_at_the_manifests_threshold(pixel_bundle, tmp_path):
    """The coverage threshold belongs to the weights: decompose reads it from the bundle's pixel_inverse
    entry (runtime/models/pixel_estimator.py coverage_threshold), the default where the entry names none."""
    import json
    import shutil

    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.models.pixel_estimator import COVERAGE_THRESHOLD, PixelInverseEstimator, coverage_threshold
    from diffren.runtime.pipelines.renderer import Renderer

    assert coverage_threshold(load_bundle(pixel_bundle)) == COVERAGE_THRESHOLD  # add_graph sets none
    rgb = _frames(F=2, H=32, W=32)
    est = PixelInverseEstimator(load_bundle(pixel_bundle))(rgb, np.full(2, 40.0))["alpha"]
    covered = {}
    for q in (0.2, 0.8):
        t = float(np.quantile(est, q))
        b = tmp_path / f"b{q}"
        shutil.copytree(pixel_bundle, b)
        m = json.loads((b / "manifest.json").read_text())
        m["graphs"]["pixel_inverse"]["coverage_threshold"] = t
        (b / "manifest.json").write_text(json.dumps(m))
        assert coverage_threshold(load_bundle(b)) == t
        covered[q] = float(Renderer(load_bundle(b)).decompose(rgb, estimator="pixel", ensemble="none")["alpha"].mean())
    assert covered[0.2] > covered[0.8] + 0.2  # ≈ 0.8 against ≈ 0.2 of the pixels
