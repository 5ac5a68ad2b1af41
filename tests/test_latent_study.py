"""experiments/latent_space_study.py on tiny configs (2 steps), and the study-only VAE escape."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]


def _study():
    spec = importlib.util.spec_from_file_location("latent_space_study", ROOT / "experiments" / "latent_space_study.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_contract_check_holds_and_study_escape_is_explicit(tmp_path):
    from diffren.train.checkpoint import load_checkpoint, save_checkpoint
    from diffren.train.vae import VAE, StudyVAEConfig, VAEConfig

    with pytest.raises(ValueError, match="latent_channels"):
        VAEConfig(latent_channels=8)
    with pytest.raises(ValueError, match="downsampling"):
        VAEConfig(channel_mult=(1, 2, 2))
    cfg = StudyVAEConfig(base_channels=8, channel_mult=(1, 2, 2), latent_channels=8, mid_attention=False)
    vae = VAE(cfg)
    mean, _ = vae.encode(torch.zeros(1, 3, 32, 32))
    assert tuple(mean.shape) == (1, 8, 8, 8)  # 4× down, 8 channels
    assert tuple(vae.decode(mean).shape) == (1, 3, 32, 32)
    # a checkpoint of a study VAE cannot be loaded (so not exported or bundled): the registry rebuilds a VAEConfig
    save_checkpoint(tmp_path, "vae", vae, cfg)
    with pytest.raises(ValueError):
        load_checkpoint(tmp_path, "vae")


def test_study_core_functions_tiny(tmp_path):
    S = _study()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    images = np.tanh(rng.normal(size=(6, 3, 32, 32))).astype(np.float32)
    eval_images = np.tanh(rng.normal(size=(2, 3, 32, 32))).astype(np.float32)
    s = S.TrainSettings(steps=2, batch=2, crop=16, eval_every=1, log_every=1)
    tiny = {"base_channels": 8, "mid_attention": False}
    results = [S.run_candidate(k, images, eval_images, s, tmp_path / "work", vae_over=tiny, unet_small=True,
                               unet_steps=1, frame=32, log=lambda m: None) for k in S.CANDIDATES]
    S.interleaved_timings(results, rounds=1, small=True, vae_over=tiny, frame=32, log=lambda m: None)
    assert all(r["timing_rounds"] == 1 and "timing_first_pass" in r for r in results)
    shapes = {r["key"]: tuple(r["latent_shape"]) for r in results}
    assert shapes == {"8x4": (4, 4, 4), "8x8": (4, 4, 8), "4x4": (8, 8, 4)}  # of 32² frames
    for r in results:
        assert np.isfinite(r["psnr"]) and len(r["psnr_curve"]) == 2 and len(r["loss_curve"]) == 2
        assert r["vae_time"]["ms_per_frame"] > 0
        for mode in ("forward", "inverse"):
            assert r["unet"][mode]["train_s_per_step"] > 0 and r["unet"][mode]["infer_ms_per_step"] > 0
    # same settings → reused, not retrained
    again = S.run_candidate("8x4", images, eval_images, s, tmp_path / "work", vae_over=tiny, unet_small=True,
                            unet_steps=1, frame=32, log=lambda m: None)
    assert again["psnr"] == results[0]["psnr"]
    meta = {"command": "test", "data": "d", "eval_data": "e", "train_clips": 1, "train_images": 6, "eval_clips": 1,
            "eval_frames": 2, "eval_images": 2, "train": results[0]["settings"]["train"], "threads": 1,
            "torch": torch.__version__, "cpu_flags": S.cpu_flags()}
    doc = S.write_report(results, None, meta, tmp_path / "ls.md", tmp_path / "ls.json")
    assert doc["recommendation"]["choice"] in S.CANDIDATES
    md = (tmp_path / "ls.md").read_text()
    assert "8×8×4" in md and "CPU flags" in md and "Recommendation" in md
    assert json.loads((tmp_path / "ls.json").read_text())["recommendation"]["choice"] == doc["recommendation"]["choice"]
