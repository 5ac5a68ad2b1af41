"""Model bundle loading and checks (runtime/bundle.py).

The tiny bundle the runtime tests use is built in tests/conftest.py (``tiny_bundle``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import LEVELS
from diffren.runtime.models.bundle import load_bundle
from diffren.runtime.errors import BundleError

# --------------------------------------------------------------------------- tests


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_load_ok_and_lazy(bundle_dir):
    b = load_bundle(bundle_dir, threads=1)
    assert b.pad_multiple == 8 * 2 ** (LEVELS - 1) == 32
    assert b._sessions == {}  # nothing created until first run
    out = b.run("vae_encoder", {"image": np.zeros((2, 3, 32, 64), np.float32)})
    assert out["latent"].shape == (2, 4, 4, 8)
    assert b.stats["vae_encoder"].runs == 1 and list(b._sessions) == ["vae_encoder"]


def test_session_options(bundle_dir):
    import onnxruntime as ort

    b = load_bundle(bundle_dir, threads=3)
    so = b.session_options()
    assert so.intra_op_num_threads == 3 and so.inter_op_num_threads == 1
    assert so.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert b.session("vae_decoder").get_providers() == ["CPUExecutionProvider"]


def test_optimised_graph_cache(bundle_dir, tmp_path):
    cache = tmp_path / "cache"
    b = load_bundle(bundle_dir, threads=1, cache_dir=cache)
    x = np.random.default_rng(0).standard_normal((1, 4, 4, 4)).astype(np.float32)
    ref = b.run("vae_decoder", {"latent": x})["image"]
    files = list(cache.glob("*.onnx"))
    sha = b.manifest["graphs"]["vae_decoder"]["sha256"]
    assert len(files) == 1 and files[0].name.startswith(sha)  # keyed by the graph's checksum
    assert not list(bundle_dir.glob("*opt*"))  # never inside the bundle
    b2 = load_bundle(bundle_dir, threads=1, cache_dir=cache)
    np.testing.assert_allclose(b2.run("vae_decoder", {"latent": x})["image"], ref, atol=1e-6)


@pytest.mark.parametrize(
    "tamper, expect",
    [
        ("checksum", "sha256"),
        ("format", "bundle format"),
        ("clip_format", "clip format"),
        ("missing_graph", "missing"),
        ("no_manifest", "manifest.json"),
        ("bad_json", "not valid JSON"),
        ("sigma_data", "sigma_data"),
    ],
)
def test_refuses_bad_bundles(bundle_dir, tmp_path, tamper, expect):
    d = _copy(bundle_dir, tmp_path / "b")
    mpath = d / "manifest.json"
    m = json.loads(mpath.read_text())
    culprit = mpath
    if tamper == "checksum":
        culprit = d / "inverse_unet.onnx"
        data = bytearray(culprit.read_bytes())
        data[-1] ^= 0xFF
        culprit.write_bytes(bytes(data))
    elif tamper == "format":
        m["format"] = "diffren-bundle/0"
    elif tamper == "clip_format":
        m["clip_format"] = "diffren-clip/9"
    elif tamper == "missing_graph":
        culprit = d / "env_encoder.onnx"
        culprit.unlink()
    elif tamper == "no_manifest":
        mpath.unlink()
    elif tamper == "bad_json":
        mpath.write_text("{oops")
    elif tamper == "sigma_data":
        m["sigma_data"] = 1.0
    if tamper in ("format", "clip_format", "sigma_data"):
        mpath.write_text(json.dumps(m))
    with pytest.raises(BundleError) as e:
        load_bundle(d)
    msg = str(e.value)
    assert expect in msg and str(culprit) in msg and "\n" not in msg


def test_missing_default_bundle_is_clear(monkeypatch, tmp_path):
    import diffren.runtime.models.bundle as rb

    monkeypatch.setattr(rb, "DEFAULT_BUNDLE", tmp_path / "nope")
    with pytest.raises(BundleError, match="default model bundle is not installed"):
        rb.load_bundle(None)


def test_contract_io_names_checked(bundle_dir, tmp_path):
    """A graph whose I/O names break the contract is refused when its session is made."""
    d = _copy(bundle_dir, tmp_path / "b")
    m = json.loads((d / "manifest.json").read_text())
    # swap the decoder file for the encoder's (names 'image'→'latent' instead of 'latent'→'image')
    m["graphs"]["vae_decoder"] = dict(m["graphs"]["vae_encoder"])
    (d / "manifest.json").write_text(json.dumps(m))
    b = load_bundle(d)
    with pytest.raises(BundleError, match="contract"):
        b.session("vae_decoder")
