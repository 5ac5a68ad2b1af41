"""train/recover.py: torch checkpoints rebuilt from a bundle's graphs give back the weights."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from diffren.export.bundle import export_bundle, make_tiny_checkpoints  # noqa: E402
from diffren.runtime.errors import DiffrenError  # noqa: E402
from diffren.train.checkpoint import load_checkpoint  # noqa: E402
from diffren.train.recover import recover_checkpoints  # noqa: E402

NAMES = ("vae", "env_encoder", "inverse", "forward", "inverse_det", "vae_tiny", "gbuffer_decoder")
FP16W_NAMES = ["inverse", "vae_tiny", "gbuffer_decoder"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Tiny checkpoints, their bundle stored fp32 and fp16w, and each recovered once."""
    base = tmp_path_factory.mktemp("recover")
    ckpt = make_tiny_checkpoints(base / "ckpt", seed=3, with_det=True, with_tiny_vae=True, with_gbuffer_decoder=True)
    bundles, reports = {}, {}
    for storage in ("fp32", "fp16w"):
        bundles[storage] = base / f"bundle_{storage}"
        export_bundle(ckpt, bundles[storage], verify=False, storage=storage, log=lambda *a, **k: None)
        names = None if storage == "fp32" else FP16W_NAMES  # fp16w: a UNet (fp16 trace constants) and small tensors
        reports[storage] = recover_checkpoints(bundles[storage], base / f"rec_{storage}", names, log=lambda *a: None)
    return base, ckpt, bundles, reports


def _states(d, name):
    model, cfg, extra = load_checkpoint(d, name)
    return model.state_dict(), cfg, extra


@pytest.mark.parametrize("storage", ["fp32", "fp16w"])
def test_recovered_weights_are_the_exported_ones(tiny, storage):
    base, ckpt, bundles, reports = tiny
    out = base / f"rec_{storage}"
    names = NAMES if storage == "fp32" else FP16W_NAMES
    assert set(reports[storage]) == set(names)
    for name in names:
        want, cfg_w, extra_w = _states(ckpt, name)
        got, cfg_g, extra_g = _states(out, name)
        assert cfg_g == cfg_w
        unused = set(extra_g["recovered"]["unused"])
        assert set(got) == set(want)
        for k, v in want.items():
            if not v.is_floating_point():
                continue
            if k in unused:  # in no graph: zeros, and named
                assert torch.count_nonzero(got[k]) == 0, (name, k)
                continue
            ref = v if storage == "fp32" else v.half().float()  # fp16w stores fp16-rounded weights
            if storage == "fp16w" and v.numel() < 16:  # tiny tensors stay fp32 (export/precision.py)
                assert torch.allclose(got[k], v, rtol=1e-3, atol=1e-6), (name, k)
            else:
                assert torch.equal(got[k], ref) or torch.equal(got[k], v), (name, k)
        # provenance is kept (latent space identity, scale) and the recovery recorded
        for key in ("latent_scale", "latent_id"):
            if key in extra_w:
                assert extra_g[key] == extra_w[key]
        rec = extra_g["recovered"]
        assert all(c["rel_err"] <= 1e-6 for c in rec["check"].values()), rec["check"]


def test_every_weight_is_in_some_graph(tiny):
    """The graphs hold every parameter of every model (nothing left at zeros)."""
    base = tiny[0]
    for name in NAMES:
        assert _states(base / "rec_fp32", name)[2]["recovered"]["unused"] == [], name


def test_other_model_code_is_refused(tiny, tmp_path):
    """A graph whose initializers do not come from this code (renamed) is a clear error."""
    import shutil

    base, ckpt, bundles, _ = tiny
    b = tmp_path / "bundle"
    shutil.copytree(bundles["fp32"], b)
    path = b / "env_encoder.onnx"
    m = onnx.load(str(path))
    old = m.graph.initializer[0].name
    m.graph.initializer[0].name = "something_else"
    for node in m.graph.node:
        node.input[:] = ["something_else" if i == old else i for i in node.input]
    onnx.save(m, str(path))
    man = json.loads((b / "manifest.json").read_text())
    import hashlib

    man["graphs"]["env_encoder"]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (b / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(DiffrenError, match="env_encoder.onnx.*fresh export|other model code"):
        recover_checkpoints(b, tmp_path / "out", names=["env_encoder"], log=lambda *a: None)


def test_unknown_name_is_a_clear_error(tiny, tmp_path):
    base, ckpt, bundles, _ = tiny
    with pytest.raises(DiffrenError, match="no model class for 'nope'"):
        recover_checkpoints(bundles["fp32"], tmp_path / "out", names=["nope"], log=lambda *a: None)


def test_cli(tiny, tmp_path):
    base, ckpt, bundles, _ = tiny
    r = subprocess.run([sys.executable, "-m", "diffren.runtime.cli", "train", "recover", "--bundle", str(bundles["fp16w"]),
                        "--out", str(tmp_path / "c"), "--only", "env_encoder"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "env_encoder" in json.loads(r.stdout.strip().splitlines()[-1])
    assert (tmp_path / "c" / "env_encoder.safetensors").is_file()
    assert not (tmp_path / "c" / "forward.json").exists()  # --only: nothing else written
    r = subprocess.run([sys.executable, "-m", "diffren.runtime.cli", "train", "recover", "--bundle", str(tmp_path / "none"),
                        "--out", str(tmp_path / "d")], capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr and "none" in r.stderr
