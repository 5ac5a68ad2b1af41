"""Bugs found in a read of the code (issue 10, item 3): each test failed before its fix."""
from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import CLIP_F as F, CLIP_H as H, CLIP_W as W, make_clip
from diffren.runtime import cli
from diffren.runtime.encodings import depth_range, gbuffer_encode
from diffren.runtime.io.formats import Camera, Clip, read_clip, write_clip

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _ort_cache(monkeypatch, ort_cache_dir):
    monkeypatch.setenv("DIFFREN_ORT_CACHE", str(ort_cache_dir))


# --------------------------------------------------------------------------- EXR pixel types


def test_written_frames_open_with_openexr_default_channel_grouping(tmp_path):
    """`OpenEXR.File(path)` groups R,G,B,A (and albedo.R/G/B, normal.X/Y/Z) into one layer and
    refuses a layer of mixed pixel types; every layer the project writes must be coherent."""
    import OpenEXR

    rng = np.random.default_rng(0)
    bufs = {"rgb": rng.random((1, 8, 8, 3)).astype(np.float32) * 5,
            "alpha": np.ones((1, 8, 8, 1), np.float32),
            "albedo": rng.random((1, 8, 8, 3)).astype(np.float32),
            "normal": np.tile(np.float32([0, 0, 1]), (1, 8, 8, 1)),
            "depth": np.full((1, 8, 8, 1), 2.0, np.float32),
            "roughness": np.full((1, 8, 8, 1), 0.5, np.float32)}
    path = write_clip(tmp_path / "c", Clip(bufs, [Camera(40.0, np.eye(4))]))
    frame = path / "frame_0000.exr"
    with OpenEXR.File(str(frame)) as f:  # default grouping: raised "cannot coalesce channels into RGBA"
        layers = {k: np.array(v.pixels) for k, v in f.channels().items()}
    rgba = layers["RGBA"]
    assert rgba.shape == (8, 8, 4) and rgba.dtype == np.float32  # radiance keeps its float32 range
    np.testing.assert_allclose(rgba[..., :3], bufs["rgb"][0], rtol=1e-6)
    np.testing.assert_array_equal(rgba[..., 3], 1.0)
    assert layers["albedo"].shape == (8, 8, 3)  # RGB-named layers coalesce too
    assert {"normal.X", "normal.Y", "normal.Z", "Z", "roughness.Y"} <= set(layers)
    back = read_clip(path, load_env=False)  # and the project's own reader still reads it
    np.testing.assert_allclose(back.buffers["alpha"], bufs["alpha"])


# --------------------------------------------------------------------------- depth at soft edges


def test_depth_encoding_at_partial_coverage_is_the_coverage_weighted_code():
    """A·Z at 0 < A < 1 must not be normalised as if it were Z (it read as nearer than the
    nearest surface and clipped to −1, "near")."""
    near, far = 2.0, 6.0
    z = np.float32([[2.0], [4.0], [6.0], [4.0], [0.0]])  # surface Z (the last pixel: background)
    a = np.float32([[1.0], [1.0], [1.0], [0.5], [0.0]])
    premult = (z * a)[None, None]  # [1, 1, 5, 1] as stored in a clip
    alpha = a[None, None]
    assert depth_range(premult, alpha) == (near, far)
    code = gbuffer_encode("depth", premult, None, alpha)[0, 0, :, 0]
    np.testing.assert_allclose(code[:3], [-1.0, 0.0, 1.0], atol=1e-6)  # fully covered: unchanged
    # half covered at Z = 4 (code 0): half the surface's code, half the background's (+1)
    np.testing.assert_allclose(code[3], 0.5 * 0.0 + 0.5 * 1.0, atol=1e-6)
    assert code[4] == 1.0
    # fully covered clips encode exactly as without alpha
    full = (z[:3])[None, None]
    np.testing.assert_array_equal(gbuffer_encode("depth", full, (near, far), np.ones_like(full)),
                                  gbuffer_encode("depth", full, (near, far)))


# --------------------------------------------------------------------------- Python 3.10

#: builtins and stdlib modules that Python 3.10 lacks (requires-python admits 3.10)
_NEW_IN_311 = {"ExceptionGroup", "BaseExceptionGroup"}
_NEW_MODULES = {"tomllib"}


def _guarded_by_version(node: ast.AST, parents: dict) -> bool:
    p = parents.get(node)
    while p is not None:
        if isinstance(p, (ast.If, ast.IfExp)) and "version_info" in ast.unparse(p.test):
            return True
        p = parents.get(p)
    return False


def test_sources_run_on_python_310():
    """No unguarded 3.11-only name, module or syntax (``except*``) in the runtime, its tests,
    or the other packages (``ExceptionGroup`` in tests/test_runtime_fuzz.py broke collection)."""
    bad = []
    for pkg in ("runtime", "export", "train", "synth", "tests"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            parents = {c: n for n in ast.walk(tree) for c in ast.iter_child_nodes(n)}
            for node in ast.walk(tree):
                where = f"{path.relative_to(ROOT)}:{getattr(node, 'lineno', '?')}"
                if isinstance(node, ast.Name) and node.id in _NEW_IN_311 and not _guarded_by_version(node, parents):
                    bad.append(f"{where} {node.id}")
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                    if any(m.split(".")[0] in _NEW_MODULES for m in mods) and not _guarded_by_version(node, parents):
                        bad.append(f"{where} import {mods}")
                if type(node).__name__ == "TryStar":
                    bad.append(f"{where} except*")
    assert not bad, "3.11-only constructs: " + ", ".join(bad)


# --------------------------------------------------------------------------- edit's det. default


def test_edit_decomposes_with_the_det_default_like_decompose(capsys, tmp_path, bundle_dir):
    """`diffren edit` on a clip without G-buffers estimates them as `decompose` does by default
    (the one-step det. model where the bundle has it), so the buffers it does not change are
    the ones decompose writes — with the albedo gain as `relight` uses it (edit's default,
    `--albedo-gain auto`, is relight's: it re-renders the estimate), and without it under
    `--albedo-gain none`, decompose's default."""
    clip = make_clip(tmp_path / "clip", gbuffers=False)
    for gain in ("auto", "none"):
        assert cli.main(["decompose", str(clip), "--out", str(tmp_path / f"dec_{gain}"), "--bundle", str(bundle_dir),
                         "--albedo-gain", gain]) == 0
    assert cli.main(["edit", str(clip), "--out", str(tmp_path / "ed"), "--bundle", str(bundle_dir),
                     "--roughness", "0.5"]) == 0
    assert cli.main(["edit", str(clip), "--out", str(tmp_path / "ed_none"), "--bundle", str(bundle_dir),
                     "--roughness", "0.5", "--albedo-gain", "none"]) == 0
    capsys.readouterr()
    for e, d in (("ed", "dec_auto"), ("ed_none", "dec_none")):
        dec = read_clip(tmp_path / d, load_env=False)
        ed = read_clip(tmp_path / e, load_env=False)
        meta = json.loads((tmp_path / e / "clip.json").read_text())["diffren"]
        assert meta["det"] is True
        for b in ("albedo", "normal", "depth", "metallic"):
            np.testing.assert_array_equal(ed.buffers[b], dec.buffers[b], err_msg=f"{e} {b}")
    assert not np.array_equal(read_clip(tmp_path / "dec_auto", load_env=False).buffers["albedo"],
                              read_clip(tmp_path / "dec_none", load_env=False).buffers["albedo"])
    assert ed.buffers["rgb"].shape == (F, H, W, 3)
