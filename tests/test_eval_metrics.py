"""Metrics of issue 12 in runtime/evaluate.py: grey-albedo colour cast, scale/shift-invariant
depth, and the cycle check of `diffren eval`."""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.eval.evaluate import evaluate_split, gbuffer_scores, to_markdown
from test_precision import make_full_clip


def _gt(H=16, W=16):
    a = np.ones((1, H, W, 1), np.float32)
    rng = np.random.default_rng(0)
    n = rng.normal(size=(1, H, W, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return {"albedo": np.full((1, H, W, 3), 0.6, np.float32), "normal": n,
            "depth": (2 + rng.random((1, H, W, 1))).astype(np.float32),
            "roughness": np.full((1, H, W, 1), 0.5, np.float32), "metallic": np.zeros((1, H, W, 1), np.float32)}, a


def test_albedo_flicker_and_partial_buffers():
    gt, a = _gt()
    gt2 = {k: np.concatenate([v, v]) for k, v in gt.items()}  # a static scene: the truth does not change
    a2 = np.concatenate([a, a])
    sc = gbuffer_scores(gt2, gt2, a2)
    assert sc["albedo_flicker"] == sc["albedo_flicker_gt"] == 0.0
    noisy = dict(gt2, albedo=gt2["albedo"] * np.float32([[[[1.0]]], [[[0.8]]]]))  # the estimate changes
    sc = gbuffer_scores(noisy, gt2, a2)
    assert sc["albedo_flicker"] > 0.05 and sc["albedo_flicker_gt"] == 0.0
    only = gbuffer_scores({"roughness": gt2["roughness"]}, gt2, a2)  # no albedo: no albedo metrics, no error
    assert set(only) == {"roughness_rmse"}


def test_perfect_and_affine_depth_and_colour_cast():
    gt, a = _gt()
    sc = gbuffer_scores(gt, gt, a)
    assert sc["albedo_grey_chroma"] < 1e-6 and sc["depth_si_rmse"] < 1e-6
    rel = dict(gt, depth=(0.5 * gt["depth"] + 1.0))  # relative depth: any scale and shift is free
    assert gbuffer_scores(rel, gt, a)["depth_si_rmse"] < 1e-5
    purple = dict(gt, albedo=gt["albedo"] * np.float32([1.0, 0.7, 1.0]))  # the cast issue 12 reports
    assert gbuffer_scores(purple, gt, a)["albedo_grey_chroma"] > 0.1
    colourful = dict(gt, albedo=np.broadcast_to(np.float32([0.8, 0.1, 0.1]), gt["albedo"].shape).copy())
    assert np.isnan(gbuffer_scores(colourful, colourful, a)["albedo_grey_chroma"])  # no grey pixels: undefined


def test_constant_predictor_scores():
    from diffren.runtime.eval.evaluate import constant_gbuffers

    c = constant_gbuffers((2, 4, 4))
    a = np.ones((2, 4, 4, 1), np.float32)
    gt = dict(c, metallic=np.ones_like(c["metallic"]), roughness=np.full_like(c["roughness"], 0.25),
              normal=np.broadcast_to(np.float32([0.0, 1.0, 0.0]), c["normal"].shape).copy())
    sc = gbuffer_scores(c, gt, a)
    assert sc["metallic_rmse"] == pytest.approx(1.0) and sc["roughness_rmse"] == pytest.approx(0.25)
    assert sc["normal_angular_deg"] == pytest.approx(90.0, abs=1e-3)
    assert gbuffer_scores(c, c, a)["albedo_psnr"] > 60  # grey 0.5 (sRGB) against itself


def test_eval_reports_the_cycle_check(tmp_path, bundle_dir):
    from diffren.runtime.models.bundle import load_bundle
    from diffren.runtime.pipelines.renderer import Renderer

    split = tmp_path / "split"
    make_full_clip(split / "clip_00000", seed=2, frames=2, height=32, width=32)
    make_full_clip(split / "clip_00000.relit", seed=3, frames=2, height=32, width=32)  # a relit twin
    r = evaluate_split(split, Renderer(load_bundle(bundle_dir, threads=1)), tmp_path / "out", steps=1,
                       image_variant=True, progress=False)
    assert {"Ours (image)", "Ours (det., image)"} <= set(r["table3_inverse"])  # the per-frame variants
    assert "Ours (det., mirror ensemble)" in r["table3_inverse"]  # and the test-time mirror ensemble
    raw, det = r["table3_inverse"]["Ours (det., no edge refinement)"], r["table3_inverse"]["Ours (det.)"]
    assert raw["normal_angular_deg"] != det["normal_angular_deg"]  # the default refines; that row does not
    from diffren.runtime.eval.evaluate import CONSTANT_PREDICTOR

    assert CONSTANT_PREDICTOR in r["table3_inverse"]  # the reference that ignores the image
    # Table 2: the default (det.) decomposition relit by us and by the classic renderers, same buffers
    assert {"Ours", "Ours (det. buffers)", "SplitSum (det. buffers)", "SSRT (det. buffers)"} <= set(r["table2_relighting"])
    assert all(np.isfinite(v["psnr"]) for v in r["table2_relighting"].values())
    cyc = r["table4_cycle"]["Ours (det. → fast)"]
    assert np.isfinite(cyc["psnr"]) and "depth_si_rmse" in r["table3_inverse"]["Ours (det.)"]
    assert "Cycle check" in to_markdown(r) and (tmp_path / "out" / "eval.md").is_file()
    import cv2

    grid = cv2.imread(str(tmp_path / "out" / "grid_clip_00000.png"))
    assert grid.shape == (32 * (4 + 2 * 4), 32 * 2, 3)  # truth, ours, split-sum, SSRT; truth + det. of 4 buffers
