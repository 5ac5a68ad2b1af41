"""The static gallery index.html (runtime/gallery.py; issue 13 part 5): `diffren demo` always,
`--report` on the other commands."""
from __future__ import annotations

import html
import json
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote

import numpy as np
import pytest

from conftest import CLIP_F, make_clip
from diffren.runtime import cli
from diffren.runtime.outputs import gallery
from diffren.runtime.io.formats import write_env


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


def test_demo_gallery(capsys, tmp_path, demo_assets, bundle_dir):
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


def _render_report(capsys, tmp_path):
    """``diffren render --quality preview --preview mp4 --report``: (the output, its parsed page)."""
    clip = make_clip(tmp_path / "clip")
    env = tmp_path / "sky.exr"
    write_env(env, (np.random.default_rng(9).random((16, 32, 3)) * 8).astype(np.float32))
    out = tmp_path / "r"
    code = cli.main(["render", str(clip), "--env", str(env), "--quality", "preview", "--bundle", str(tmp_path / "nb"),
                     "--out", str(out), "--preview", "mp4", "--report"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    labels = [f["label"] for f in json.loads((out / "previews.json").read_text())["files"]]
    return out, _check_page(out, len(labels))


def test_render_report_without_model(capsys, tmp_path):
    """--quality preview: the classic renderer, no model loaded; the page says it has no timings."""
    out, page = _render_report(capsys, tmp_path)
    assert "no timings recorded" in page.all_text and "classic" in page.all_text
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    rec = json.loads((out / "previews.json").read_text())
    assert rec["browser_playable"] and "plays in browsers" in page.all_text


def test_render_report_plays_in_chromium(capsys, tmp_path):
    """The command's own page in headless Chromium: every preview plays (first frame decoded)."""
    _chromium()  # skipped (before any work) where there is no browser
    out, page = _render_report(capsys, tmp_path)
    rec = json.loads((out / "previews.json").read_text())
    boxes = _probe(out, tmp_path)
    assert [unquote(b["src"]) for b in boxes] == [f["file"] for f in rec["files"]]
    for b, f in zip(boxes, rec["files"]):
        assert "error" not in b and b["readyState"] >= 2 and (b["videoWidth"], b["videoHeight"]) == (
            f["width"], f["height"]), b


# ---- headless Chromium: the page as a browser shows it (.ci/run installs Debian's chromium) ----

_BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")
_WINDOW = (1200, 2400)

#: appended to a copy of the page: after every video has loaded its first frame (or failed), a
#: hidden <pre id="probe"> with each video's box, readyState, videoWidth / videoHeight or error code
_PROBE_JS = """<script>
addEventListener("load", () => {
  const vids = [...document.querySelectorAll("video")], out = [];
  let left = vids.length;
  const finish = () => {
    if (--left) return;
    vids.forEach((v, i) => { const r = v.getBoundingClientRect();
      Object.assign(out[i], {x: r.left + scrollX, y: r.top + scrollY, w: r.width, h: r.height}); });
    const p = document.createElement("pre"); p.id = "probe"; p.style.display = "none";
    p.textContent = JSON.stringify(out); document.body.appendChild(p);
  };
  vids.forEach((v, i) => {
    const rec = out[i] = {src: v.getAttribute("src")};
    let done = false;
    const ok = () => { if (done) return; done = true; Object.assign(rec, {readyState: v.readyState,
      videoWidth: v.videoWidth, videoHeight: v.videoHeight, duration: v.duration}); finish(); };
    const bad = () => { if (done) return; done = true; rec.error = v.error ? v.error.code : -1; finish(); };
    v.addEventListener("loadeddata", ok); v.addEventListener("error", bad);
    if (v.error) bad(); else if (v.readyState >= 2) ok(); else { v.preload = "auto"; v.load(); }
  });
  if (!vids.length) { left = 1; finish(); }
});
</script>"""


def _chromium() -> str:
    """The headless browser: $DIFFREN_CHROMIUM, else the first of :data:`_BROWSERS` on PATH (Debian's
    /usr/bin/chromium among them). Without one the browser checks skip, saying what to install, unless
    $DIFFREN_REQUIRE_CHROMIUM is set (.ci/run sets it: there a missing browser fails)."""
    for name in ([os.environ["DIFFREN_CHROMIUM"]] if os.environ.get("DIFFREN_CHROMIUM") else []) + list(_BROWSERS):
        exe = shutil.which(name)
        if exe:
            return exe
    msg = ("headless Chromium not found: install it (`apt-get install chromium`; .ci/run does) or point "
           "DIFFREN_CHROMIUM at a Chromium / Chrome binary")
    if os.environ.get("DIFFREN_REQUIRE_CHROMIUM"):
        pytest.fail(msg)
    pytest.skip(msg)


def _browse(page: Path, tmp: Path, *args: str) -> str:
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--hide-scrollbars", "--mute-audio", "--no-first-run", "--force-device-scale-factor=1",
           "--allow-file-access-from-files", f"--user-data-dir={tmp / 'chromium-profile'}",
           f"--window-size={_WINDOW[0]},{_WINDOW[1]}", "--virtual-time-budget=10000", *args, page.as_uri()]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=90, cwd=tmp, check=False)
    assert p.returncode == 0, (cmd, p.stderr[-2000:])
    return p.stdout


def _synthetic_rows(F=4, H=24, W=32, seed=0):
    """Display-ready rows (kind albedo: sRGB of [0, 1]) of coarse colour blocks, a bar moving per frame."""
    rng = np.random.default_rng(seed)
    rows = []
    for k, label in enumerate(("input", "albedo", "normal")):
        blocks = rng.random((H // 8, W // 8, 3)).astype(np.float32)
        v = np.repeat(np.repeat(blocks, 8, 0), 8, 1)[None].repeat(F, 0).copy()
        for t in range(F):
            v[t, :, (8 * t + 4 * k) % W] = 1.0
        rows.append((label, "albedo", v))
    return rows


def _probe(out: Path, tmp: Path) -> list[dict]:
    probe = out / "probe.html"
    probe.write_text((out / "index.html").read_text(encoding="utf-8").replace("</body>", _PROBE_JS + "</body>"),
                     encoding="utf-8")
    dom = _browse(probe, tmp, "--autoplay-policy=no-user-gesture-required", "--dump-dom")
    probe.unlink()
    m = re.search(r'<pre id="probe"[^>]*>(.*?)</pre>', dom, re.DOTALL)
    assert m, "the page's videos did not load or fail within the virtual time budget:\n" + dom[-1500:]
    return json.loads(html.unescape(m.group(1)))


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.astype(np.float64).ravel(), b.astype(np.float64).ravel()
    a, b = a - a.mean(), b - b.mean()
    return float(a @ b / max(np.sqrt((a @ a) * (b @ b)), 1e-9))


def test_gallery_in_chromium(tmp_path, monkeypatch):
    """The gallery in headless Chromium: a screenshot shows every video's first frame (its poster)
    where the video is; every video in a browser codec (the default chain's H.264, and VP9 in MP4)
    plays (first frame decoded, videoWidth and duration right), and the mp4v fallback is refused
    by the browser while its poster still shows."""
    import cv2

    from diffren.runtime.outputs import previews

    out = tmp_path / "g"
    recs = {}
    for sub, codecs, rows in (("playable", previews.CODECS, _synthetic_rows()),
                              ("vp9", (("vp09", "vp9"),), _synthetic_rows(F=5, seed=2)[1:2]),
                              ("fallback", (("mp4v", "mpeg4"),), _synthetic_rows(F=3, seed=1)[:1])):
        (out / sub).mkdir(parents=True)
        with monkeypatch.context() as m:
            m.setattr(previews, "CODECS", codecs)
            recs[sub] = previews.write_previews(out / sub, rows, 8.0)
    assert recs["playable"]["codec_name"] in previews.BROWSER_CODECS and recs["playable"]["browser_playable"]
    assert recs["vp9"]["codec"] == "vp09" and recs["vp9"]["browser_playable"]
    assert recs["fallback"]["codec"] == "mp4v" and recs["fallback"]["browser_playable"] is False
    sections = [gallery.section(out, sub, sub, timings=[("write", 0.1)] if sub == "playable" else None)
                for sub in recs]
    gallery.write_gallery(out, "chromium check", sections)
    page = _parse(out / "index.html")
    assert "plays in browsers" in page.all_text and "browsers do not play this codec" in page.all_text
    files = {f"{sub}/{f['file']}": (sub, f) for sub, rec in recs.items() for f in rec["files"]}
    assert [unquote(v["src"]) for v in page.videos] == list(files)
    assert [v["data-codec"] for v in page.videos] == [recs[sub]["codec_name"] for sub, _ in files.values()]

    _chromium()  # the page's checks above ran; what follows needs the browser (skipped without one)
    boxes = _probe(out, tmp_path)
    assert [unquote(b["src"]) for b in boxes] == list(files)
    for b in boxes:
        sub, f = files[unquote(b["src"])]
        if recs[sub]["browser_playable"]:
            assert "error" not in b and b["readyState"] >= 2, b  # HAVE_CURRENT_DATA: the first frame decoded
            assert (b["videoWidth"], b["videoHeight"]) == (f["width"], f["height"]), b
            assert b["duration"] == pytest.approx(f["frames"] / 8.0, abs=0.2), b
        else:
            assert b.get("error") == 4, b  # MEDIA_ERR_SRC_NOT_SUPPORTED: why mp4v is only the fallback

    shot = tmp_path / "shot.png"
    _browse(out / "index.html", tmp_path, f"--screenshot={shot}")
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (_WINDOW[1], _WINDOW[0]), getattr(img, "shape", None)
    img = img[..., ::-1]
    posters = {src: cv2.imread(str(out / sub / f["poster"]))[..., ::-1] for src, (sub, f) in files.items()}
    for b in boxes:
        src = unquote(b["src"])
        x0, y0 = int(np.ceil(b["x"])), int(np.ceil(b["y"]))
        x1, y1 = int(np.floor(b["x"] + b["w"])), int(np.floor(b["y"] + b["h"]))
        assert 0 <= x0 < x1 <= _WINDOW[0] and 0 <= y0 < y1 <= _WINDOW[1], ("outside the screenshot", b)
        region = img[y0:y1, x0:x1]
        # the top 60%: the paused video's control bar is drawn over the bottom
        top = region[: int(0.6 * region.shape[0])]
        assert top.std() > 20, (src, "blank", top.std())
        fit = {s: cv2.resize(p, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)[: top.shape[0]]
               for s, p in posters.items()}
        own = _corr(top, fit[src])
        assert own > 0.9 and np.abs(top.astype(int) - fit[src]).mean() < 25, (src, own)
        others = [_corr(top, p) for s, p in fit.items() if s != src]
        assert own > max(others), (src, own, others)  # its own first frame, not another video's
