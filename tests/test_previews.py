"""--preview mp4|png|none and --no-exr (runtime/previews.py, issue 13 part 4): every mp4 is
read back with cv2.VideoCapture (frame count and size), no partial output, clip.json notes; each
codec of the chain (H.264 through imageio-ffmpeg, VP9 in MP4 and MPEG-4 part 2 through OpenCV)
is written, read back and named by ffmpeg (tests/test_gallery.py plays them in headless Chromium)."""
from __future__ import annotations

import json
import re
import subprocess

import numpy as np
import pytest

from conftest import make_clip
from diffren.runtime import cli
from diffren.runtime.io.formats import read_clip, write_env
from diffren.runtime.outputs import previews
from diffren.runtime.outputs.previews import BROWSER_CODECS, CODECS, SIDE_BY_SIDE, read_back, slug, write_video

cv2 = pytest.importorskip("cv2")


@pytest.fixture(autouse=True)
def _ort_cache(monkeypatch, ort_cache_dir):
    monkeypatch.setenv("DIFFREN_ORT_CACHE", str(ort_cache_dir))


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    return make_clip(tmp_path_factory.mktemp("pclips") / "clip", frames=3)


@pytest.fixture(scope="module")
def odd_clip(tmp_path_factory):
    return make_clip(tmp_path_factory.mktemp("pclips") / "odd", frames=4, height=15, width=21)


@pytest.fixture(scope="module")
def env_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("penv") / "sky.exr"
    write_env(p, (np.random.default_rng(9).random((16, 32, 3)) * 8).astype(np.float32))
    return p


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _check_videos(out, frames: int, height: int, width: int, labels: list[str]) -> dict:
    rec = json.loads((out / "previews.json").read_text())
    assert rec["codec"] in dict(CODECS) and rec["codec_name"] == dict(CODECS)[rec["codec"]]
    # the opencv-python wheels write VP9 and the dev extra brings imageio-ffmpeg's H.264
    assert rec["codec_name"] == "h264" and rec["browser_playable"] is True, rec
    assert rec["encoder"]
    names = {f["file"] for f in rec["files"]}
    assert names == {f"preview_{slug(lab)}.mp4" for lab in labels} | {SIDE_BY_SIDE}
    assert names == {p.name for p in out.glob("*.mp4")}
    eh, ew = height + height % 2, width + width % 2
    for f in rec["files"]:
        n, w, h = read_back(out / f["file"])
        assert n == frames, f
        assert (w, h) == (f["width"], f["height"]) and w % 2 == 0 and h % 2 == 0
        if f["file"] != SIDE_BY_SIDE:
            assert (w, h) == (ew, eh), f
        else:
            assert h > eh and w >= len(labels) * width
    return rec


def test_decompose_mp4(capsys, tmp_path, bundle_dir, clip_dir):
    out = tmp_path / "gb"
    code, _, err = run(capsys, "decompose", clip_dir, "--out", out, "--buffers", "albedo,normal",
                       "--bundle", bundle_dir, "--steps", "1", "--threads", "1", "--preview", "mp4")
    assert code == 0, err
    c = read_clip(out)  # still a clip directory
    _check_videos(out, c.frames, c.height, c.width, ["input", "albedo", "normal", "alpha"])
    assert (out / "preview.png").is_file()
    meta = json.loads((out / "clip.json").read_text())
    assert meta["diffren"]["previews"].startswith("previews.json")
    assert not list(tmp_path.glob(".*"))  # no staging dir left


def test_render_mp4_odd_size(capsys, tmp_path, odd_clip, env_file):
    out = tmp_path / "r"
    code, _, err = run(capsys, "render", odd_clip, "--env", env_file, "--out", out, "--quality", "preview",
                       "--bundle", tmp_path / "no_bundle_needed", "--preview", "mp4")
    assert code == 0, err
    c = read_clip(out)
    assert (c.frames, c.height, c.width) == (4, 15, 21)
    _check_videos(out, 4, 15, 21, ["albedo", "normal", "depth", "rendered"])


def test_preview_none_and_png(capsys, tmp_path, odd_clip, env_file):
    base = ["render", odd_clip, "--env", env_file, "--quality", "preview", "--bundle", tmp_path / "nb"]
    code, _, err = run(capsys, *base, "--out", tmp_path / "n", "--preview", "none")
    assert code == 0, err
    files = {p.name for p in (tmp_path / "n").iterdir()}
    assert not any(f.startswith("preview") for f in files) and "previews.json" not in files
    assert len([f for f in files if f.startswith("frame_")]) == 4
    code, _, err = run(capsys, *base, "--out", tmp_path / "p")  # default: today's contact sheet only
    assert code == 0, err
    files = {p.name for p in (tmp_path / "p").iterdir()}
    assert "preview.png" in files and not any(f.endswith(".mp4") or f == "previews.json" for f in files)


def test_no_exr(capsys, tmp_path, odd_clip, env_file):
    out = tmp_path / "ne"
    code, _, err = run(capsys, "render", odd_clip, "--env", env_file, "--out", out, "--quality", "preview",
                       "--bundle", tmp_path / "nb", "--preview", "mp4", "--no-exr")
    assert code == 0, err
    assert not list(out.glob("frame_*.exr"))
    assert (out / "clip.json").is_file() and (out / SIDE_BY_SIDE).is_file()
    assert "not a readable clip directory" in json.loads((out / "clip.json").read_text())["diffren"]["exr_frames"]
    # a rerun may replace it with --overwrite (it has a clip.json)
    code, _, err = run(capsys, "render", odd_clip, "--env", env_file, "--out", out, "--quality", "preview",
                       "--bundle", tmp_path / "nb", "--no-exr", "--overwrite")
    assert code == 0, err
    assert {p.name for p in out.iterdir()} >= {"clip.json", "preview.png"} and not list(out.glob("*.mp4"))
    code, _, err = run(capsys, "render", odd_clip, "--env", env_file, "--out", tmp_path / "x", "--quality",
                       "preview", "--bundle", tmp_path / "nb", "--no-exr", "--preview", "none")
    assert code == 2 and "--no-exr" in err and not (tmp_path / "x").exists()


def test_footage_relight_mp4(capsys, tmp_path, bundle_dir, env_file):
    """Footage resized to a work size (the upsampled writer) gets previews at the models' size."""
    vid = tmp_path / "in.mp4"
    rng = np.random.default_rng(3)
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"mp4v"), 12.0, (64, 48))
    for _ in range(3):
        w.write(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    w.release()
    out = tmp_path / "rl"
    code, _, err = run(capsys, "relight", vid, "--env", env_file, "--out", out, "--bundle", bundle_dir,
                       "--steps", "1", "--threads", "1", "--work-res", "24", "--preview", "mp4", "--no-exr")
    assert code == 0, err
    rec = json.loads((out / "previews.json").read_text())
    assert rec["fps"] == pytest.approx(12.0) and "models' resolution" in rec["note"]
    for f in rec["files"]:
        n, fw, fh = read_back(out / f["file"])
        assert n == 3 and (fw, fh) == (f["width"], f["height"])
    assert any(f["file"] == "preview_relit.mp4" for f in rec["files"])
    assert not list(out.glob("frame_*.exr")) and not list(tmp_path.glob(".*"))


def test_write_video_falls_back(tmp_path, monkeypatch):
    frames = np.zeros((2, 7, 9, 3), np.uint8)
    codec = write_video(tmp_path / "v.mp4", frames, 5.0, codecs=(("zzzz", "none"), ("mp4v", "mpeg4")))
    assert codec == "mp4v" and read_back(tmp_path / "v.mp4") == (2, 10, 8)
    monkeypatch.setattr(previews, "ffmpeg_exe", lambda: str(tmp_path / "no_such_ffmpeg"))
    assert write_video(tmp_path / "x.mp4", frames, 5.0, codecs=CODECS[1:]) == "vp09"
    with pytest.raises(OSError):
        write_video(tmp_path / "w.mp4", frames, 5.0, codecs=(("zzzz", "none"),))
    assert not (tmp_path / "w.mp4").exists()


def _ffmpeg() -> str:
    try:
        import imageio_ffmpeg
    except ImportError:
        pytest.fail("imageio-ffmpeg is missing: pip install -e '.[dev]' (or '.[video]')")
    return imageio_ffmpeg.get_ffmpeg_exe()


def ffmpeg_codec(path) -> str:
    """The codec name ffmpeg reports for the first video stream (imageio-ffmpeg ships no ffprobe)."""
    p = subprocess.run([_ffmpeg(), "-hide_banner", "-i", str(path)], capture_output=True, text=True, timeout=60)
    m = re.search(r"Stream #\S+.*?: Video: (\w+)(.*)", p.stderr)
    assert m, p.stderr
    return m.group(1) + m.group(2)


def _clip(F=5, H=15, W=21, seed=0) -> np.ndarray:
    """Blocks of colour with a bar moving one block per frame: every frame differs."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, (F, (H + 3) // 4, (W + 3) // 4, 3))
    v = np.repeat(np.repeat(blocks, 4, 1), 4, 2)[:, :H, :W].astype(np.uint8)
    for t in range(F):
        v[t, :, (4 * t) % W] = 255
    return v


@pytest.mark.parametrize("codec,name", [c for c in CODECS if c[0] != "avc1"])
def test_each_codec_reads_back(tmp_path, codec, name):
    frames = _clip()
    path = tmp_path / "v.mp4"
    assert write_video(path, frames, 6.0, codecs=((codec, name),)) == codec
    cap = cv2.VideoCapture(str(path))
    got = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        got.append(f[..., ::-1].astype(int))
    cap.release()
    assert len(got) == 5 and got[0].shape == (16, 22, 3)  # padded to even size
    err = [np.abs(g[:15, :21] - f).mean() for g, f in zip(got, frames.astype(int))]
    assert max(err) < 20, err  # the frames, in order (4x4 colour blocks survive yuv420p)
    info = ffmpeg_codec(path)
    assert info.startswith(name) and "22x16" in info, info
    if name in BROWSER_CODECS:
        assert "yuv420p" in info, info
    if codec == "libx264":
        data = path.read_bytes()
        assert 0 <= data.find(b"moov") < data.find(b"mdat"), "not -movflags +faststart"
        assert "bt709" in info, info


def test_without_imageio_ffmpeg_vp9(tmp_path, monkeypatch):
    """No imageio-ffmpeg and no OpenCV H.264: VP9 in MP4 (browsers still play it)."""
    monkeypatch.setattr(previews, "ffmpeg_exe", lambda: None)
    rows = [("input", "rgb", np.random.default_rng(1).random((3, 8, 12, 3)).astype(np.float32) * 3)]
    rec = previews.write_previews(tmp_path, rows, 10.0)
    assert rec["codec"] in ("avc1", "vp09") and rec["browser_playable"] is True and "OpenCV" in rec["encoder"]
    assert json.loads((tmp_path / "previews.json").read_text())["codec"] == rec["codec"]
    for f in rec["files"]:
        assert read_back(tmp_path / f["file"]) == (3, f["width"], f["height"])
        assert ffmpeg_codec(tmp_path / f["file"]).startswith(rec["codec_name"])
