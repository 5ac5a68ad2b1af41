"""The shipped bundle (runtime/assets/bundle) on the shipped held-out sample clip.

Regression floors for the trained models users get: each floor is the value measured on
this clip when the bundle was exported (runtime/assets/bundle/TRAINING.md), loosened by a
margin; a re-export that makes the models worse than that fails here. The sample clip is
held out from training (eval split, seed 900000). Also: the bundle loads with every
checksum, and the tiny VAE and the fp16 weight storage are what the manifest says.
"""
from __future__ import annotations

import numpy as np
import pytest

from diffren.runtime.models.bundle import DEFAULT_BUNDLE, load_bundle
from diffren.runtime.eval.evaluate import gbuffer_scores, image_scores
from diffren.runtime.io.formats import GBUFFERS, read_clip
from diffren.runtime.pipelines.renderer import Renderer

SAMPLE = DEFAULT_BUNDLE.parent / "sample_clip"

#: Floors: measured on the sample clip at export, minus a margin of about 1.5 dB / 3° for other
#: CPUs' rounding and small re-exports. Stage 3 (2026-12-16): det. normals 11.1° full VAE, albedo
#: si-PSNR 17.6–18.6 dB; Euler × 4 render through the VAE 17.2–17.8 dB. Stage 4 (2026-12-16, exposure
#: normalisation + guided decoders): det. normals 11.0° full VAE / 11.9° tiny per-buffer / 12.0°
#: tiny joint / 11.7° tiny guided, albedo si-PSNR 18.2–20.6 dB; Euler × 4 render 31.3 dB through the
#: guided decoder (the default), 17.2 dB through the tiny VAE's decoder. The pixel network (the default
#: estimator since 2026-12-24), with the clip's cameras: campaign step 6000 normals 5.28°, albedo si-PSNR
#: 20.68 dB; step 10000 5.28°, 20.64 dB; step 16000 4.52°, 22.21 dB; step 18000 4.48°, 22.69 dB; step 24000
#: 3.91°, 23.52 dB; step 32000 3.79°, 23.51 dB (2026-12-24, AVX-512); step 42000 3.45°, 23.51 dB; step 44000
#: (shipped) 3.53°, 23.58 dB (2026-12-25, AVX-512). The guided decoder fine-tuned on v3 scenes (WiSE-FT,
#: 2026-12-25): Euler × 4 render 34.47 dB (the decoder before it: 34.44 dB).
FLOORS = {
    "det_normal_deg_max": 14.5,
    "det_tiny_normal_deg_max": 15.0,
    "det_joint_normal_deg_max": 15.0,
    "det_guided_normal_deg_max": 14.7,
    "det_albedo_si_psnr_min": 16.3,
    "pixel_normal_deg_max": 7.5,
    "pixel_albedo_si_psnr_min": 20.7,
    "render_euler4_psnr_min": 16.3,
    "render_euler4_tiny_psnr_min": 15.7,
    "render_euler4_guided_psnr_min": 29.5,
}


@pytest.fixture(scope="module")
def shipped():
    return load_bundle(threads=2)


@pytest.fixture(scope="module")
def clip():
    return read_clip(SAMPLE)


def test_shipped_bundle_loads_with_its_optional_graphs(shipped):
    for g in ("inverse_unet_det", "vae_encoder_tiny", "vae_decoder_tiny", "gbuffer_decoder", "guided_decoder",
              "guided_gbuffer_decoder", "pixel_inverse"):
        assert shipped.has_graph(g), g
    r = Renderer(shipped)
    assert r.gbuffer_decoder == "guided" and r.frame_decoder == "guided"  # stage 4's decoders are the defaults
    assert r.decomposer.auto_estimator() == "pixel"  # the full-resolution network is the default estimator
    assert r.exposure_reference > 0 and r.decomposer.exposure_reference > 0
    assert set(shipped.precisions.values()) <= {"fp32", "fp16w"}
    training = shipped.manifest["training"]
    # the tiny VAE was distilled into the latent space of the full VAE's (frozen) encoder
    assert training["vae_tiny"]["latent_id"] == training["vae"]["latent_id"]
    assert training["vae_tiny"]["latent_scale"] == training["vae"]["latent_scale"] == shipped.latent_scale
    assert training["gbuffer_decoder"]["latent_id"] == training["vae"]["latent_id"]


@pytest.mark.parametrize("vae, decoder, key", [("full", None, "det_normal_deg_max"),
                                                ("tiny", "per-buffer", "det_tiny_normal_deg_max"),
                                                ("tiny", "joint", "det_joint_normal_deg_max"),
                                                ("tiny", "guided", "det_guided_normal_deg_max")])
def test_det_decompose_quality_floor(shipped, clip, vae, decoder, key):
    b = clip.buffers
    est = Renderer(shipped, vae=vae, gbuffer_decoder=decoder).decompose(b["rgb"], GBUFFERS, det=True, alpha=b["alpha"],
                                                                        estimator="latent")
    sc = gbuffer_scores(est, {k: b[k] for k in GBUFFERS}, b["alpha"])
    assert all(np.all(np.isfinite(v)) for v in est.values())
    assert sc["normal_angular_deg"] <= FLOORS[key], sc
    assert sc["albedo_si_psnr"] >= FLOORS["det_albedo_si_psnr_min"], sc


def test_pixel_decompose_quality_floor(shipped, clip):
    """The default estimator (the full-resolution network, with the clip's cameras: the multi-view hint and
    the level floor) on the sample clip."""
    b = clip.buffers
    est = Renderer(shipped).decompose(b["rgb"], GBUFFERS, det=True, alpha=b["alpha"], cameras=clip.cameras)
    sc = gbuffer_scores(est, {k: b[k] for k in GBUFFERS}, b["alpha"])
    assert all(np.all(np.isfinite(v)) for v in est.values())
    assert sc["normal_angular_deg"] <= FLOORS["pixel_normal_deg_max"], sc
    assert sc["albedo_si_psnr"] >= FLOORS["pixel_albedo_si_psnr_min"], sc


@pytest.mark.parametrize("vae, frame_decoder, key", [("full", "vae", "render_euler4_psnr_min"),
                                                      ("tiny", "vae", "render_euler4_tiny_psnr_min"),
                                                      ("tiny", "guided", "render_euler4_guided_psnr_min")])
def test_render_quality_floor(shipped, clip, vae, frame_decoder, key):
    b = clip.buffers
    gb = dict({k: b[k] for k in GBUFFERS}, alpha=b["alpha"])
    img = Renderer(shipped, vae=vae, frame_decoder=frame_decoder).render(gb, clip.env, clip.cameras, clip.env_to_world,
                                                                         steps=4, seed=0)
    sc = image_scores(img, b["rgb"], b["alpha"])
    assert sc["psnr"] >= FLOORS[key], sc


def _reproduce(names, tmp_path):
    """The shipped graphs are what this code exports from the weights they hold: recover the
    checkpoints (train/recover.py) and re-export them as the bundle stores them (fp16w),
    bit for bit in outputs (recover's own check), with torch parity recorded."""
    pytest.importorskip("torch")
    from diffren.train.recover import recover_checkpoints

    names = [n for n in names if n in load_bundle().manifest["training"]]
    report = recover_checkpoints(DEFAULT_BUNDLE, tmp_path / "ckpt", names, log=lambda *a: None)
    assert set(report) == set(names)
    for name, graphs in report.items():
        for g, rec in graphs.items():
            assert rec["rel_err"] <= 1e-6, (name, g, rec)
            assert rec["torch_rel_err"] <= 1e-3, (name, g, rec)  # fp16 constants of the trace only


def test_shipped_small_graphs_reproduce_from_their_weights(tmp_path):
    _reproduce(["vae_tiny", "env_encoder", "gbuffer_decoder", "guided_decoder", "guided_gbuffer_decoder",
                "pixel_inverse"], tmp_path)


@pytest.mark.slow
def test_every_shipped_graph_reproduces_from_its_weights(tmp_path):
    _reproduce(list(load_bundle().manifest["training"]), tmp_path)
