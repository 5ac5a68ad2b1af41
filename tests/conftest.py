"""Shared test fixtures of the runtime tests: the tiny bundle, clip directories.

``tiny_bundle(dir)`` builds a bundle with the real export (``export.make_tiny_checkpoints``
and ``export.export_bundle``) when the training extras are installed; otherwise it writes
small hand-built ONNX graphs that obey runtime/contract.py exactly (names, layouts,
dynamic B/F/h/w) and, like a real UNet with ``levels`` resolution levels, fail on latents
whose size is not a multiple of 2^(levels − 1). They exist to exercise the runtime's
plumbing, not to render anything. The session-scoped ``bundle_dir`` fixture builds it once
per test process (~20 s on a busy 2-core machine); ``make_clip`` writes a small clip.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from diffren.runtime import contract
from diffren.runtime.io.formats import CLIP_FORMAT, GBUFFERS

LEVELS = 3
FEAT_CH = 8


# --------------------------------------------------------------------------- tiny graphs (onnx helper)


def _graphs(rng, levels: int, nan_decoder: bool = False) -> dict:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    def init(name, a):
        return numpy_helper.from_array(np.asarray(a, np.float32) if a.dtype != np.int64 else a, name)

    def w(*shape, scale=0.3):
        return (rng.standard_normal(shape) * scale).astype(np.float32)

    def vi(name, shape, dtype=TensorProto.FLOAT):
        return helper.make_tensor_value_info(name, dtype, shape)

    def model(nodes, inputs, outputs, inits):
        g = helper.make_graph(nodes, "tiny", inputs, outputs, inits)
        m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        onnx.checker.check_model(m)
        return m

    T = lambda a, b: helper.make_node("Transpose", [a], [b], perm=[0, 2, 1, 3, 4])  # noqa: E731
    out = {}
    # vae_encoder: [N,3,H,W] → avgpool 8 → 1×1 conv → [N,4,h,w]
    out["vae_encoder"] = model(
        [helper.make_node("AveragePool", ["image"], ["p"], kernel_shape=[8, 8], strides=[8, 8]),
         helper.make_node("Conv", ["p", "We", "be"], ["latent"])],
        [vi("image", ["N", 3, "H", "W"])], [vi("latent", ["N", 4, "h", "w"])],
        [init("We", w(4, 3, 1, 1, scale=1.0)), init("be", w(4, scale=0.1))])
    # vae_decoder: [N,4,h,w] → transposed conv ×8 → tanh → [N,3,H,W]
    dec_nodes = [helper.make_node("ConvTranspose", ["latent", "Wd", "bd"], ["u"], strides=[8, 8]),
                 helper.make_node("Tanh", ["u"], ["image" if not nan_decoder else "t"])]
    dec_inits = [init("Wd", w(4, 3, 8, 8)), init("bd", w(3, scale=0.1))]
    if nan_decoder:  # sqrt of a negative number: a bundle that emits NaN
        dec_nodes += [helper.make_node("Sub", ["t", "ten"], ["neg"]), helper.make_node("Sqrt", ["neg"], ["image"])]
        dec_inits.append(init("ten", np.array(10.0, np.float32)))
    out["vae_decoder"] = model(dec_nodes, [vi("latent", ["N", 4, "h", "w"])], [vi("image", ["N", 3, "H", "W"])], dec_inits)

    # env_encoder: [B,F,12,h,w] → per level k: 1×1×1 conv, avgpool 2^k → [B,F,C,h/2^k,w/2^k]
    nodes, inits, outs = [T("env", "e")], [], []
    for k in range(levels):
        nodes.append(helper.make_node("Conv", ["e", f"W{k}", f"b{k}"], [f"c{k}"]))
        src = f"c{k}"
        if k:
            nodes.append(helper.make_node("AveragePool", [src], [f"p{k}"], kernel_shape=[1, 2**k, 2**k],
                                          strides=[1, 2**k, 2**k]))
            src = f"p{k}"
        nodes.append(T(src, f"env_feat_{k}"))
        inits += [init(f"W{k}", w(FEAT_CH, 12, 1, 1, 1)), init(f"b{k}", w(FEAT_CH, scale=0.1))]
        outs.append(vi(f"env_feat_{k}", ["B", "F", FEAT_CH, f"h{k}", f"w{k}"]))
    out["env_encoder"] = model(nodes, [vi("env", ["B", "F", 12, "h", "w"])], outs, inits)

    def unet(cond_ch, extra_inputs, extra_nodes_fn):
        s = 2 ** (levels - 1)
        nodes = [
            helper.make_node("Concat", ["x", "cond"], ["xc"], axis=2),
            T("xc", "xt"),
            helper.make_node("Conv", ["xt", "W0", "b0"], ["y0"], pads=[1, 1, 1, 1, 1, 1]),  # temporal 3×3×3
            # bottleneck: down by 2^(L-1) and back up; fails unless h, w are multiples of it
            helper.make_node("AveragePool", ["y0"], ["yd"], kernel_shape=[1, s, s], strides=[1, s, s]),
            helper.make_node("ConvTranspose", ["yd", "Wu"], ["yu"], strides=[1, s, s]),
            helper.make_node("Add", ["y0", "yu"], ["y1"]),
        ]
        inits = [init("W0", w(4, 4 + cond_ch, 3, 3, 3, scale=0.1)), init("b0", w(4, scale=0.1)),
                 init("Wu", w(4, 4, 1, s, s, scale=0.2)), init("emb_scale", np.array(0.1, np.float32))]
        last, more_nodes, more_inits = extra_nodes_fn("y1")
        nodes += more_nodes
        inits += more_inits
        nodes += [
            T(last, "yb"),
            helper.make_node("Unsqueeze", ["c_noise", "ax_cn"], ["cn"]),
            helper.make_node("Mul", ["cn", "emb_scale"], ["cns"]),
            helper.make_node("Add", ["yb", "cns"], ["yc"]),
            helper.make_node("Tanh", ["yc"], ["F_x"]),
        ]
        inits.append(numpy_helper.from_array(np.array([1, 2, 3, 4], np.int64), "ax_cn"))
        inputs = [vi("x", ["B", "F", 4, "h", "w"]), vi("c_noise", ["B"]),
                  vi("cond", ["B", "F", cond_ch, "h", "w"])] + extra_inputs
        return model(nodes, inputs, [vi("F_x", ["B", "F", 4, "h", "w"])], inits)

    def domain_fn(scale):
        def fn(src):
            nodes = [helper.make_node("Gather", ["E", "domain"], ["ed"], axis=0),  # [B, 4]
                     helper.make_node("Unsqueeze", ["ed", "ax_d"], ["edu"]),  # [B, 4, 1, 1, 1]
                     helper.make_node("Add", [src, "edu"], ["yd_out"])]
            inits = [init("E", w(len(GBUFFERS), 4, scale=scale)),
                     numpy_helper.from_array(np.array([2, 3, 4], np.int64), "ax_d")]
            return "yd_out", nodes, inits
        return fn

    out["inverse_unet"] = unet(4, [vi("domain", ["B"], TensorProto.INT64)], domain_fn(1.0))
    out["inverse_unet_det"] = unet(4, [vi("domain", ["B"], TensorProto.INT64)], domain_fn(0.5))

    def env_fn(src):
        nodes, inits, cur = [], [], src
        for k in range(levels):
            nodes.append(T(f"env_feat_{k}", f"ft{k}"))
            if k == 0:
                nodes.append(helper.make_node("Conv", ["ft0", "Wf0"], ["fu0"]))
                inits.append(init("Wf0", w(4, FEAT_CH, 1, 1, 1, scale=0.2)))
            else:
                nodes.append(helper.make_node("ConvTranspose", [f"ft{k}", f"Wf{k}"], [f"fu{k}"],
                                              strides=[1, 2**k, 2**k]))
                inits.append(init(f"Wf{k}", w(FEAT_CH, 4, 1, 2**k, 2**k, scale=0.2)))
            nodes.append(helper.make_node("Add", [cur, f"fu{k}"], [f"ya{k}"]))
            cur = f"ya{k}"
        return cur, nodes, inits

    env_inputs = [vi(f"env_feat_{k}", ["B", "F", FEAT_CH, f"h{k}", f"w{k}"]) for k in range(levels)]
    out["forward_unet"] = unet(contract.FORWARD_COND_CHANNELS, env_inputs, env_fn)
    return out


def _handmade_bundle(out_dir: Path, seed: int = 0, levels: int = LEVELS, nan_decoder: bool = False) -> Path:
    import onnx

    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    graphs = {}
    for name, m in _graphs(rng, levels, nan_decoder).items():
        path = out_dir / f"{name}.onnx"
        onnx.save(m, str(path))
        graphs[name] = {
            "file": path.name,
            "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "precision": "fp32",
            "inputs": [{"name": i.name, "shape": [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim],
                        "dtype": "float32"} for i in m.graph.input],
            "outputs": [{"name": o.name} for o in m.graph.output],
        }
    manifest = {
        "format": contract.BUNDLE_FORMAT, "clip_format": CLIP_FORMAT, "diffren_version": "test",
        "latent_scale": 0.8, "sigma_data": 0.5, "sigma_min": 0.002, "sigma_max": 80.0, "rho": 7.0,
        "sigma_det": 80.0, "train_resolution": [128, 128], "train_frames": 8, "gbuffers": list(GBUFFERS),
        "env_encodings": ["ldr", "log", "dir"], "env_levels": levels, "encodings": {}, "graphs": graphs,
        "training": {"note": "hand-built test graphs (tests/test_runtime_bundle.py)"},
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return out_dir


def real_export_available() -> bool:
    try:
        import diffren.export as export  # noqa: F401  (needs torch: the [train] extras)
    except Exception:
        return False
    return hasattr(export, "make_tiny_checkpoints") and hasattr(export, "export_bundle")


_BUILT: dict[tuple, Path] = {}


def tiny_bundle(base: Path, seed: int = 0) -> Path:
    """A tiny random bundle under ``base``, built once per test process and seed.

    The real export (``export.make_tiny_checkpoints`` + ``export.export_bundle``, with the
    deterministic model) when the training extras are installed; otherwise the hand-built
    graphs above, so that a runtime-only install still tests the runtime.
    """
    key = (seed,)
    if key in _BUILT and (_BUILT[key] / "manifest.json").is_file():
        return _BUILT[key]
    out = Path(base) / f"tiny_bundle_{seed}"
    if real_export_available():
        import diffren.export as export

        ckpt = Path(base) / f"tiny_ckpt_{seed}"
        export.make_tiny_checkpoints(ckpt, seed, with_det=True, with_tiny_vae=True)
        export.export_bundle(ckpt, out, verify=False, log=lambda *a, **k: None)  # parity: export's tests
    else:
        _handmade_bundle(out, seed)
    _BUILT[key] = out
    return out


# --------------------------------------------------------------------------- clips

CLIP_F, CLIP_H, CLIP_W = 2, 40, 24  # neither 40 nor 24 is a multiple of 32


def make_clip(path: Path, seed=0, rgb=True, gbuffers=True, alpha=False, env=True, frames=CLIP_F,
              height=CLIP_H, width=CLIP_W) -> Path:
    """A random clip directory: RGB, normal/albedo/depth, optional coverage and env map, moving camera and light."""
    from diffren.runtime.encodings import rotation_y
    from diffren.runtime.io.formats import Camera, Clip, write_clip

    rng = np.random.default_rng(seed)
    bufs = {}
    if rgb:
        bufs["rgb"] = (rng.random((frames, height, width, 3)) * 3).astype(np.float32)
    if gbuffers:
        n = rng.normal(size=(frames, height, width, 3))
        bufs["normal"] = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
        bufs["albedo"] = rng.random((frames, height, width, 3)).astype(np.float32)
        bufs["depth"] = (rng.random((frames, height, width, 1)) + 1).astype(np.float32)
    if alpha:
        bufs["alpha"] = np.ones((frames, height, width, 1), np.float32)
    cams = [Camera(40.0, np.eye(4)) for _ in range(frames)]
    for f, c in enumerate(cams):
        c.cam_to_world[:3, 3] = [0.1 * f, 0.0, 2.0]
    clip = Clip(bufs, cams, env=(rng.random((8, 16, 3)) * 4).astype(np.float32) if env else None,
                env_to_world=np.stack([rotation_y(0.2 * f) for f in range(frames)]))
    return write_clip(path, clip)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory):
    """The tiny bundle, built once per test session."""
    return tiny_bundle(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="session")
def ort_cache_dir(tmp_path_factory):
    return tmp_path_factory.getbasetemp() / "ort_cache"


@pytest.fixture(scope="session")
def guided_bundles(tmp_path_factory):
    """Two tiny bundles with both guided decoders (runtime/guided.py): "init" as initialised
    (zero residual: the forward one returns the classic composite, the G-buffer one the joint
    decoder's output) and "random" (every weight redrawn). Parity of every graph is checked
    at export (export/bundle.py PARITY_REL_TOL) for the random one."""
    export = pytest.importorskip("diffren.export")
    if not hasattr(export, "make_tiny_checkpoints"):
        pytest.skip("needs the [train] extras")
    out = {}
    for kind in ("init", "random"):
        base = tmp_path_factory.mktemp(f"guided_{kind}")
        mode = "init" if kind == "init" else True
        export.make_tiny_checkpoints(base / "ckpt", 3, with_det=True, with_tiny_vae=True, with_gbuffer_decoder=True,
                                     with_guided_decoder=mode, with_guided_gbuffer_decoder=mode)
        export.export_bundle(base / "ckpt", base / "bundle", verify=kind == "random", log=lambda *a, **k: None)
        out[kind] = base / "bundle"
    return out


@pytest.fixture(scope="session")
def head_bundle(tmp_path_factory):
    """A tiny bundle as the shipped one is built, every weight redrawn: the det. model with the frames' pixel
    condition (a grown stem, manifest det_pixel_channels), the guided G-buffer decoder (whose checkpoint sets
    the input exposure decompose normalises to), and a material head (runtime/materials.py). Used by
    tests/test_materials.py and the bench's det. feed test; its graphs' parity is checked where each is used."""
    export = pytest.importorskip("diffren.export")
    if not hasattr(export, "make_tiny_checkpoints"):
        pytest.skip("needs the [train] extras")
    import torch

    from diffren.export.bundle import randomize_
    from diffren.runtime.contract import DET_PIXEL_CHANNELS
    from diffren.train.checkpoint import load_checkpoint, save_checkpoint
    from diffren.train.unet import grow_pixel_stem

    base = tmp_path_factory.mktemp("head")
    export.make_tiny_checkpoints(base / "ckpt", 5, with_det=True, with_tiny_vae=True, with_gbuffer_decoder=True,
                                 with_guided_gbuffer_decoder=True, with_material_head=True)
    det, _, extra = load_checkpoint(base / "ckpt", "inverse_det")
    grown = grow_pixel_stem(det, DET_PIXEL_CHANNELS, 8)
    save_checkpoint(base / "ckpt", "inverse_det", randomize_(grown, torch.Generator().manual_seed(5)), grown.config,
                    extra)
    export.export_bundle(base / "ckpt", base / "bundle", verify=False, log=lambda *a, **k: None)
    return base / "bundle"


@pytest.fixture
def demo_assets(tmp_path, monkeypatch):
    """A tiny sample clip and one env map in place of the shipped ones, for `diffren demo`."""
    from diffren.runtime import cli
    from diffren.runtime.io.formats import write_env

    sample = make_clip(tmp_path / "assets" / "sample_clip", gbuffers=False)
    envs = tmp_path / "assets" / "envs"
    envs.mkdir()
    write_env(envs / "studio.exr", (np.random.default_rng(3).random((8, 16, 3)) * 6).astype(np.float32))
    monkeypatch.setattr(cli, "SAMPLE_CLIP", sample)
    monkeypatch.setattr(cli, "DEMO_ENVS", envs)
    return sample, envs
