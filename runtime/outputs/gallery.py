"""A static gallery ``index.html`` of an output directory (issue 13 part 5).

``diffren demo`` always writes one, and ``--report`` on decompose / render / relight / edit
does. The page is self-contained: inline CSS, no scripts, no external URLs; every file it
shows is referenced by a path relative to the page. Per result (a *section*) it shows

* the mp4 previews of runtime/previews.py (``previews.json`` of that result's directory) as
  ``<video controls muted loop playsinline>`` with the first frame as a PNG ``poster``, and a
  line naming the codec actually written and its encoder, and whether browsers play it (the
  ``mp4v`` fallback: no; the posters and contact sheets show either way);
* the contact-sheet PNG(s) (runtime/preview.py);
* a timings table: (stage, seconds);
* the settings: the provenance dict of clip.json's ``"diffren"`` key (bundle, sampler, steps,
  decoders, precision, engine, exposure reference, …).

Every string put in the page goes through :func:`html.escape`; the page is written with
:func:`runtime.formats.atomic_write_bytes` (or into the caller's staged directory).
"""
from __future__ import annotations

import html
import json
import os
from pathlib import Path
from typing import Iterable, Mapping, Sequence
from urllib.parse import quote

INDEX = "index.html"

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:1.5em;background:#16181c;
color:#e6e6e6;line-height:1.35}
h1{font-size:1.5em;margin:0 0 .3em}h2{font-size:1.2em;margin:1.6em 0 .5em;border-bottom:1px solid #3a3d44;
padding-bottom:.2em}h3{font-size:1em;margin:1em 0 .4em;color:#b8c0cc}
.videos{display:flex;flex-wrap:wrap;gap:12px}
figure{margin:0;background:#22252b;padding:6px;border-radius:4px}
figcaption{font-size:.85em;color:#b8c0cc;margin-top:4px;max-width:640px;word-break:break-word}
video,img{display:block;max-width:100%;image-rendering:pixelated;background:#000}
video{min-width:128px}
table{border-collapse:collapse;font-size:.85em;margin:.3em 0}
td,th{border:1px solid #3a3d44;padding:2px 8px;text-align:left;vertical-align:top}
td.n{text-align:right;font-variant-numeric:tabular-nums}
th{background:#22252b}code,pre{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:.95em}
pre{margin:0;white-space:pre-wrap;word-break:break-word}
.note{color:#98a0ac;font-size:.85em}
"""


def _e(s) -> str:
    return html.escape(str(s), quote=True)


def _href(rel: str) -> str:
    """A relative file path → an attribute value (URL-quoted per segment, then escaped)."""
    return _e("/".join(quote(part) for part in Path(rel).as_posix().split("/")))


def _value(v) -> str:
    if isinstance(v, (dict, list, tuple)):
        return f"<pre>{_e(json.dumps(v, indent=1, default=str))}</pre>"
    return f"<code>{_e(v)}</code>"


def section(root: str | os.PathLike, subdir: str = ".", title: str | None = None, *,
            images: Sequence[str] = (), timings: Iterable[tuple[str, float]] | None = None,
            settings: Mapping | None = None, note: str | None = None) -> dict:
    """One result of ``root`` for :func:`build_html`.

    ``subdir``: the result's directory, relative to ``root``; its ``previews.json`` (if any)
    gives the videos and posters, its ``clip.json`` ``"diffren"`` key the settings (unless
    ``settings`` is given). ``images``: contact-sheet PNGs, relative to ``root``."""
    root = Path(root)
    d = root / subdir
    videos, codec = [], None
    pj = d / "previews.json"
    if pj.is_file():
        rec = json.loads(pj.read_text())
        codec = _codec_info(rec)
        for f in rec.get("files", []):
            rel = (Path(subdir) / f["file"]).as_posix()
            poster = (Path(subdir) / f["poster"]).as_posix() if f.get("poster") else None
            videos.append({"src": rel, "poster": poster, "label": f.get("label", f["file"]),
                           "codec": rec.get("codec_name", rec.get("codec", "")), "width": f.get("width"),
                           "height": f.get("height")})
    if settings is None:
        cj = d / "clip.json"
        settings = {}
        if cj.is_file():
            try:
                settings = json.loads(cj.read_text()).get("diffren", {}) or {}
            except (ValueError, AttributeError):
                settings = {}
    imgs = [Path(i).as_posix() for i in images]
    if not imgs and (d / "preview.png").is_file():
        imgs = [(Path(subdir) / "preview.png").as_posix()]
    return {"title": title or (subdir if subdir != "." else root.name), "videos": videos, "codec": codec,
            "images": imgs,
            "timings": [(str(s), float(t)) for s, t in (timings or [])], "settings": dict(settings), "note": note}


def _codec_info(rec: Mapping) -> dict:
    """previews.json → what the page says about its videos (older records lack encoder / browser_playable)."""
    from diffren.runtime.outputs.previews import BROWSER_CODECS

    name = str(rec.get("codec_name") or rec.get("codec") or "unknown")
    playable = rec.get("browser_playable")
    return {"id": str(rec.get("codec", "")), "name": name, "encoder": rec.get("encoder"), "fps": rec.get("fps"),
            "browser_playable": bool(name in BROWSER_CODECS if playable is None else playable)}


_CODEC_NAMES = {"h264": "H.264", "vp9": "VP9", "mpeg4": "MPEG-4 part 2"}


def _codec_html(c: Mapping) -> str:
    text = f"codec: {_CODEC_NAMES.get(c['name'], c['name'])} ({c['id']})"
    if c.get("encoder"):
        text += f", written by {c['encoder']}"
    if c.get("fps"):
        text += f", {float(c['fps']):g} fps"
    if c["browser_playable"]:
        text += "; plays in browsers"
    else:
        text += ("; browsers do not play this codec (the posters show the first frames): "
                 "pip install 'diffren[video]' (imageio-ffmpeg's H.264) and rerun, or open the files "
                 "with a desktop player")
    return f'<p class="note codec">{_e(text)}</p>'


def _timings_html(rows: Sequence[tuple[str, float]]) -> str:
    if not rows:
        return '<p class="note">no timings recorded</p>'
    body = "".join(f'<tr><td>{_e(s)}</td><td class="n">{t:.3f}</td></tr>' for s, t in rows)
    total = sum(t for _, t in rows)
    return (f'<table class="timings"><tr><th>stage</th><th>seconds</th></tr>{body}'
            f'<tr><th>total</th><th class="n">{total:.3f}</th></tr></table>')


def _settings_html(settings: Mapping) -> str:
    if not settings:
        return '<p class="note">no settings recorded</p>'
    body = "".join(f"<tr><td>{_e(k)}</td><td>{_value(v)}</td></tr>" for k, v in settings.items())
    return f'<table class="settings"><tr><th>setting</th><th>value</th></tr>{body}</table>'


def _enlarge(w: int, h: int) -> int:
    """The integer factor a small video is shown at: at least 256 px wide and 144 px tall (room for
    the browser's control bar), at most 1024 px wide (and never wider than the page: CSS)."""
    s = max(1, -(-256 // max(w, 1)), -(-144 // max(h, 1)) if h else 1)
    return max(1, min(s, 1024 // max(w, 1)))


def _section_html(s: Mapping) -> str:
    parts = [f"<section><h2>{_e(s['title'])}</h2>"]
    if s.get("note"):
        parts.append(f'<p class="note">{_e(s["note"])}</p>')
    if s.get("videos"):
        parts.append("<h3>previews</h3>")
        if s.get("codec"):
            parts.append(_codec_html(s["codec"]))
        parts.append('<div class="videos">')
        for v in s["videos"]:
            poster = f' poster="{_href(v["poster"])}"' if v.get("poster") else ""
            w, h = int(v.get("width") or 0), int(v.get("height") or 0)
            size = f' width="{w * _enlarge(w, h)}"' if w else ""  # small clips shown enlarged (pixelated)
            codec = f' data-codec="{_e(v["codec"])}"' if v.get("codec") else ""
            parts.append(f'<figure><video controls muted loop playsinline preload="metadata"{size}{poster}{codec} '
                         f'src="{_href(v["src"])}"></video><figcaption>{_e(v["label"])} '
                         f'<span class="note">({_e(v.get("codec", ""))})</span></figcaption></figure>')
        parts.append("</div>")
    for img in s.get("images", []):
        parts.append(f'<h3>contact sheet</h3><figure><img src="{_href(img)}" alt="{_e(img)}">'
                     f"<figcaption>{_e(img)}</figcaption></figure>")
    if s.get("timings") is not None:
        parts.append("<h3>timings</h3>" + _timings_html(s.get("timings") or []))
    parts.append("<h3>settings</h3>" + _settings_html(s.get("settings") or {}))
    parts.append("</section>")
    return "".join(parts)


def build_html(title: str, sections: Sequence[Mapping], summary: Mapping | None = None,
               timings: Sequence[tuple[str, float]] | None = None) -> str:
    """The page: a title, an optional summary (settings table) and overall timings table, then
    the sections (:func:`section`). Self-contained: inline CSS, relative paths only."""
    head = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width,initial-scale=1">'
            f"<title>{_e(title)}</title><style>{_CSS}</style></head><body><h1>{_e(title)}</h1>")
    parts = [head]
    if summary:
        parts.append("<h2>summary</h2>" + _settings_html(summary))
    if timings is not None:
        parts.append("<h2>timings</h2>" + _timings_html(timings))
    parts += [_section_html(s) for s in sections]
    parts.append('<p class="note">written by diffren (runtime/gallery.py)</p></body></html>\n')
    return "\n".join(parts)


def write_gallery(root: str | os.PathLike, title: str, sections: Sequence[Mapping], summary: Mapping | None = None,
                  timings: Sequence[tuple[str, float]] | None = None) -> Path:
    """Write ``root/index.html`` atomically; returns its path."""
    from diffren.runtime.io.formats import atomic_write_bytes

    path = Path(root) / INDEX
    atomic_write_bytes(path, build_html(title, sections, summary, timings).encode("utf-8"))
    return path


def write_report(root: str | os.PathLike, command: str, timings: Iterable[tuple[str, float]] | None) -> Path:
    """``--report``: the gallery of one command's output directory ``root`` (its previews,
    ``preview.png``, the renderer's timings and clip.json's settings)."""
    root = Path(root)
    s = section(root, ".", title=f"diffren {command}: {root.name}", timings=list(timings or []))
    return write_gallery(root, f"diffren {command}: {root.name}", [s])
