"""export/: torch vs onnxruntime parity per graph at several shapes, the bundle, its manifest, the CLI.

Tolerance: fp32 graphs must match torch to PARITY_REL_TOL (1e-4) of the output's max |value|
(DESIGN §7 cites 1e-4…1e-5 for UNets, 3e-4 for VAEs; here ~1e-6 is typical).
"""
import json
import warnings

import numpy as np
import pytest
import torch

from diffren.export.bundle import PARITY_REL_TOL, ExportError, export_bundle, load_models, make_tiny_checkpoints
from diffren.export.cli import main as export_main
from diffren.export.manifest import sha256_file
from diffren.export.onnx_export import parity
from diffren.runtime.contract import BUNDLE_FORMAT, GRAPH_NAMES, base_graph, graph_inputs, graph_outputs
from diffren.runtime.io.formats import CLIP_FORMAT, GBUFFERS
from diffren.train.checkpoint import load_checkpoint, save_checkpoint

torch.set_num_threads(1)

#: (B, F, h, w) latent shapes: F = 1, B ≠ F, odd level sizes (6 → 3 → 2), non-square.
SHAPES = [(1, 1, 4, 4), (2, 3, 6, 10), (3, 2, 8, 4)]


@pytest.fixture(scope="module")
def ckpt_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    make_tiny_checkpoints(d, seed=0, with_det=True, with_tiny_vae=True)
    return d


@pytest.fixture(scope="module")
def bundle(ckpt_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("bundles") / "bundle"
    manifest = export_bundle(ckpt_dir, out, log=lambda s: None)
    return out, manifest


GRAPH_CKPT = {"vae_encoder": ("vae", "vae"), "vae_decoder": ("vae", "vae"), "env_encoder": ("env_encoder", "env_encoder"),
              "inverse_unet": ("inverse", "unet"), "forward_unet": ("forward", "unet"),
              "inverse_unet_det": ("inverse_det", "unet"), "vae_encoder_tiny": ("vae_tiny", "vae"),
              "vae_decoder_tiny": ("vae_tiny", "vae")}


@pytest.mark.parametrize("graph", list(GRAPH_CKPT))
def test_graph_parity(graph, ckpt_dir, bundle):
    """Each graph of the exported bundle against its torch model, at every shape in SHAPES."""
    ckpt, role = GRAPH_CKPT[graph]
    models = {role: load_checkpoint(ckpt_dir, ckpt)[0]}
    path = bundle[0] / f"{graph}.onnx"
    for rec in parity(path, graph, models, shapes=SHAPES):
        assert rec["max_abs_ref"] > 1e-2, rec  # a non-trivial output
        assert rec["rel_err"] <= PARITY_REL_TOL, (graph, rec)


def test_bundle_manifest(bundle, ckpt_dir):
    out, m = bundle
    assert m == json.loads((out / "manifest.json").read_text())
    assert m["format"] == BUNDLE_FORMAT and m["clip_format"] == CLIP_FORMAT
    assert m["gbuffers"] == list(GBUFFERS) and m["env_encodings"] == ["ldr", "log", "dir"]
    assert m["env_levels"] == 3 and m["train_resolution"] == [128, 128] and m["train_frames"] == 8
    assert m["sigma_data"] == 0.5 and m["sigma_max"] == 80.0 and m["rho"] == 7.0
    vae_extra = load_checkpoint(ckpt_dir, "vae")[2]
    assert m["latent_scale"] == vae_extra["latent_scale"] != 1.0
    assert set(m["graphs"]) == set(GRAPH_NAMES) | {"inverse_unet_det", "vae_encoder_tiny", "vae_decoder_tiny"}
    for name, g in m["graphs"].items():
        assert (out / g["file"]).is_file() and g["sha256"] == sha256_file(out / g["file"])
        assert g["precision"] == "fp32"
        base = "inverse_unet" if name == "inverse_unet_det" else name
        assert [i["name"] for i in g["inputs"]] == graph_inputs(base, 3)
        assert [o["name"] for o in g["outputs"]] == graph_outputs(base, 3)
    inv = m["graphs"]["inverse_unet"]
    assert inv["inputs"][0]["shape"] == ["B", "F", 4, "h", "w"] and inv["inputs"][3]["dtype"] == "int64"
    assert m["graphs"]["vae_encoder"]["outputs"][0]["shape"] == ["N", 4, "h", "w"]
    assert m["graphs"]["forward_unet"]["inputs"][2]["shape"] == ["B", "F", 25, "h", "w"]
    assert m["graphs"]["env_encoder"]["outputs"][2]["shape"][3:] == ["h_2", "w_2"]
    assert m["training"]["inverse"]["seed"] == 0 and m["training"]["forward"]["class"] == "SpatioTemporalUNet"
    assert all(r["rel_err"] <= PARITY_REL_TOL for r in m["export_parity"].values())
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary left


def test_bundle_runs_a_denoising_step(bundle):
    """The exported forward graph drives one EDM step from the runtime side (numpy + ORT)."""
    import onnxruntime as ort

    from diffren.runtime.diffusion.edm import precondition

    out, m = bundle
    env = ort.InferenceSession(str(out / "env_encoder.onnx"), providers=["CPUExecutionProvider"])
    fwd = ort.InferenceSession(str(out / "forward_unet.onnx"), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feats = env.run(None, {"env": rng.standard_normal((1, 2, 12, 4, 6)).astype(np.float32)})
    c_skip, c_out, c_in, c_noise = precondition(np.array([10.0]))
    x = rng.standard_normal((1, 2, 4, 4, 6)) * 10
    inputs = {"x": (c_in * x).astype(np.float32), "c_noise": c_noise.astype(np.float32),
              "cond": rng.standard_normal((1, 2, 25, 4, 6)).astype(np.float32)}
    inputs.update({f"env_feat_{k}": f for k, f in enumerate(feats)})
    (F_x,) = fwd.run(None, inputs)
    D = c_skip * x + c_out * F_x
    assert D.shape == x.shape and np.all(np.isfinite(D))


def test_cli(ckpt_dir, tmp_path, capsys):
    assert export_main(["--ckpt", str(ckpt_dir), "--out", str(tmp_path / "b")]) == 0
    printed = capsys.readouterr().out
    assert "forward_unet: max |onnx − torch|" in printed and (tmp_path / "b" / "manifest.json").is_file()
    assert export_main(["export", "--ckpt", str(tmp_path / "nope"), "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a directory" in err
    assert not (tmp_path / "c").exists()


def test_missing_latent_scale_warns_and_mismatch_fails(tmp_path):
    make_tiny_checkpoints(tmp_path, seed=1)
    vae, cfg, extra = load_checkpoint(tmp_path, "vae")
    extra.pop("latent_scale")
    save_checkpoint(tmp_path, "vae", vae, cfg, extra)
    with pytest.warns(UserWarning, match="latent_scale"):
        m = export_bundle(tmp_path, tmp_path / "b", verify=False)
    assert m["latent_scale"] == 1.0 and "inverse_unet_det" not in m["graphs"]
    # an env encoder whose widths do not match the forward UNet's cross-attention
    from diffren.export.bundle import randomize_
    from diffren.train.env_encoder import EnvEncoder, EnvEncoderConfig

    bad = EnvEncoderConfig(channels=(8, 16, 8))
    save_checkpoint(tmp_path, "env_encoder", randomize_(EnvEncoder(bad), torch.Generator()), bad, {})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ExportError, match="env_encoder channels"):
            export_bundle(tmp_path, tmp_path / "c", verify=False)
    assert not (tmp_path / "c").exists()
    assert set(load_models(tmp_path)) == {"vae", "env_encoder", "inverse", "forward"}


@pytest.mark.parametrize("graph", [g for g in GRAPH_CKPT if g != "inverse_unet_det"])
def test_default_config_parity(graph, tmp_path):
    """The full-size default models (random weights) export and match torch too."""
    from diffren.export.bundle import randomize_
    from diffren.export.onnx_export import export_graph
    from diffren.train.env_encoder import EnvEncoder
    from diffren.train.tiny_vae import TinyVAE
    from diffren.train.unet import SpatioTemporalUNet, UNetConfig
    from diffren.train.vae import VAE

    make = {"vae": VAE, "vae_tiny": TinyVAE, "env_encoder": EnvEncoder,
            "inverse_unet": lambda: SpatioTemporalUNet(UNetConfig.inverse()),
            "forward_unet": lambda: SpatioTemporalUNet(UNetConfig.forward())}
    ckpt, role = GRAPH_CKPT[graph]
    key = graph if role == "unet" else ckpt
    models = {role: randomize_(make[key](), torch.Generator().manual_seed(3)).eval()}
    path = export_graph(graph, models, tmp_path / f"{graph}.onnx")
    for rec in parity(path, graph, models, shapes=[(1, 1, 4, 4), (2, 3, 6, 10)]):
        assert rec["max_abs_ref"] > 1e-2 and rec["rel_err"] <= PARITY_REL_TOL, (graph, rec)
