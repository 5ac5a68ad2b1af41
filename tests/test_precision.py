"""Precision variants (export/precision.py) and their run-time selection (runtime/bundle.py).

The variant bundle is the tiny bundle (tests/conftest.py) exported again through the CLI,
``diffren export --precision fp16w,int8 --calib CLIP``, calibrated on a small clip with
every buffer; where the training extras are missing, the hand-built tiny bundle gets its
variants from :func:`export.precision.make_variants` directly.

Tolerances, measured on the tiny *random* bundle (weights N(0, 1/fan_in), unit-gain layers,
so rounding errors are amplified layer after layer more than in a trained network):

* fp16w: max |fp16w − fp32| / max |fp32| per graph 0.4e-3 … 1.9e-3. That is all rounding of
  the weights to fp16 (2^-11 relative): the fp16w graph equals, to 1e-5, the fp32 graph with
  its weights rounded to fp16 and computed in fp32 (tested), i.e. onnxruntime folds the
  casts and computes in fp32. The brief's 1e-3 holds for the env encoder and the inverse
  UNet; the VAE and forward UNet of the random bundle reach 1.9e-3, hence FP16W_REL_TOL.
* int8 (Conv only, outputs quantised so that onnxruntime fuses QLinearConv): 0.02 … 0.34
  (max-relative), 0.01 … 0.22 (RMS-relative); the two VAE encoders are worst (0.34 / 0.22 on
  the 32×32 test clip with 4 calibration batches of a random model): INT8_REL_TOL,
  INT8_RMS_TOL. The end-to-end quality of the trained int8 bundle is measured by the bench.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx")
precision = pytest.importorskip("diffren.export.precision")

from conftest import real_export_available, tiny_bundle  # noqa: E402
from diffren.runtime.models.bundle import load_bundle  # noqa: E402
from diffren.runtime.errors import BundleError  # noqa: E402
from diffren.runtime.io.formats import GBUFFERS, Camera, Clip, read_clip, write_clip  # noqa: E402
from diffren.runtime.pipelines.renderer import Renderer  # noqa: E402

FP16W_REL_TOL = 3e-3
INT8_REL_TOL = 0.5
INT8_RMS_TOL = 0.3


def make_full_clip(path: Path, seed: int = 0, frames: int = 2, height: int = 32, width: int = 32) -> Path:
    """A clip with ground truth for everything: R,G,B, A and every G-buffer (a lit disc over
    an env backdrop, DESIGN §3.2 conventions), env map, moving camera."""
    from diffren.runtime.encodings import rotation_y

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width]
    u, v = (xx + 0.5) / width * 2 - 1, (yy + 0.5) / height * 2 - 1
    bufs = {k: [] for k in ("rgb", "alpha", *GBUFFERS)}
    for f in range(frames):
        cx = 0.1 * f
        r2 = (u - cx) ** 2 + v ** 2
        a = (r2 < 0.6).astype(np.float32)[..., None]
        nz = np.sqrt(np.clip(1 - r2 / 0.6, 0, 1))
        n = np.stack([(u - cx) / np.sqrt(0.6), -v / np.sqrt(0.6), nz], -1)
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-6)
        alb = np.broadcast_to(rng.uniform(0.2, 0.9, 3), (height, width, 3))
        shade = np.clip(n @ np.array([0.3, 0.6, 0.74]), 0, None)[..., None]
        bg = np.broadcast_to(np.array([0.4, 0.5, 0.7]), (height, width, 3))
        bufs["rgb"].append(a * alb * (0.2 + 1.5 * shade) + (1 - a) * bg)
        bufs["alpha"].append(a)
        bufs["albedo"].append(a * alb)
        bufs["normal"].append(a * n)
        bufs["depth"].append(a * (2.0 - 0.5 * nz[..., None]))
        bufs["roughness"].append(a * 0.5)
        bufs["metallic"].append(a * 0.0)
    bufs = {k: np.stack(v).astype(np.float32) for k, v in bufs.items()}
    cams = [Camera(40.0, np.eye(4)) for _ in range(frames)]
    for f, c in enumerate(cams):
        c.cam_to_world[:3, 3] = [0.05 * f, 0.0, 2.0]
    env = (rng.random((8, 16, 3)) * 2 + 0.2).astype(np.float32)
    return write_clip(path, Clip(bufs, cams, env=env, env_to_world=np.stack([rotation_y(0.1 * f) for f in range(frames)])))


@pytest.fixture(scope="module")
def calib_clip(tmp_path_factory):
    return make_full_clip(tmp_path_factory.mktemp("calib") / "clip", seed=3)


@pytest.fixture(scope="module")
def variant_bundle(tmp_path_factory, calib_clip):
    base = tmp_path_factory.getbasetemp()
    src = tiny_bundle(base)
    out = tmp_path_factory.mktemp("variants") / "bundle"
    ckpt = base / "tiny_ckpt_0"
    if real_export_available() and (ckpt / "vae.json").is_file():
        from diffren.export.cli import main

        rc = main(["--ckpt", str(ckpt), "--out", str(out), "--no-verify", "--precision", "fp16w,int8",
                   "--calib", str(calib_clip)])
        assert rc == 0
    else:
        shutil.copytree(src, out)
        precision.make_variants(out, ("fp16w", "int8"), [calib_clip], calib_steps=3, log=lambda *a: None)
    return out


def _graphs(bundle_dir):
    return json.loads((Path(bundle_dir) / "manifest.json").read_text())["graphs"]


def test_manifest_records_every_variant(variant_bundle):
    import onnx

    from diffren.runtime.models.bundle import sha256_file

    for name, g in _graphs(variant_bundle).items():
        assert g["precision"] == "fp32" and (variant_bundle / g["file"]).is_file()  # the fp32 entry is unchanged
        assert set(g["variants"]) == {"fp16w", "int8"}, name
        for p, v in g["variants"].items():
            f = variant_bundle / v["file"]
            assert v["file"] == g["file"][:-5] + f".{p}.onnx" and v["precision"] == p
            assert sha256_file(f) == v["sha256"]
            assert np.isfinite(v["max_abs_err_vs_fp32"]) and v["finite"]
        fp16w = g["variants"]["fp16w"]
        assert fp16w["casts_folded"] and fp16w["stats"]["tensors"] > 0
        assert fp16w["bytes"] < 0.8 * fp16w["bytes_fp32"]  # weights halved (graph structure is not)
        assert fp16w["rel_err_vs_fp32"] <= FP16W_REL_TOL, (name, fp16w["rel_err_vs_fp32"])
        q = g["variants"]["int8"]
        assert q["rel_err_vs_fp32"] <= INT8_REL_TOL and q["rms_rel_err_vs_fp32"] <= INT8_RMS_TOL, (name, q)
        assert q["calibration"]["recorded_runs"] >= 1 and q["quantize_linear_nodes"] > 0
        m = onnx.load(str(variant_bundle / q["file"]))
        ops = [n.op_type for n in m.graph.node]
        assert "ConvInteger" not in ops and "MatMulInteger" not in ops  # QDQ, not the dynamic path
        assert q["quantized_op_types"] == ["Conv"] and q["activation_type"] == "uint8"
        assert q["fp16_weights"]["casts_folded"]  # the float weights left are fp16-stored, folded at load
        # every Conv runs as onnxruntime's fused QLinearConv, none as a float Conv between Q/DQ
        n_conv = sum(1 for n in onnx.load(str(variant_bundle / g["file"])).graph.node if n.op_type == "Conv")
        assert q["qlinear_conv"] == n_conv > 0 and q["float_conv"] == 0, (name, q["qlinear_conv"], q["float_conv"])
        assert "MatMul" in ops or name.startswith("vae") or name == "env_encoder"  # attention MatMuls stay float


def test_calibration_spans_sigma(variant_bundle, calib_clip):
    """The UNets' calibration inputs are c_in·x_σ at every σ of the Karras schedule."""
    recs = precision.record_graph_inputs(variant_bundle, [calib_clip], steps=4, log=lambda *a: None)
    c_noise = sorted({float(r["c_noise"][0]) for r in recs["inverse_unet"]})
    from diffren.runtime.diffusion.edm import karras_sigmas

    b = load_bundle(variant_bundle)
    want = sorted(0.25 * np.log(karras_sigmas(4, b.sigma_min, b.sigma_max, b.rho)[:-1]))
    np.testing.assert_allclose(c_noise, want, rtol=1e-5)
    assert len(recs["inverse_unet"]) == 4 * len(GBUFFERS)


@pytest.mark.parametrize("prec", ["fp32", "fp16w", "int8"])
def test_each_precision_loads_and_runs(variant_bundle, calib_clip, prec):
    from diffren.runtime.io.formats import read_clip
    from diffren.runtime.pipelines.renderer import Renderer

    b = load_bundle(variant_bundle, threads=1, precision=prec)
    assert set(b.precisions.values()) == {prec} and not b.notes
    for name in b.entries:
        assert b.graph_file(name).name == (_graphs(variant_bundle)[name]["file"] if prec == "fp32"
                                           else f"{name}.{prec}.onnx")
    clip = read_clip(calib_clip)
    r = Renderer(b)
    gb = r.decompose(clip.buffers["rgb"], ["albedo", "normal"], steps=2, alpha=clip.buffers["alpha"])
    img = r.render({k: clip.buffers[k] for k in GBUFFERS}, clip.env, clip.cameras, steps=2)
    assert all(np.all(np.isfinite(v)) for v in gb.values()) and np.all(np.isfinite(img))


def _feeds(variant_bundle, calib_clip):
    recs = precision.record_graph_inputs(variant_bundle, [calib_clip], steps=2, log=lambda *a: None)
    return {g: r[len(r) // 2] for g, r in recs.items()}


def test_fp16w_is_fp32_compute_on_fp16_rounded_weights(variant_bundle, calib_clip, tmp_path):
    """fp16w ≡ the fp32 graph with its weights rounded to fp16: only the storage changed."""
    import onnx
    from onnx import numpy_helper

    feeds = _feeds(variant_bundle, calib_clip)
    b32 = load_bundle(variant_bundle, threads=1)
    b16 = load_bundle(variant_bundle, threads=1, precision="fp16w")
    for name, f in feeds.items():
        ref = b32.run(name, f)
        got = b16.run(name, f)
        m = onnx.load(str(b32.graph_file(name)))
        for init in m.graph.initializer:
            a = numpy_helper.to_array(init)
            if a.dtype == np.float32 and a.size >= precision.FP16W_MIN_ELEMENTS:
                init.CopyFrom(numpy_helper.from_array(a.astype(np.float16).astype(np.float32), init.name))
        for node in m.graph.node:
            if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
                a = numpy_helper.to_array(node.attribute[0].t)
                if a.dtype == np.float32 and a.size >= precision.FP16W_MIN_ELEMENTS:
                    node.attribute[0].t.CopyFrom(numpy_helper.from_array(a.astype(np.float16).astype(np.float32)))
        onnx.save(m, str(tmp_path / f"{name}.rounded.onnx"))
        rounded = precision.run_feeds(precision._session(tmp_path / f"{name}.rounded.onnx"), f)
        for k, x in zip(ref, rounded):
            scale = float(np.max(np.abs(ref[k])))
            assert float(np.max(np.abs(got[k] - x))) <= 1e-5 * max(scale, 1.0), (name, k)
            assert float(np.max(np.abs(got[k] - ref[k]))) <= FP16W_REL_TOL * scale, (name, k)


def test_int8_finite_and_within_tolerance(variant_bundle, calib_clip):
    feeds = _feeds(variant_bundle, calib_clip)
    b32 = load_bundle(variant_bundle, threads=1)
    b8 = load_bundle(variant_bundle, threads=1, precision="int8")
    for name, f in feeds.items():
        ref, got = b32.run(name, f), b8.run(name, f)
        for k in ref:
            assert np.all(np.isfinite(got[k])), (name, k)
            scale = float(np.max(np.abs(ref[k])))
            assert float(np.max(np.abs(got[k] - ref[k]))) <= INT8_REL_TOL * scale, (name, k)


def test_tampered_variant_is_refused(variant_bundle, tmp_path):
    b = shutil.copytree(variant_bundle, tmp_path / "b")
    f = b / "forward_unet.int8.onnx"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"forward_unet\.int8\.onnx.*sha256"):
        load_bundle(b, precision="int8")
    load_bundle(b, precision="fp16w")  # a variant that is not loaded is not read
    f.unlink()
    with pytest.raises(BundleError, match="missing"):
        load_bundle(b, precision="int8")


def test_missing_variant_falls_back_to_fp32_with_a_note(variant_bundle, tmp_path):
    b = shutil.copytree(variant_bundle, tmp_path / "b")
    m = json.loads((b / "manifest.json").read_text())
    del m["graphs"]["vae_decoder"]["variants"]["int8"]
    (b / "manifest.json").write_text(json.dumps(m))
    bun = load_bundle(b, precision="int8")
    assert bun.graph_precision("vae_decoder") == "fp32" and bun.graph_precision("forward_unet") == "int8"
    assert len(bun.notes) == 1 and "vae_decoder" in bun.notes[0] and "fp32" in bun.notes[0]
    mixed = load_bundle(b, precision={"forward_unet": "int8", "default": "fp16w"})
    assert mixed.graph_precision("forward_unet") == "int8" and mixed.graph_precision("vae_encoder") == "fp16w"
    with pytest.raises(BundleError, match="unknown precision"):
        load_bundle(b, precision="fp8")


def test_cli_precision_option(variant_bundle, calib_clip, tmp_path, capsys):
    from diffren.runtime.cli import main

    rc = main(["decompose", str(calib_clip), "--out", str(tmp_path / "o"), "--bundle", str(variant_bundle),
               "--precision", "int8", "--steps", "1", "--buffers", "albedo", "--threads", "1"])
    assert rc == 0, capsys.readouterr().err
    assert (tmp_path / "o" / "clip.json").is_file()


def test_fp16_compute_graph_builds_and_runs(variant_bundle, calib_clip, tmp_path):
    """True fp16 compute (measured in ``diffren bench``, not shipped): the converted graph runs,
    with fp32 I/O, and is close to fp32."""
    import onnx

    feeds = _feeds(variant_bundle, calib_clip)["vae_decoder"]
    src = variant_bundle / "vae_decoder.onnx"
    m = precision.fp16_compute_model(onnx.load(str(src)))
    onnx.save(m, str(tmp_path / "fp16.onnx"))
    got = precision.run_feeds(precision._session(tmp_path / "fp16.onnx"), feeds)[0]
    ref = precision.run_feeds(precision._session(src), feeds)[0]
    assert got.dtype == np.float32 and np.all(np.isfinite(got))
    assert float(np.max(np.abs(got - ref))) <= 0.05 * float(np.max(np.abs(ref)))


def test_fp16w_storage_bundle(tmp_path_factory, calib_clip):
    """`diffren export --storage fp16w`: every graph file is its fp16w form (about half the
    bytes, casts folded by onnxruntime), the manifest says so, int8 variants made from the
    fp32 graphs survive, and the pipeline's output stays within fp16 weight rounding of fp32."""
    if not real_export_available():
        pytest.skip("needs the training extras (export)")
    from diffren.export.cli import main

    base = tmp_path_factory.getbasetemp()
    fp32 = tiny_bundle(base)  # export_bundle(ckpt, verify=False): what `diffren export --no-verify` writes
    ckpt = base / "tiny_ckpt_0"
    half = tmp_path_factory.mktemp("st16") / "bundle"
    assert main(["--ckpt", str(ckpt), "--out", str(half), "--no-verify", "--storage", "fp16w", "--precision", "int8",
                 "--calib", str(calib_clip)]) == 0
    g32, g16 = _graphs(fp32), _graphs(half)
    assert set(g32) == set(g16)
    for name, e in g16.items():
        assert e["precision"] == "fp16w" and e["weights"] == "fp16" and e["storage"]["casts_folded"], name
        assert e["bytes"] == (half / e["file"]).stat().st_size < 0.75 * (fp32 / g32[name]["file"]).stat().st_size
        assert set(e["variants"]) == {"int8"} and (half / e["variants"]["int8"]["file"]).is_file()
        assert not (half / precision.variant_file(e["file"], "fp16w")).exists()
    b16 = load_bundle(half, threads=1)
    assert set(b16.precisions.values()) == {"fp16w"} and not b16.notes
    assert load_bundle(half, threads=1, precision="fp16w").precisions == b16.precisions
    rgb = read_clip(calib_clip).buffers["rgb"]
    ref = Renderer(load_bundle(fp32, threads=1)).decompose(rgb, ["albedo"], steps=2, seed=0)["albedo"]
    got = Renderer(b16).decompose(rgb, ["albedo"], steps=2, seed=0)["albedo"]
    assert np.all(np.isfinite(got)) and np.max(np.abs(got - ref)) < 0.05 and not np.array_equal(got, ref)


def _int8_conv_weights(path):
    """The int8 weight tensors of the QDQ Convs of graph ``path`` (DequantizeLinear of an int8 initializer)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    inits = {i.name: i for i in m.graph.initializer}
    out = []
    for n in m.graph.node:
        if n.op_type == "DequantizeLinear" and n.input[0] in inits:
            w = numpy_helper.to_array(inits[n.input[0]])
            if w.dtype == np.int8:
                out.append(w)
    return out


def test_int8_weights_fit_the_non_vnni_kernels(variant_bundle):
    """Without VNNI/AMX, onnxruntime's x86 int8 kernel sums pairs of u8 × s8 products in a
    saturating int16 (runtime/cpu.py). 7-bit weights (|w| ≤ 64) keep 2·255·64 = 32,640 below
    32,767, so the same file computes exactly on every x86 CPU: checked on every Conv weight."""
    from diffren.runtime.cpu import SAFE_WEIGHT_ABS

    for name, g in _graphs(variant_bundle).items():
        q = g["variants"]["int8"]
        assert q["weight_bits"] == 7 and q["reduce_range"], name
        ws = _int8_conv_weights(variant_bundle / q["file"])
        assert ws, name
        worst = max(int(np.max(np.abs(w.astype(np.int32)))) for w in ws)
        assert worst <= SAFE_WEIGHT_ABS, (name, worst)
        assert 2 * 255 * worst <= 32767


def test_int8_fused_kernels_compute_the_qdq_graph(variant_bundle, calib_clip):
    """The fused QLinearConv kernels of this CPU against the QDQ graph's own definition
    (optimisations off: QuantizeLinear/DequantizeLinear around float Convs, i.e. the
    quantisation simulated in float). Integer accumulation is exact, so the two differ only
    by requantisation rounding (≤ 1 LSB per layer); an int16 saturation would differ by
    the signal itself. Criterion: the kernel error is a small fraction of the quantisation
    error the variant has against fp32 anyway."""
    import onnxruntime as ort

    feeds = _feeds(variant_bundle, calib_clip)
    b32 = load_bundle(variant_bundle, threads=1)
    for name, f in feeds.items():
        path = variant_bundle / _graphs(variant_bundle)[name]["variants"]["int8"]["file"]
        sims = []
        for level in (ort.GraphOptimizationLevel.ORT_DISABLE_ALL, ort.GraphOptimizationLevel.ORT_ENABLE_ALL):
            so = ort.SessionOptions()
            so.graph_optimization_level = level
            so.intra_op_num_threads = 1
            s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
            ins = {i.name for i in s.get_inputs()}
            sims.append(s.run(None, {k: v for k, v in f.items() if k in ins}))
        ref = b32.run(name, f)
        for k, (sim, fused, r) in enumerate(zip(*sims, ref.values())):
            quant_err = float(np.sqrt(np.mean((sim - r) ** 2)))
            kernel_err = float(np.sqrt(np.mean((fused - sim) ** 2)))
            assert kernel_err <= 0.5 * quant_err + 1e-6 * float(np.max(np.abs(r))), (name, k, kernel_err, quant_err)


def test_int8_with_8bit_weights_is_refused_without_vnni(variant_bundle, tmp_path, monkeypatch):
    """A bundle whose int8 variants have full-range weights (older exports: no weight_bits)
    loads where the CPU has VNNI and is refused with a clear message where it has not."""
    b = shutil.copytree(variant_bundle, tmp_path / "b")
    m = json.loads((b / "manifest.json").read_text())
    for g in m["graphs"].values():
        g["variants"]["int8"].pop("weight_bits", None)
    (b / "manifest.json").write_text(json.dumps(m))
    monkeypatch.setenv("DIFFREN_CPU_FLAGS", "sse2 avx2 avx512f avx512bw avx512_vnni")
    load_bundle(b, precision="int8")
    monkeypatch.setenv("DIFFREN_CPU_FLAGS", "sse2 avx2 avx512f avx512bw avx512cd avx512dq avx512vl")
    with pytest.raises(BundleError, match=r"8-bit weights.*saturate.*VNNI"):
        load_bundle(b, precision="int8")
    load_bundle(b, precision="fp16w")  # the other precisions are unaffected
    load_bundle(variant_bundle, precision="int8")  # 7-bit weights: fine on the same CPU
