"""``diffren bench`` (export/bench/) on the tiny bundle with its fp16w / int8 variants."""
from __future__ import annotations

import json
import shutil
import time

import numpy as np
import pytest

pytest.importorskip("onnx")
precision = pytest.importorskip("diffren.export.precision")

from test_precision import make_full_clip  # noqa: E402

#: The quick bench on one 2-frame clip must finish within this (measured ~20–30 s with
#: torch and OpenVINO on a 2-core machine busy with training; 30 s is the target unloaded).


@pytest.fixture(scope="module")
def bench_inputs(tmp_path_factory, bundle_dir):
    root = tmp_path_factory.mktemp("bench")
    split = root / "split"
    make_full_clip(split / "clip_00000", seed=5, frames=2, height=64, width=64)
    make_full_clip(split / "clip_00000.relit", seed=6, frames=2, height=64, width=64)  # another light
    bundle = shutil.copytree(bundle_dir, root / "bundle")
    precision.make_variants(bundle, ("fp16w", "int8"), [split / "clip_00000"], calib_steps=2, log=lambda *a: None)
    return bundle, split


def test_quick_bench_writes_table_json_and_plot(bench_inputs, tmp_path):
    import cv2

    from diffren.runtime.cli import main

    bundle, split = bench_inputs
    out = tmp_path / "out"
    # no wall-clock assertion: tests check correctness, not time (machines and their load differ)
    rc = main(["bench", str(split), "--bundle", str(bundle), "--out", str(out), "--quick", "--threads", "1",
               "--label", "test run"])
    assert rc == 0
    r = json.loads((out / "bench.json").read_text())
    md = (out / "BENCH.md").read_text()
    img = cv2.imread(str(out / "bench.png"))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 300
    assert r["precisions"] == ["fp32", "fp16w", "int8"] and r["clips"] == 1 and r["frames"] == 2
    seen = {(x["task"], x["precision"], x["sampler"], x["steps"]) for x in r["ladder"]}
    for task in ("decompose", "render", "relight"):
        for p in ("fp32", "fp16w", "int8"):
            for n in (1, 2):
                assert (task, p, "euler", n) in seen, (task, p, n)
    assert ("render", "classic", "splitsum", 0) in seen and ("render", "classic", "ssrt", 0) in seen
    assert ("decompose", "fp32", "det", 1) in seen  # the tiny bundle has the one-step model
    assert r["vaes"] == ["full", "tiny"] and ("relight", "fp32+tiny", "det+euler1", 1) in seen
    vg = r["vae_graphs"]
    assert set(vg["graphs"]) == {"vae_encoder", "vae_decoder", "vae_encoder_tiny", "vae_decoder_tiny"}
    assert all(t["median_s"] > 0 and t["gflop"] > 0 and t["unet_steps"] > 0 for t in vg["graphs"].values())
    assert "## VAE graphs" in md
    for x in r["ladder"]:
        assert x["seconds"] > 0 and np.isfinite(x["seconds"])
        key = "albedo_si_psnr" if x["task"] == "decompose" else "psnr"
        assert np.isfinite(x[key]), x
        if x["task"] == "relight":
            assert x["target"] == "relit twin"
    step = r["step"]
    assert step["flops"]["total_macs"] > 0 and not step["flops"]["unresolved"]
    assert set(step["ort"]) == {"fp32", "fp16w", "int8"}
    assert all(t["gflops"] > 0 for t in step["ort"].values())
    assert r["gemm_peak"]["peak_gflops"] > 0
    assert step["true_fp16"] is not None and step["true_fp16"]["casts_in_graph"] > 0
    assert {"dynamic (shipped)", "override B,F,h,w", "io binding (preallocated output)"} <= set(step["session_tuning"])
    try:
        import torch  # noqa: F401
        assert step["torch"]["max_abs_diff_vs_ort"] < 1e-3  # the same graph, executed by torch
    except ImportError:
        assert any("torch" in n for n in step["notes"])
    try:
        import openvino  # noqa: F401
        assert step["openvino"]["fp32"]["max_abs_diff_vs_ort_fp32"] < 1e-3
    except ImportError:
        assert any("OpenVINO" in n for n in step["notes"])
    assert all(v > 0 for v in r["peak_rss_mb"].values())
    assert "## decompose" in md and "## One denoiser step" in md and "test run" in md


def test_cv2_plot_backend(bench_inputs, tmp_path):
    """The plot without matplotlib (OpenCV drawing) from a result dict."""
    import cv2

    from diffren.export.bench import plot

    r = {"ladder": [
        {"task": "render", "precision": p, "sampler": "euler", "steps": n, "resolution": 64, "seconds": 0.01 * n * k,
         "psnr": 20.0 + n + k} for k, p in enumerate(("fp32", "fp16w", "int8"), 1) for n in (1, 4)]
        + [{"task": "decompose", "precision": "fp32", "sampler": "det", "steps": 1, "resolution": 64,
            "seconds": 0.02, "albedo_si_psnr": 15.0}]}
    assert plot(r, tmp_path / "p.png", "cv2") == "cv2"
    img = cv2.imread(str(tmp_path / "p.png"))
    assert img is not None and img.shape[1] >= 800 and (img < 250).any()


def test_bench_bad_arguments(bench_inputs, tmp_path, capsys):
    from diffren.runtime.cli import main

    bundle, split = bench_inputs
    assert main(["bench", str(split), "--bundle", str(bundle), "--out", str(tmp_path / "o"), "--precisions", "fp8"]) == 1
    assert "unknown precision" in capsys.readouterr().err
    assert main(["bench", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 1


def test_buffer_batch_feeds_the_det_models_pixel_condition(head_bundle):
    """The shipped det. model reads the frames beside the RGB latent (manifest det_pixel_channels): the
    bench's per-graph timing must feed it that condition, as decompose does (it fed the latent alone and
    `diffren bench` failed on the shipped bundle)."""
    from diffren.export.bench import bench_buffer_batch
    from diffren.runtime.models.bundle import load_bundle

    assert load_bundle(head_bundle).det_pixel_channels  # the case this test is about
    rgb = (np.random.default_rng(0).random((2, 40, 24, 3)) * 2).astype(np.float32)
    out = bench_buffer_batch(head_bundle, rgb, threads=1, repeats=1)
    graphs = {r["graph"] for r in out["rows"]}
    assert graphs == {"inverse_unet", "inverse_unet_det"}
    assert all(r["median_s"] > 0 for r in out["rows"])
