"""``--engine openvino``: the same ONNX graphs on OpenVINO's CPU plugin (runtime/openvino_engine.py).

Parity with onnxruntime end to end (same noise, same graphs), one compilation per input-shape
signature, and clear errors where OpenVINO cannot be used.
"""
from __future__ import annotations

import sys

import numpy as np
import pytest

from runtime.bundle import load_bundle
from runtime.errors import BundleError
from runtime.formats import GBUFFERS
from runtime.pipeline import Renderer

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


def test_openvino_runs_the_shipped_int8_variants():
    """The shipped bundle's int8 (QDQ) graphs on OpenVINO, on the shipped sample clip: as close
    to the fp32 result as onnxruntime's int8 run of the same graphs is (the engines' int8
    kernels differ), and the fp32 graphs agree across engines. Measured on the stage-3 bundle
    (det. decomposition, joint decoding; this test's range-relative PSNR): onnxruntime int8
    27.7–37.6 dB from fp32 per buffer (depth 27.9, metallic 27.7), OpenVINO int8 27.6–40.5 dB.
    On the stage-2 bundle (int8 calibrated on v1 clips, per-buffer decoding) both were 40–46 dB;
    hence the floor of 25 dB."""
    from runtime.cli import SAMPLE_CLIP
    from runtime.formats import read_clip

    rgb = read_clip(SAMPLE_CLIP).buffers["rgb"][:2]
    b = load_bundle(None, threads=2, engine="openvino", precision="int8")
    assert b.graph_precision("inverse_unet_det") == "int8"
    ov_int8 = Renderer(b).decompose(rgb, GBUFFERS, det=True)
    ort_int8 = Renderer(load_bundle(None, threads=2, precision="int8")).decompose(rgb, GBUFFERS, det=True)
    ort_fp32 = Renderer(load_bundle(None, threads=2)).decompose(rgb, GBUFFERS, det=True)
    ov_fp32 = Renderer(load_bundle(None, threads=2, engine="openvino")).decompose(rgb, GBUFFERS, det=True)
    for k in GBUFFERS:
        assert np.all(np.isfinite(ov_int8[k]))
        ours, theirs = _psnr_db(ov_int8[k], ort_fp32[k]), _psnr_db(ort_int8[k], ort_fp32[k])
        assert ours >= 25.0 and ours >= theirs - 3.0, (k, ours, theirs)
        assert _psnr_db(ov_fp32[k], ort_fp32[k]) >= 80.0, k


def test_missing_openvino_is_one_clear_error(bundle_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino → ImportError
    with pytest.raises(BundleError, match=r"pip install 'diffren\[openvino\]'"):
        load_bundle(bundle_dir, engine="openvino")


def test_unknown_engine_is_refused(bundle_dir):
    with pytest.raises(BundleError, match="unknown engine 'tensorrt'"):
        load_bundle(bundle_dir, engine="tensorrt")


def test_openvino_cannot_read_a_corrupt_graph(tmp_path):
    from runtime.openvino_engine import OpenVINOSession

    bad = tmp_path / "broken.onnx"
    bad.write_bytes(b"\x08\x07garbage, not a protobuf")
    with pytest.raises(BundleError, match="broken.onnx: OpenVINO cannot read the graph"):
        OpenVINOSession(bad, threads=1)


def test_cli_engine_flag(bundle_dir, tmp_path):
    from conftest import make_clip
    from runtime import cli
    from runtime.formats import read_clip

    clip = make_clip(tmp_path / "in", seed=2)
    out = tmp_path / "out"
    code = cli.main(["decompose", str(clip), "--out", str(out), "--bundle", str(bundle_dir), "--engine", "openvino",
                     "--steps", "2", "--buffers", "albedo,normal"])
    assert code == 0
    got = read_clip(out)
    assert np.all(np.isfinite(got.buffers["albedo"]))
