"""The ``diffren`` CLI (DESIGN §5, contract): outputs, user errors (one line, no traceback, no output), seeds."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import CLIP_F as F, CLIP_H as H, CLIP_W as W, make_clip
from diffren.runtime import cli
from diffren.runtime.encodings import rotation_y
from diffren.runtime.io.formats import BUFFER_CHANNELS, read_clip, read_exr, write_clip, write_env

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _ort_cache(monkeypatch, ort_cache_dir):
    """Optimised graphs cached across the CLI runs (each main() call makes fresh sessions)."""
    monkeypatch.setenv("DIFFREN_ORT_CACHE", str(ort_cache_dir))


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


def test_decompose_with_the_tiny_vae(capsys, tmp_path, bundle_dir, clip_dir):
    out = tmp_path / "gb"
    code, _, err = run(capsys, "decompose", clip_dir, "--out", out, "--buffers", "albedo", "--vae", "tiny",
                       "--bundle", bundle_dir, "--steps", "1", "--threads", "1")
    assert code == 0, err
    assert json.loads((out / "clip.json").read_text())["diffren"]["vae"] == "tiny"
    assert np.all(np.isfinite(read_clip(out).buffers["albedo"]))
    code, _, err = run(capsys, "decompose", clip_dir, "--out", tmp_path / "x", "--vae", "small", "--bundle", bundle_dir)
    assert code == 2 and "--vae" in err and "Traceback" not in err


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
    """--quality preview: the classic composite of the radiance hints (split-sum IBL with
    screen-space shadows) on the clip's G-buffers, zero steps, no bundle needed."""
    from diffren.runtime.shading.hints import radiance_hints

    out = tmp_path / "pv"
    code, _, err = run(capsys, "render", clip_dir, "--env", env_file, "--out", out, "--quality", "preview",
                       "--bundle", tmp_path / "no_bundle_needed")
    assert code == 0, err
    c, src = read_clip(out), read_clip(clip_dir)
    gb = {b: v for b, v in src.buffers.items() if b not in ("rgb", "alpha")}
    cams = np.stack([cam.cam_to_world for cam in src.cameras])
    ref = radiance_hints(gb, c.env, cams, [cam.fov_y_deg for cam in src.cameras], src.env_to_world, None)["composite"]
    np.testing.assert_allclose(c.buffers["rgb"], ref, rtol=1e-6, atol=1e-6)
    assert json.loads((out / "clip.json").read_text())["diffren"]["renderer"].startswith("classic")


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


def _tree(d: Path) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_existing_output_is_refused_unless_overwrite(capsys, tmp_path, bundle_dir, clip_dir):
    """Never delete a user's files: an existing, non-empty --out is refused (one line naming it and
    --overwrite; the output intact, the user's file in it too); --overwrite replaces an earlier output;
    a directory that is not one is refused even with --overwrite; an empty directory is used."""
    out = tmp_path / "o"
    args = ("decompose", clip_dir, "--out", out, "--bundle", bundle_dir, "--steps", "1")
    assert run(capsys, *args, "--buffers", "depth")[0] == 0
    (out / "notes.txt").write_text("mine")
    before = _tree(out)
    code, _, err = run(capsys, *args, "--buffers", "albedo")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and str(out) in lines[0] and "--overwrite" in lines[0], err
    assert _tree(out) == before  # intact, the user's file included
    assert run(capsys, *args, "--buffers", "albedo", "--overwrite")[0] == 0  # replaced
    assert json.loads((out / "clip.json").read_text())["diffren"]["buffers"] == ["albedo"]
    assert not (out / "notes.txt").exists() and "albedo.R" in read_exr(out / "frame_0000.exr")
    other = tmp_path / "precious"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    for extra in ((), ("--overwrite",)):
        code, _, err = run(capsys, "decompose", clip_dir, "--out", other, "--bundle", bundle_dir, "--steps", "1",
                           *extra)
        assert code == 2 and "refusing" in err and str(other) in err and "Traceback" not in err
        assert _tree(other) == {"notes.txt": b"keep me"}
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run(capsys, *args[:3], empty, *args[4:], "--buffers", "depth")[0] == 0 and (empty / "clip.json").is_file()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    code, _, err = run(capsys, *args[:3], a_file, *args[4:], "--overwrite")
    assert code == 2 and "not a directory" in err and a_file.read_text() == "x"


@pytest.mark.parametrize("command", ["decompose", "render", "relight", "edit", "demo"])
def test_every_command_refuses_a_non_empty_out(command, capsys, tmp_path, bundle_dir, clip_dir, env_file):
    """Before any model runs: decompose, render, relight, edit and demo refuse an existing, non-empty --out
    without --overwrite, naming the directory and the option, and leave it as it was."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "clip.json").write_text("{}")  # an earlier output, even
    (out / "mine.txt").write_text("keep me")
    argv = {"decompose": ["decompose", clip_dir], "render": ["render", clip_dir, "--env", env_file],
            "relight": ["relight", clip_dir, "--env", env_file], "edit": ["edit", clip_dir, "--roughness", "0.5"],
            "demo": ["demo"]}[command]
    code, stdout, err = run(capsys, *argv, "--out", out, "--bundle", tmp_path / "no_bundle_needed")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and str(out) in lines[0] and "--overwrite" in lines[0], err
    assert _tree(out) == {"clip.json": b"{}", "mine.txt": b"keep me"}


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


def _inf_clip(path):
    make_clip(path)
    exr = path / "frame_0000.exr"
    ch = read_exr(exr)
    ch["R"][0, 0] = np.inf
    import OpenEXR

    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, dict(ch)) as f:
        f.write(str(exr))
    return path


def _drop_channel(path, channel="B"):
    make_clip(path)
    for exr in sorted(path.glob("frame_*.exr")):
        ch = read_exr(exr)
        del ch[channel]
        import OpenEXR

        with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, dict(ch)) as f:
            f.write(str(exr))
    return path


def _truncated_exr(path):
    make_clip(path)
    exr = path / "frame_0001.exr"
    exr.write_bytes(exr.read_bytes()[: exr.stat().st_size // 2])
    return path


def _garbage_exr(path):
    make_clip(path)
    (path / "frame_0001.exr").write_bytes(np.random.default_rng(0).bytes(3000))
    return path


def _resized_frame(path):
    make_clip(path)
    other = make_clip(path.with_name(path.name + "_big"), height=H + 8)
    shutil.copy(other / "frame_0001.exr", path / "frame_0001.exr")
    return path


def _edit_meta(path, **changes):
    make_clip(path)
    meta = json.loads((path / "clip.json").read_text())
    meta.update(changes)
    (path / "clip.json").write_text(json.dumps(meta))
    return path


def _no_frames(path):
    make_clip(path)
    for p in path.glob("frame_*.exr"):
        p.unlink()
    return path


def _corrupt_onnx_bundle(src, dst):
    """inverse_unet.onnx replaced by garbage and its sha256 updated: the checksum passes, onnxruntime fails."""
    import hashlib

    shutil.copytree(src, dst)
    p = dst / "inverse_unet.onnx"
    data = bytearray(p.read_bytes())
    data[16:4096] = np.random.default_rng(1).bytes(4080)
    p.write_bytes(bytes(data))
    m = json.loads((dst / "manifest.json").read_text())
    m["graphs"]["inverse_unet"]["sha256"] = hashlib.sha256(bytes(data)).hexdigest()
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def _a_file(path):
    path.write_text("not a directory")
    return path


def _empty_dir(path):
    path.mkdir()
    return path


CASES = {
    "missing clip dir": (lambda t, b, c, e: ["decompose", t / "nope", "--out", t / "out", "--bundle", b],
                         "not a clip directory"),
    # a CLIP that is none of the accepted inputs: the line says what is accepted
    "a .txt as CLIP": (lambda t, b, c, e: ["decompose", _a_file(t / "x.txt"), "--out", t / "out", "--bundle", b],
                       "not a clip directory, a video or an image; CLIP must be a clip directory",
                       lambda t: t / "x.txt"),
    "an empty folder as CLIP": (lambda t, b, c, e: ["relight", _empty_dir(t / "empty"), "--env", e, "--out",
                                                    t / "out", "--bundle", b], "no frames found",
                                lambda t: t / "empty"),
    "a .txt as render's CLIP": (lambda t, b, c, e: ["render", _a_file(t / "gb.txt"), "--env", e, "--out", t / "out",
                                                    "--bundle", b], "CLIP must be a clip directory with G-buffers"),
    "--env x.txt": (lambda t, b, c, e: ["relight", c, "--env", _a_file(t / "x.txt"), "--out", t / "out",
                                        "--bundle", b], "must be HDR (.exr or .hdr) or an LDR panorama (.png, .jpg",
                    lambda t: t / "x.txt"),
    "--rotate 1e20": (lambda t, b, c, e: ["relight", c, "--env", e, "--rotate", "1e20", "--out", t / "out",
                                          "--bundle", b], "expected angles in [-360, 360] degrees, got '1e20'"),
    "--rotate nan": (lambda t, b, c, e: ["render", c, "--env", e, "--rotate", "90,nan", "--out", t / "out"],
                     "[-360, 360]"),
    "--spin 1e9": (lambda t, b, c, e: ["render", c, "--env", e, "--spin", "1e9", "--out", t / "out"],
                   "expected degrees per frame in [-360, 360]"),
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
    # bad input: each names the file and the problem (third item: the path the line must name)
    "inf pixel": (lambda t, b, c, e: ["decompose", _inf_clip(t / "inf"), "--out", t / "out", "--bundle", b,
                                      "--steps", "1"], "channel R holds NaN/Inf", lambda t: t / "inf" / "frame_0000.exr"),
    "missing B channel": (lambda t, b, c, e: ["relight", _drop_channel(t / "nob"), "--env", e, "--out", t / "out",
                                              "--bundle", b], "buffer 'rgb' (EXR channels R,G,B) is missing",
                          lambda t: t / "nob"),
    "truncated exr": (lambda t, b, c, e: ["decompose", _truncated_exr(t / "tr"), "--out", t / "out", "--bundle", b],
                      "not a readable OpenEXR file", lambda t: t / "tr" / "frame_0001.exr"),
    "garbage exr": (lambda t, b, c, e: ["render", _garbage_exr(t / "gx"), "--env", e, "--out", t / "out",
                                        "--bundle", b], "not a readable OpenEXR file",
                    lambda t: t / "gx" / "frame_0001.exr"),
    "corrupt env": (lambda t, b, c, e: ["relight", c, "--env", _a_file(t / "env.exr"), "--out", t / "out",
                                        "--bundle", b], "not a readable OpenEXR file", lambda t: t / "env.exr"),
    "corrupt onnx, checksum ok": (lambda t, b, c, e: ["decompose", c, "--out", t / "out", "--steps", "1",
                                                      "--bundle", _corrupt_onnx_bundle(b, t / "cb")],
                                  "onnxruntime cannot load graph 'inverse_unet'",
                                  lambda t: t / "cb" / "inverse_unet.onnx"),
    "frame of another size": (lambda t, b, c, e: ["decompose", _resized_frame(t / "rs"), "--out", t / "out",
                                                  "--bundle", b], f"frame is {W}x{H + 8}, clip.json says {W}x{H}",
                              lambda t: t / "rs" / "frame_0001.exr"),
    "malformed clip.json value": (lambda t, b, c, e: ["decompose", _edit_meta(t / "mj", fps="fast"), "--out",
                                                      t / "out", "--bundle", b], "'fps' must be a positive number",
                                  lambda t: t / "mj" / "clip.json"),
    "frames: 0": (lambda t, b, c, e: ["decompose", _edit_meta(t / "f0", frames=0), "--out", t / "out",
                                      "--bundle", b], "clip has no frames", lambda t: t / "f0" / "clip.json"),
    "no frame files": (lambda t, b, c, e: ["decompose", _no_frames(t / "nf"), "--out", t / "out", "--bundle", b],
                       "file not found", lambda t: t / "nf" / "frame_0000.exr"),
    "output under a file": (lambda t, b, c, e: ["decompose", c, "--out", _a_file(t / "afile") / "out", "--bundle", b],
                            "cannot write output here", lambda t: t / "afile"),
    "frames over the size limit": (lambda t, b, c, e: ["decompose", _edit_meta(t / "big", width=4096, height=4096),
                                                       "--out", t / "out", "--bundle", b], "Mpixel",
                                   lambda t: t / "big"),
    "bad --constant": (lambda t, b, c, e: ["decompose", c, "--out", t / "out", "--constant", "normal=0",
                                           "--bundle", b], "expected NAME=VALUE"),
    "constant out of range": (lambda t, b, c, e: ["relight", c, "--env", e, "--out", t / "out", "--constant",
                                                  "roughness=2", "--bundle", b], "in [0, 1]"),
    "--no-metal contradiction": (lambda t, b, c, e: ["decompose", c, "--out", t / "out", "--no-metal",
                                                     "--constant", "metallic=1", "--bundle", b], "contradicts"),
    "overlap not below window": (lambda t, b, c, e: ["decompose", c, "--out", t / "out", "--window", "4",
                                                     "--overlap", "4", "--bundle", b], "overlap must be"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_user_errors_one_line_no_output(case, capsys, tmp_path, bundle_dir, clip_dir, env_file):
    make_args, expect, *names = CASES[case]
    argv = make_args(tmp_path, bundle_dir, clip_dir, env_file)
    before = set(tmp_path.iterdir())
    code, out, err = run(capsys, *argv)
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and expect in lines[0], lines[0]
    for name in names:
        assert str(name(tmp_path)) in lines[0], lines[0]
    assert not (tmp_path / "out").exists()
    assert not [p for p in set(tmp_path.iterdir()) - before if p.name.startswith(".")]


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes into read-only directories")
def test_read_only_output_directory(capsys, tmp_path, bundle_dir, clip_dir):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, _, err = run(capsys, "decompose", clip_dir, "--out", ro / "out", "--bundle", bundle_dir)
    finally:
        ro.chmod(0o755)
    assert code == 1 and "cannot write output here" in err and len(err.strip().splitlines()) == 1
    assert list(ro.iterdir()) == []


def test_failed_write_leaves_nothing(capsys, tmp_path, bundle_dir, clip_dir, monkeypatch):
    """A write that fails half-way (here: the contact sheet) leaves neither the output nor the
    parent directories it created, nor temporaries."""
    from diffren.runtime.io import formats

    def fail(path, data):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(formats, "atomic_write_bytes", fail)
    out = tmp_path / "new" / "deeper" / "out"
    code, _, err = run(capsys, "decompose", clip_dir, "--out", out, "--buffers", "albedo", "--bundle", bundle_dir,
                       "--steps", "1")
    assert code == 1 and "No space left on device" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "new").exists() and list(tmp_path.iterdir()) == []


def test_user_error_as_a_process(tmp_path, bundle_dir):
    """The real process: exit status, one stderr line, no traceback, and no torch imported on the way."""
    code = ("import sys, diffren.runtime.cli as c; rc = c.main(sys.argv[1:]); "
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


@pytest.mark.parametrize("case", ["truncated exr", "corrupt onnx, checksum ok", "frames over the size limit"])
def test_bad_input_as_a_process(case, tmp_path, bundle_dir, clip_dir, env_file):
    """Through a real process, so that what C libraries print to fds 1 and 2 counts too (the
    OpenEXR core and binding report corrupt chunks there themselves): exactly one stderr
    line, nothing on stdout, exit 1, no output."""
    argv = [str(a) for a in CASES[case][0](tmp_path, bundle_dir, clip_dir, env_file)]
    r = subprocess.run([sys.executable, "-m", "diffren.runtime.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert CASES[case][1] in lines[0] and "Traceback" not in r.stderr and r.stdout == ""
    assert not (tmp_path / "out").exists()


def test_same_seed_same_bytes_in_windows(capsys, tmp_path, bundle_dir, env_file):
    """decompose and render of a 10-frame clip in windows of 4 (overlap 2): two runs with one
    seed write identical EXR bytes; the window settings are recorded."""
    clip = make_clip(tmp_path / "long", frames=10)
    outs = {}
    for cmd in ("decompose", "render"):
        for i in range(2):
            o = tmp_path / f"{cmd}{i}"
            extra = ["--env", env_file] if cmd == "render" else ["--buffers", "albedo,roughness"]
            code, _, err = run(capsys, cmd, clip, "--out", o, *extra, "--bundle", bundle_dir, "--steps", "2",
                               "--seed", "4", "--window", "4", "--overlap", "2")
            assert code == 0, err
            outs[cmd, i] = {p.name: p.read_bytes() for p in sorted(o.glob("*.exr"))}
        assert len(outs[cmd, 0]) >= 10 and outs[cmd, 0] == outs[cmd, 1], cmd
    meta = json.loads((tmp_path / "render0" / "clip.json").read_text())["diffren"]
    assert meta["window"] == 4 and meta["overlap"] == 2


def test_constant_buffers_through_the_cli(capsys, tmp_path, bundle_dir, clip_dir, env_file):
    out = tmp_path / "known"
    code, _, err = run(capsys, "decompose", clip_dir, "--out", out, "--no-metal", "--constant", "roughness=0.25",
                       "--bundle", bundle_dir, "--steps", "1")
    assert code == 0, err
    c = read_clip(out)
    cov = c.buffers["alpha"][..., 0] > 0
    assert np.all(c.buffers["metallic"] == 0) and np.all(c.buffers["roughness"][cov] == 0.25)
    assert json.loads((out / "clip.json").read_text())["diffren"]["constants"] == {"roughness": [0.25],
                                                                                  "metallic": [0.0]}
    code, _, err = run(capsys, "relight", clip_dir, "--env", env_file, "--out", tmp_path / "rl", "--no-metal",
                       "--bundle", bundle_dir, "--steps", "1")
    assert code == 0, err


def test_delegated_subcommands(capsys, monkeypatch):
    monkeypatch.setitem(cli.DELEGATED, "train", "diffren.train.no_such_cli_module")
    code, _, err = run(capsys, "train", "--epochs", "1")
    assert code == 1 and "not available" in err and len(err.strip().splitlines()) == 1

    real_import = cli.importlib.import_module

    def no_torch(name, *a):
        if name == "diffren.export.cli":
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


def test_version(capsys):
    """``diffren --version``: diffren's version (diffren.runtime.__version__), in-process and as a process."""
    import diffren
    from diffren.runtime import __version__

    assert diffren.__version__ == __version__
    code, out, _ = run(capsys, "--version")
    assert code == 0 and out == f"diffren {__version__}\n"
    r = subprocess.run([sys.executable, "-m", "diffren.runtime.cli", "--version"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout == f"diffren {__version__}\n", r.stderr


# --------------------------------------------------------------------------- demo


def test_demo(capsys, tmp_path, demo_assets, bundle_dir):
    sample, _ = demo_assets
    out = tmp_path / "demo"
    code, stdout, err = run(capsys, "demo", "--out", out, "--bundle", bundle_dir, "--steps", "2")
    assert code == 0, err
    assert {p.name for p in out.iterdir()} == {"decomposed", "relit_0_own_env_rotated_180", "relit_1_studio",
                                               "decomposition.png", "relighting.png", "demo.json", "index.html"}
    rot = read_clip(out / "relit_0_own_env_rotated_180")
    src = read_clip(sample)
    np.testing.assert_allclose(rot.env_to_world[1], rotation_y(np.pi) @ src.env_to_world[1], atol=1e-12)
    assert "albedo+normal+depth+roughness+metallic: sampling" in stdout and "total" in stdout  # one batch
    assert "decompose: det. one-step" in stdout  # the tiny bundle has inverse_unet_det
    # a second run is refused, then replaces the earlier demo output with --overwrite; a foreign directory is
    # refused even with it
    before = {p.name for p in out.rglob("*")}
    code, _, err = run(capsys, "demo", "--out", out, "--bundle", bundle_dir, "--steps", "1")
    assert code == 2 and "--overwrite" in err and {p.name for p in out.rglob("*")} == before
    assert run(capsys, "demo", "--out", out, "--bundle", bundle_dir, "--steps", "1", "--overwrite")[0] == 0
    assert json.loads((out / "demo.json").read_text())["steps"] == 1
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "x").write_text("x")
    code, _, err = run(capsys, "demo", "--out", tmp_path / "mine", "--bundle", bundle_dir, "--overwrite")
    assert code != 0 and "refusing" in err and (tmp_path / "mine" / "x").read_text() == "x"


def test_demo_without_sample_clip(capsys, tmp_path, monkeypatch, bundle_dir):
    monkeypatch.setattr(cli, "SAMPLE_CLIP", tmp_path / "none")
    code, _, err = run(capsys, "demo", "--out", tmp_path / "d", "--bundle", bundle_dir)
    assert code == 1 and "sample clip is not installed" in err and not (tmp_path / "d").exists()


def test_decompose_defaults_to_det_when_bundle_has_it(capsys, tmp_path, bundle_dir):
    """No --quality/--steps/--sampler: the one-step det. model (it measured better); any of
    them selects sampling."""
    clip = make_clip(tmp_path / "c", gbuffers=False)
    code, out, err = run(capsys, "decompose", clip, "--out", tmp_path / "d1", "--bundle", bundle_dir,
                         "--buffers", "normal")
    assert code == 0, err
    assert "det. one-step" in out
    assert json.loads((tmp_path / "d1" / "clip.json").read_text())["diffren"]["det"] is True
    code, out, err = run(capsys, "decompose", clip, "--out", tmp_path / "d2", "--bundle", bundle_dir,
                         "--buffers", "normal", "--steps", "2")
    assert code == 0, err
    assert json.loads((tmp_path / "d2" / "clip.json").read_text())["diffren"]["det"] is False


def test_churn_and_engine_recorded_and_checked(capsys, tmp_path, bundle_dir, clip_dir):
    out = tmp_path / "gb"
    code, _, err = run(capsys, "decompose", clip_dir, "--out", out, "--buffers", "albedo", "--bundle", bundle_dir,
                       "--sampler", "heun", "--steps", "2", "--churn", "5", "--threads", "1")
    assert code == 0, err
    prov = json.loads((out / "clip.json").read_text())["diffren"]
    assert prov["churn"] == 5.0 and prov["engine"] == "onnxruntime" and prov["sampler"] == "heun"
    code, _, err = run(capsys, "decompose", clip_dir, "--out", tmp_path / "x", "--bundle", bundle_dir,
                       "--churn", "-2")
    assert code == 2 and "--churn" in err and "≥ 0" in err and "Traceback" not in err
    code, _, err = run(capsys, "decompose", clip_dir, "--out", tmp_path / "y", "--bundle", bundle_dir,
                       "--sampler", "euler", "--steps", "2", "--churn", "1")
    assert code != 0 and "heun sampler only" in err and "Traceback" not in err
    assert not (tmp_path / "y").exists()
