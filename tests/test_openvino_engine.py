"""``--engine openvino``: the same ONNX graphs on OpenVINO's CPU plugin (runtime/openvino_engine.py).

Parity with onnxruntime end to end (same noise, same graphs), one compilation per input-shape
signature, and clear errors where OpenVINO cannot be used.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.errors import BundleError
from diffren.runtime.io.formats import GBUFFERS
from diffren.runtime.pipelines.renderer import Renderer

ov = pytest.importorskip("openvino", reason="OpenVINO is an optional engine (pip install 'diffren[openvino]')")


def _psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR of ``a`` against ``b`` over ``b``'s value range."""
    rng = float(np.max(b) - np.min(b)) or 1.0
    mse = float(np.mean((np.asarray(a, np.float64) - b) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(rng ** 2 / mse)


@pytest.fixture(scope="module")
def rgb():
    return (np.random.default_rng(0).random((3, 40, 24, 3)) * 3).astype(np.float32)


def test_openvino_matches_onnxruntime_end_to_end(bundle_dir, rgb):
    """decompose (Euler, 3 steps) and a render from its G-buffers, each engine on the same
    graphs and seeds: ≥ 60 dB apart (float32 rounding differences only)."""
    ref = Renderer(load_bundle(bundle_dir, threads=1))
    got = Renderer(load_bundle(bundle_dir, threads=1, engine="openvino"))
    a = ref.decompose(rgb, GBUFFERS, steps=3, seed=4)
    b = got.decompose(rgb, GBUFFERS, steps=3, seed=4)
    for k in GBUFFERS:
        assert np.all(np.isfinite(b[k]))
        assert _psnr_db(b[k], a[k]) >= 60.0, (k, _psnr_db(b[k], a[k]))
    env = (np.random.default_rng(1).random((8, 16, 3)) * 4).astype(np.float32)
    ra = ref.render(a, env, None, None, steps=2, seed=1)
    rb = got.render(a, env, None, None, steps=2, seed=1)
    assert _psnr_db(rb, ra) >= 60.0, _psnr_db(rb, ra)


def test_openvino_compiles_once_per_shape(bundle_dir, rgb):
    b = load_bundle(bundle_dir, threads=1, engine="openvino")
    r = Renderer(b)
    r.decompose(rgb, ["albedo", "depth"], steps=4, seed=0)
    sess = b.session("inverse_unet")
    assert b.stats["inverse_unet"].runs == 4 and sess.compilations == 1  # every step: one signature
    r.decompose(rgb[:1], ["albedo", "depth"], steps=2, seed=0)  # another frame count: one more
    assert sess.compilations == 2


#: Where the fp32 model is nearly exact (metallic on a clip without metals) the relative bound
#: goes to 0; below it lies int8's own resolution: activations quantised to 256 levels per
#: tensor, so a deviation of 2 % of the buffer's value range (5 steps of an 8-bit code) is
#: within quantisation noise. Value ranges: [0, 1], normals [−1, 1], decomposed depth [1, 2].
INT8_FLOOR = 0.02
_RANGE = {"normal": 2.0}


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a, dtype=np.float64))))


def _model_error(est: np.ndarray, gt: np.ndarray, k: str, cover: np.ndarray) -> float:
    """RMS error of the fp32 estimate against the clip's ground truth, on covered pixels;
    decomposed depth is relative (Z in [1, 2]), so it is first fitted to the truth by a
    scale and a shift (least squares)."""
    e, g = est[cover], gt[cover]
    if k == "depth":
        A = np.stack([e[:, 0], np.ones(len(e))], -1)
        coef, *_ = np.linalg.lstsq(A, g[:, 0], rcond=None)
        e = (A @ coef)[:, None]
    return _rms(e - g)


def test_openvino_runs_the_shipped_int8_variants():
    """The shipped bundle's int8 (QDQ) graphs on OpenVINO and on onnxruntime, on the shipped
    sample clip (det. decomposition), held to a criterion relative to the model itself: the
    int8 deviation from the fp32 result must be small against the fp32 model's own error
    against the ground truth (RMS ≤ 0.5 × it: int8 adds at most √1.25 − 1 ≈ 12 % to the
    error if the two are uncorrelated), or within int8's resolution (INT8_FLOOR), for each buffer. A quantisation that breaks (int16
    saturation, a wrong scale, a mis-calibrated layer) makes the deviation as large as the
    signal and fails; a model that gets better tightens the bound with it. OpenVINO's int8
    must also stay within 3 dB of onnxruntime's (the engines' int8 kernels differ), and the
    fp32 graphs agree across engines."""
    from diffren.runtime.cli import SAMPLE_CLIP
    from diffren.runtime.io.formats import read_clip

    clip = read_clip(SAMPLE_CLIP)
    rgb = clip.buffers["rgb"][:2]
    cover = clip.buffers["alpha"][:2, ..., 0] > 0.5
    b = load_bundle(None, threads=2, engine="openvino", precision="int8")
    assert b.graph_precision("inverse_unet_det") == "int8"
    kw = dict(det=True, estimator="latent")  # the graphs with int8 variants (pixel_inverse has none)
    ov_int8 = Renderer(b).decompose(rgb, GBUFFERS, **kw)
    ort_int8 = Renderer(load_bundle(None, threads=2, precision="int8")).decompose(rgb, GBUFFERS, **kw)
    ort_fp32 = Renderer(load_bundle(None, threads=2)).decompose(rgb, GBUFFERS, **kw)
    ov_fp32 = Renderer(load_bundle(None, threads=2, engine="openvino")).decompose(rgb, GBUFFERS, **kw)
    for k in GBUFFERS:
        assert np.all(np.isfinite(ov_int8[k])) and np.all(np.isfinite(ort_int8[k]))
        model_err = _model_error(ort_fp32[k], clip.buffers[k][:2], k, cover)
        for name, got in (("openvino", ov_int8[k]), ("onnxruntime", ort_int8[k])):
            dev = _rms((got - ort_fp32[k])[cover])
            assert dev <= max(0.5 * model_err, INT8_FLOOR * _RANGE.get(k, 1.0)), (k, name, dev, model_err)
        ours, theirs = _psnr_db(ov_int8[k], ort_fp32[k]), _psnr_db(ort_int8[k], ort_fp32[k])
        assert ours >= theirs - 3.0, (k, ours, theirs)
        assert _psnr_db(ov_fp32[k], ort_fp32[k]) >= 80.0, k


def test_missing_openvino_is_one_clear_error(bundle_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino → ImportError
    with pytest.raises(BundleError, match=r"pip install 'diffren\[openvino\]'"):
        load_bundle(bundle_dir, engine="openvino")


def test_unknown_engine_is_refused(bundle_dir):
    with pytest.raises(BundleError, match="unknown engine 'tensorrt'"):
        load_bundle(bundle_dir, engine="tensorrt")


def test_openvino_cannot_read_a_corrupt_graph(tmp_path):
    from diffren.runtime.models.openvino_engine import OpenVINOSession

    bad = tmp_path / "broken.onnx"
    bad.write_bytes(b"\x08\x07garbage, not a protobuf")
    with pytest.raises(BundleError, match="broken.onnx: OpenVINO cannot read the graph"):
        OpenVINOSession(bad, threads=1)


def test_cli_engine_flag(bundle_dir, tmp_path):
    from conftest import make_clip
    from diffren.runtime import cli
    from diffren.runtime.io.formats import read_clip

    clip = make_clip(tmp_path / "in", seed=2)
    out = tmp_path / "out"
    code = cli.main(["decompose", str(clip), "--out", str(out), "--bundle", str(bundle_dir), "--engine", "openvino",
                     "--steps", "2", "--buffers", "albedo,normal"])
    assert code == 0
    got = read_clip(out)
    assert np.all(np.isfinite(got.buffers["albedo"]))
