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

from runtime.bundle import DEFAULT_BUNDLE, load_bundle
from runtime.evaluate import gbuffer_scores, image_scores
from runtime.formats import GBUFFERS, read_clip
from runtime.pipeline import Renderer

SAMPLE = DEFAULT_BUNDLE.parent / "sample_clip"

#: Floors: measured on the sample clip at export (2026-12-13: det. normals 17.0° full VAE /
#: 18.3° tiny, albedo si-PSNR 18.3 / 18.1 dB; Euler × 4 render 16.95 / 16.65 dB), minus a margin
#: of about 1.5 dB / 3° for other CPUs' rounding and small re-exports.
FLOORS = {
    "det_normal_deg_max": 20.0,
    "det_tiny_normal_deg_max": 21.5,
    "det_albedo_si_psnr_min": 16.5,
    "render_euler4_psnr_min": 15.5,
    "render_euler4_tiny_psnr_min": 15.2,
}


@pytest.fixture(scope="module")
def shipped():
    return load_bundle(threads=2)


@pytest.fixture(scope="module")
def clip():
    return read_clip(SAMPLE)


def test_shipped_bundle_loads_with_its_optional_graphs(shipped):
    for g in ("inverse_unet_det", "vae_encoder_tiny", "vae_decoder_tiny"):
        assert shipped.has_graph(g), g
    assert set(shipped.precisions.values()) <= {"fp32", "fp16w"}
    training = shipped.manifest["training"]
    # the tiny VAE was distilled into the latent space of the full VAE's (frozen) encoder
    assert training["vae_tiny"]["latent_id"] == training["vae"]["latent_id"]
    assert training["vae_tiny"]["latent_scale"] == training["vae"]["latent_scale"] == shipped.latent_scale


@pytest.mark.parametrize("vae, key", [("full", "det_normal_deg_max"), ("tiny", "det_tiny_normal_deg_max")])
def test_det_decompose_quality_floor(shipped, clip, vae, key):
    b = clip.buffers
    est = Renderer(shipped, vae=vae).decompose(b["rgb"], GBUFFERS, det=True, alpha=b["alpha"])
    sc = gbuffer_scores(est, {k: b[k] for k in GBUFFERS}, b["alpha"])
    assert all(np.all(np.isfinite(v)) for v in est.values())
    assert sc["normal_angular_deg"] <= FLOORS[key], sc
    assert sc["albedo_si_psnr"] >= FLOORS["det_albedo_si_psnr_min"], sc


@pytest.mark.parametrize("vae, key", [("full", "render_euler4_psnr_min"), ("tiny", "render_euler4_tiny_psnr_min")])
def test_render_quality_floor(shipped, clip, vae, key):
    b = clip.buffers
    gb = dict({k: b[k] for k in GBUFFERS}, alpha=b["alpha"])
    img = Renderer(shipped, vae=vae).render(gb, clip.env, clip.cameras, clip.env_to_world, steps=4, seed=0)
    sc = image_scores(img, b["rgb"], b["alpha"])
    assert sc["psnr"] >= FLOORS[key], sc
