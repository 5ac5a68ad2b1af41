"""The ``diffren`` CLI (DESIGN §5, contract): outputs, user errors (one line, no traceback, no output), seeds."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime import cli
from runtime.encodings import rotation_y
from runtime.formats import BUFFER_CHANNELS, Camera, Clip, read_clip, read_exr, write_clip, write_env
from test_runtime_bundle import tiny_bundle

ROOT = Path(__file__).resolve().parents[1]
F, H, W = 2, 40, 24


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return tiny_bundle(tmp_path_factory.getbasetemp())


@pytest.fixture(autouse=True)
def _ort_cache(monkeypatch, tmp_path_factory):
    """Optimised graphs cached across the CLI runs (each main() call makes fresh sessions)."""
    monkeypatch.setenv("DIFFREN_ORT_CACHE", str(tmp_path_factory.getbasetemp() / "ort_cache"))


def make_clip(path: Path, seed=0, rgb=True, gbuffers=True, alpha=False, env=True, frames=F) -> Path:
    rng = np.random.default_rng(seed)
    bufs = {}
    if rgb:
        bufs["rgb"] = (rng.random((frames, H, W, 3)) * 3).astype(np.float32)
    if gbuffers:
        n = rng.normal(size=(frames, H, W, 3))
        bufs["normal"] = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
        bufs["albedo"] = rng.random((frames, H, W, 3)).astype(np.float32)
        bufs["depth"] = (rng.random((frames, H, W, 1)) + 1).astype(np.float32)
    if alpha:
        bufs["alpha"] = np.ones((frames, H, W, 1), np.float32)
    cams = [Camera(40.0, np.eye(4)) for _ in range(frames)]
    for f, c in enumerate(cams):
        c.cam_to_world[:3, 3] = [0.1 * f, 0.0, 2.0]
    clip = Clip(bufs, cams, env=(rng.random((8, 16, 3)) * 4).astype(np.float32) if env else None,
                env_to_world=np.stack([rotation_y(0.2 * f) for f in range(frames)]))
    return write_clip(path, clip)


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    return make_clip(tmp_path_factory.mktemp("clips") / "clip")


@pytest.fixture(scope="module")
def env_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("env") / "sky.exr"
    write_env(p, (np.random.default_rng(9).random((16, 32, 3)) * 8).astype(np.float32))
    return p


def run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


# --------------------------------------------------------------------------- outputs


def test_decompose_writes_requested_buffers(capsys, tmp_path, bundle_dir, clip_dir):
    out = tmp_path / "gb"
    code, _, err = run(capsys, "decompose", clip_dir, "--out", out, "--buffers", "normal,roughness",
                       "--bundle", bundle_dir, "--steps", "2", "--threads", "1")
    assert code == 0, err
    c = read_clip(out)
    assert set(c.buffers) == {"normal", "roughness", "alpha"}  # A estimated from the normal
    src = read_clip(clip_dir)
    for a, b in zip(c.cameras, src.cameras):
        np.testing.assert_allclose(a.cam_to_world, b.cam_to_world)
    meta = json.loads((out / "clip.json").read_text())
    assert meta["diffren"]["steps"] == 2 and meta["diffren"]["buffers"] == ["normal", "roughness"]
    import cv2

    png = cv2.imread(str(out / "preview.png"))
    assert png is not None and png.shape[0] > 3 * H
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporaries left


def test_decompose_keeps_given_alpha(capsys, tmp_path, bundle_dir):
    clip = make_clip(tmp_path / "c", alpha=True)
    code, _, err = run(capsys, "decompose", clip, "--out", tmp_path / "o", "--buffers", "albedo",
                       "--bundle", bundle_dir, "--steps", "1")
    assert code == 0, err
    ch = read_exr(tmp_path / "o" / "frame_0000.exr")
    assert set(ch) == set(BUFFER_CHANNELS["albedo"]) | {"A"} and np.all(ch["A"] == 1)


def test_render_and_relight(capsys, tmp_path, bundle_dir, clip_dir, env_file):
    for cmd in ("render", "relight"):
        out = tmp_path / cmd
        code, _, err = run(capsys, cmd, clip_dir, "--env", env_file, "--out", out, "--bundle", bundle_dir,
                           "--quality", "fast", "--steps", "2", "--sampler", "heun")
        assert code == 0, err
        c = read_clip(out)
        assert set(c.buffers) == {"rgb"} and c.buffers["rgb"].shape == (F, H, W, 3)
        assert np.all(np.isfinite(c.buffers["rgb"])) and c.env.shape == (16, 32, 3)
        np.testing.assert_allclose(c.env_to_world, read_clip(clip_dir).env_to_world)
        assert (out / "preview.png").is_file()


def test_render_preview_is_the_classic_renderer(capsys, tmp_path, clip_dir, env_file):
    """--quality preview: split-sum on the clip's G-buffers, zero steps, no bundle needed."""
    from runtime.classic import render_splitsum

    out = tmp_path / "pv"
    code, _, err = run(capsys, "render", clip_dir, "--env", env_file, "--out", out, "--quality", "preview",
                       "--bundle", tmp_path / "no_bundle_needed")
    assert code == 0, err
    c, src = read_clip(out), read_clip(clip_dir)
    gb = {b: v for b, v in src.buffers.items() if b not in ("rgb", "alpha")}
    ref = render_splitsum(gb, c.env, src.cameras, src.env_to_world, None)
    np.testing.assert_allclose(c.buffers["rgb"], ref, rtol=1e-6, atol=1e-6)
    assert json.loads((out / "clip.json").read_text())["diffren"]["renderer"] == "split-sum"


def test_same_seed_same_bytes(capsys, tmp_path, bundle_dir, clip_dir, env_file):
    def files(d):
        return {p.name: p.read_bytes() for p in sorted(d.glob("frame_*.exr"))}

    outs = []
    for i, seed in enumerate((7, 7, 8)):
        o = tmp_path / f"r{i}"
        code, _, err = run(capsys, "relight", clip_dir, "--env", env_file, "--out", o, "--bundle", bundle_dir,
                           "--steps", "2", "--seed", seed)
        assert code == 0, err
        outs.append(files(o))
    assert outs[0] == outs[1] and outs[0] != outs[2]


def test_output_is_replaced_only_when_it_is_a_clip(capsys, tmp_path, bundle_dir, clip_dir):
    out = tmp_path / "o"
    args = ("decompose", clip_dir, "--out", out, "--buffers", "depth", "--bundle", bundle_dir, "--steps", "1")
    assert run(capsys, *args)[0] == 0
    assert run(capsys, *args)[0] == 0  # an earlier output clip is replaced
    other = tmp_path / "precious"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    code, _, err = run(capsys, "decompose", clip_dir, "--out", other, "--bundle", bundle_dir, "--steps", "1")
    assert code != 0 and "refusing" in err and (other / "notes.txt").read_text() == "keep me"


# --------------------------------------------------------------------------- user errors


def _nan_clip(path):
    make_clip(path)
    exr = path / "frame_0001.exr"
    ch = read_exr(exr)
    ch["G"][3, 4] = np.nan
    import OpenEXR

    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {k: v for k, v in ch.items()}) as f:
        f.write(str(exr))
    return path


def _only_albedo(path):
    c = read_clip(make_clip(path))
    c.buffers = {"albedo": c.buffers["albedo"]}
    return write_clip(path, c)


def _tampered_bundle(src, dst, how):
    shutil.copytree(src, dst)
    if how == "checksum":
        p = dst / "forward_unet.onnx"
        data = bytearray(p.read_bytes())
        data[len(data) // 2] ^= 0x01
        p.write_bytes(bytes(data))
    else:
        m = json.loads((dst / "manifest.json").read_text())
        m["format"] = "diffren-bundle/99"
        (dst / "manifest.json").write_text(json.dumps(m))
    return dst


CASES = {
    "missing clip dir": (lambda t, b, c, e: ["decompose", t / "nope", "--out", t / "out", "--bundle", b],
                         "not a clip directory"),
    "missing channel": (lambda t, b, c, e: ["decompose", make_clip(t / "norgb", rgb=False), "--out", t / "out",
                                            "--bundle", b], "'rgb'"),
    "render without g-buffers": (lambda t, b, c, e: ["render", make_clip(t / "nogb", gbuffers=False), "--env", e,
                                                     "--out", t / "out", "--bundle", b], "none of the G-buffers"),
    "nan pixel": (lambda t, b, c, e: ["decompose", _nan_clip(t / "nan"), "--out", t / "out", "--bundle", b],
                  "NaN/Inf"),
    "bad --buffers": (lambda t, b, c, e: ["decompose", c, "--out", t / "out", "--buffers", "albedo,specular",
                                          "--bundle", b], "unknown buffer 'specular'"),
    "tampered checksum": (lambda t, b, c, e: ["relight", c, "--env", e, "--out", t / "out",
                                              "--bundle", _tampered_bundle(b, t / "tb", "checksum")], "sha256"),
    "wrong bundle version": (lambda t, b, c, e: ["decompose", c, "--out", t / "out",
                                                 "--bundle", _tampered_bundle(b, t / "vb", "version")],
                             "bundle format"),
    "missing env": (lambda t, b, c, e: ["relight", c, "--env", t / "none.exr", "--out", t / "out", "--bundle", b],
                    "env map not found"),
    "zero steps": (lambda t, b, c, e: ["decompose", c, "--out", t / "out", "--steps", "0", "--bundle", b],
                   "positive integer"),
    "bad sampler": (lambda t, b, c, e: ["render", c, "--env", e, "--out", t / "out", "--sampler", "ddim"],
                    "invalid choice"),
    "preview without normals": (lambda t, b, c, e: ["render", _only_albedo(t / "alb"), "--env", e, "--out",
                                                    t / "out", "--quality", "preview"], "needs G-buffer(s) normal"),
    "preview with steps": (lambda t, b, c, e: ["render", c, "--env", e, "--out", t / "out", "--quality", "preview",
                                               "--steps", "3"], "takes no --steps"),
    "preview on decompose": (lambda t, b, c, e: ["decompose", c, "--out", t / "out", "--quality", "preview"],
                             "applies to render only"),
    "no subcommand": (lambda t, b, c, e: [], "required"),
    "out is the input": (lambda t, b, c, e: ["decompose", c, "--out", c, "--bundle", b], "overwrite"),
    "missing bundle": (lambda t, b, c, e: ["decompose", c, "--out", t / "out", "--bundle", t / "nob"],
                       "bundle directory not found"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_user_errors_one_line_no_output(case, capsys, tmp_path, bundle_dir, clip_dir, env_file):
    make_args, expect = CASES[case]
    argv = make_args(tmp_path, bundle_dir, clip_dir, env_file)
    before = set(tmp_path.iterdir())
    code, out, err = run(capsys, *argv)
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and expect in lines[0], lines[0]
    assert not (tmp_path / "out").exists()
    assert not [p for p in set(tmp_path.iterdir()) - before if p.name.startswith(".")]


def test_user_error_as_a_process(tmp_path, bundle_dir):
    """The real process: exit status, one stderr line, no traceback, and no torch imported on the way."""
    code = ("import sys, runtime.cli as c; rc = c.main(sys.argv[1:]); "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'mitsuba', 'drjit')]; "
            "assert not bad, bad; sys.exit(rc)")
    clip = make_clip(tmp_path / "c", rgb=False)
    r = subprocess.run([sys.executable, "-c", code, "decompose", str(clip), "--out", str(tmp_path / "o"),
                        "--bundle", str(bundle_dir)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()
    good = make_clip(tmp_path / "g")
    r = subprocess.run([sys.executable, "-c", code, "decompose", str(good), "--out", str(tmp_path / "o"),
                        "--bundle", str(bundle_dir), "--steps", "1", "--buffers", "albedo"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "o" / "clip.json").is_file()


def test_delegated_subcommands(capsys, monkeypatch):
    monkeypatch.setitem(cli.DELEGATED, "train", "train.no_such_cli_module")
    code, _, err = run(capsys, "train", "--epochs", "1")
    assert code == 1 and "not available" in err and len(err.strip().splitlines()) == 1

    real_import = cli.importlib.import_module

    def no_torch(name, *a):
        if name == "export.cli":
            raise ModuleNotFoundError("No module named 'torch'", name="torch")
        return real_import(name, *a)

    monkeypatch.setattr(cli.importlib, "import_module", no_torch)
    code, _, err = run(capsys, "export", "--out", "x")
    assert code == 1 and "pip install 'diffren[train]'" in err and "Traceback" not in err

    import types

    seen = {}
    fake = types.ModuleType("fake_synth_cli")
    fake.main = lambda argv: seen.setdefault("argv", argv) and 0
    monkeypatch.setitem(sys.modules, "fake_synth_cli", fake)
    monkeypatch.setitem(cli.DELEGATED, "synth", "fake_synth_cli")
    monkeypatch.setattr(cli.importlib, "import_module", real_import)
    assert run(capsys, "synth", "--n", "3", "--out", "d")[0] == 0 and seen["argv"] == ["--n", "3", "--out", "d"]


def test_help_exits_zero(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "decompose" in out and "relight" in out


# --------------------------------------------------------------------------- demo


def test_demo(capsys, tmp_path, monkeypatch, bundle_dir):
    sample = make_clip(tmp_path / "assets" / "sample_clip", gbuffers=False)
    envs = tmp_path / "assets" / "envs"
    envs.mkdir()
    write_env(envs / "studio.exr", (np.random.default_rng(3).random((8, 16, 3)) * 6).astype(np.float32))
    monkeypatch.setattr(cli, "SAMPLE_CLIP", sample)
    monkeypatch.setattr(cli, "DEMO_ENVS", envs)
    out = tmp_path / "demo"
    code, stdout, err = run(capsys, "demo", "--out", out, "--bundle", bundle_dir, "--steps", "2")
    assert code == 0, err
    assert {p.name for p in out.iterdir()} == {"decomposed", "relit_0_own_env_rotated_180", "relit_1_studio",
                                               "decomposition.png", "relighting.png", "demo.json"}
    rot = read_clip(out / "relit_0_own_env_rotated_180")
    src = read_clip(sample)
    np.testing.assert_allclose(rot.env_to_world[1], rotation_y(np.pi) @ src.env_to_world[1], atol=1e-12)
    assert "albedo: sampling" in stdout and "total" in stdout
    # a second run replaces the earlier demo output; a foreign directory is refused
    assert run(capsys, "demo", "--out", out, "--bundle", bundle_dir, "--steps", "1")[0] == 0
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "x").write_text("x")
    code, _, err = run(capsys, "demo", "--out", tmp_path / "mine", "--bundle", bundle_dir)
    assert code != 0 and "refusing" in err


def test_demo_without_sample_clip(capsys, tmp_path, monkeypatch, bundle_dir):
    monkeypatch.setattr(cli, "SAMPLE_CLIP", tmp_path / "none")
    code, _, err = run(capsys, "demo", "--out", tmp_path / "d", "--bundle", bundle_dir)
    assert code == 1 and "sample clip is not installed" in err and not (tmp_path / "d").exists()
