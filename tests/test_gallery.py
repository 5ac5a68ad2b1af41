"""The static gallery index.html (runtime/gallery.py; issue 13 part 5): `diffren demo` always,
`--report` on the other commands."""
from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pytest

from conftest import CLIP_F, make_clip
from runtime import cli, gallery
from runtime.formats import write_env


@pytest.fixture(autouse=True)
def _ort_cache(monkeypatch, ort_cache_dir):
    monkeypatch.setenv("DIFFREN_ORT_CACHE", str(ort_cache_dir))


class _Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.videos, self.images, self.links, self.text = [], [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "video":
            self.videos.append(a)
        elif tag == "img":
            self.images.append(a)
        elif tag in ("link", "script", "iframe", "source", "a"):
            self.links.append((tag, a))

    def handle_data(self, data):
        self.text.append(data)


def _parse(path: Path) -> _Page:
    raw = path.read_text(encoding="utf-8")
    assert "http://" not in raw and "https://" not in raw and "<style>" in raw  # self-contained
    p = _Page()
    p.feed(raw)
    p.close()
    p.all_text = " ".join(p.text)
    return p


def _check_page(out: Path, expect_videos: int) -> _Page:
    import cv2

    page = _parse(out / "index.html")
    assert not page.links  # no scripts, stylesheets or links to elsewhere
    assert len(page.videos) == expect_videos
    for v in page.videos:
        for flag in ("controls", "muted", "loop", "playsinline"):
            assert flag in v, (flag, v)
        src, poster = out / unquote(v["src"]), out / unquote(v["poster"])
        assert src.is_file() and src.suffix == ".mp4" and poster.is_file() and poster.suffix == ".png", v
        cap = cv2.VideoCapture(str(src))
        frames = []
        while True:
            ok, f = cap.read()
            if not ok:
                break
            frames.append(f.astype(int))
        cap.release()
        assert frames, src  # the mp4 reads back
        img = cv2.imread(str(poster))
        assert img is not None and img.shape == frames[0].shape, (getattr(img, "shape", None), frames[0].shape)
        # the poster is the first frame (the tiny noise clips are far from lossless in MPEG-4)
        d = [np.abs(img.astype(int) - f).mean() for f in frames]
        assert d[0] < 64 and d[0] <= min(d) + 1.0, d
    for i in page.images:
        assert (out / unquote(i["src"])).is_file(), i
    return page


def test_builder_escapes_and_references(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "sheet.png").write_bytes(b"x")
    s = gallery.section(tmp_path, "r", "<b>&result", images=["r/sheet.png"], timings=[("stage <1>", 0.25)],
                        settings={"sampler": "euler", "bundle": "/x/<y>", "precision": {"unet": "fp16"}})
    page = gallery.build_html("t & <t>", [s], summary={"steps": 4}, timings=[("all", 1.0)])
    assert "<b>&result" not in page and "&lt;b&gt;&amp;result" in page and "/x/&lt;y&gt;" in page
    p = _Page()
    p.feed(page)
    text = " ".join(p.text)
    assert "stage <1>" in text and "0.250" in text and "euler" in text and "fp16" in text
    assert [i["src"] for i in p.images] == ["r/sheet.png"] and not p.videos


def test_demo_gallery(capsys, tmp_path, monkeypatch, bundle_dir):
    sample = make_clip(tmp_path / "assets" / "sample_clip", gbuffers=False)
    envs = tmp_path / "assets" / "envs"
    envs.mkdir()
    write_env(envs / "studio.exr", (np.random.default_rng(3).random((8, 16, 3)) * 6).astype(np.float32))
    monkeypatch.setattr(cli, "SAMPLE_CLIP", sample)
    monkeypatch.setattr(cli, "DEMO_ENVS", envs)
    out = tmp_path / "demo"
    code = cli.main(["demo", "--out", str(out), "--bundle", str(bundle_dir), "--steps", "1"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # staged, then renamed
    subs = ("decomposed", "relit_0_own_env_rotated_180", "relit_1_studio")
    counts = [len(json.loads((out / s / "previews.json").read_text())["files"]) for s in subs]
    assert counts[0] >= 1 + 5 + 1 and counts[1:] == [3, 3]  # input, buffers / relit, side by side
    page = _check_page(out, sum(counts))
    for sub in subs:
        rec = json.loads((out / sub / "previews.json").read_text())
        assert all(f["frames"] == CLIP_F for f in rec["files"])
        assert {unquote(v["src"]) for v in page.videos} >= {f"{sub}/{f['file']}" for f in rec["files"]}
    assert {unquote(i["src"]) for i in page.images} == {"decomposition.png", "relighting.png"}
    text = page.all_text
    for head in ("decomposition", "relit: own env rotated 180", "relit: studio", "timings", "settings"):
        assert head in text, head
    # the timings the demo prints, and the settings of clip.json's "diffren" key
    demo = json.loads((out / "demo.json").read_text())
    for stage in demo["timings_s"]:
        assert stage in text, stage
    prov = json.loads((out / "decomposed" / "clip.json").read_text())["diffren"]
    for key in ("bundle", "sampler", "steps", "gbuffer_decoder", "frame_decoder", "precision", "engine",
                "exposure_reference"):
        assert key in text and key in prov, key
    assert str(prov["bundle"]) in text and prov["sampler"] in text


def test_decompose_report(capsys, tmp_path, bundle_dir):
    clip = make_clip(tmp_path / "clip", gbuffers=False)
    out = tmp_path / "d"
    code = cli.main(["decompose", str(clip), "--out", str(out), "--bundle", str(bundle_dir), "--steps", "1",
                     "--buffers", "albedo,normal", "--preview", "mp4", "--report"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    labels = [f["label"] for f in json.loads((out / "previews.json").read_text())["files"]]
    assert labels[:3] == ["input", "albedo", "normal"] and len(labels) >= 4  # (+ alpha), side by side
    page = _check_page(out, len(labels))
    assert [unquote(i["src"]) for i in page.images] == ["preview.png"]
    prov = json.loads((out / "clip.json").read_text())["diffren"]
    assert prov["command"] == "decompose" and prov["sampler"] in page.all_text
    assert "seconds" in page.all_text and "total" in page.all_text and "no timings recorded" not in page.all_text
    # without --report: no page
    code = cli.main(["decompose", str(clip), "--out", str(tmp_path / "n"), "--bundle", str(bundle_dir),
                     "--steps", "1", "--buffers", "albedo"])
    assert code == 0 and not (tmp_path / "n" / "index.html").exists()


def test_render_report_without_model(capsys, tmp_path):
    """--quality preview: the classic renderer, no model loaded; the page says it has no timings."""
    clip = make_clip(tmp_path / "clip")
    env = tmp_path / "sky.exr"
    write_env(env, (np.random.default_rng(9).random((16, 32, 3)) * 8).astype(np.float32))
    out = tmp_path / "r"
    code = cli.main(["render", str(clip), "--env", str(env), "--quality", "preview", "--bundle", str(tmp_path / "nb"),
                     "--out", str(out), "--preview", "mp4", "--report"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    labels = [f["label"] for f in json.loads((out / "previews.json").read_text())["files"]]
    page = _check_page(out, len(labels))
    assert "no timings recorded" in page.all_text and "classic" in page.all_text
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
