"""A learning curve as a picture: the tuning figures of campaign rows (``curve.jsonl``) against core-hours,
one panel per figure, one colour per series (a main line and its branches), promoted rows filled.
Drawn with OpenCV, which the runtime already needs."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

#: (the row's figure under "video", the panel's title, whether lower is better)
PANELS = (("normal_object_deg", "object normals (deg)", True), ("relight_psnr", "relight (dB)", False),
          ("albedo_si_psnr", "albedo si-PSNR (dB)", False))
#: BGR colours of the series, in order.
COLOURS = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148))


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round values in [lo, hi]."""
    if not hi > lo:
        return [lo]
    step = 10 ** math.floor(math.log10((hi - lo) / n))
    for m in (1, 2, 5, 10):
        if (hi - lo) / (step * m) <= n:
            step *= m
            break
    return [float(v) for v in np.arange(math.ceil(lo / step) * step, hi + 1e-9, step)]


def plot_curve(series: dict[str, list[dict]], path: Path, title: str = "", min_hours: float = 0.1,
               panels: tuple = PANELS) -> Path:
    """``series``: name → curve rows (``{"core_hours", "video": {...}, "promoted"}``). Core-hours from
    ``min_hours`` on a log axis where they span more than a decade (the first hour and the last ones both
    show), else on a linear one; ``panels`` as :data:`PANELS`. Writes ``path`` (PNG)."""
    import cv2

    from diffren.runtime.io.formats import atomic_write_bytes

    W, H, ml, mr, mt, mb = 430, 300, 56, 14, 34, 44
    canvas = np.full((H + (28 if title else 0), W * len(panels), 3), 255, np.uint8)
    y_off = 28 if title else 0
    font = cv2.FONT_HERSHEY_SIMPLEX
    if title:
        cv2.putText(canvas, title, (10, 20), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    pts_all = [r for rows in series.values() for r in rows if r.get("core_hours", 0) >= min_hours]
    hours = [r["core_hours"] for r in pts_all] or [min_hours, 1.0]
    h1 = max(hours) * 1.02
    log = math.log10(h1 / min_hours) > 1  # a log axis where the curve spans a decade, else a linear one
    fx = math.log10 if log else (lambda h: h)  # noqa: E731
    lx0, lx1 = fx(min_hours), fx(h1)
    hticks = [h for h in (0.1, 0.3, 1, 3, 10, 30, 100) if min_hours <= h <= h1] if log else _ticks(min_hours, h1)
    for k, (key, label, _) in enumerate(panels):
        x0 = k * W
        vals = [r["video"].get(key, float("nan")) for r in pts_all]
        vals = [v for v in vals if np.isfinite(v)] or [0.0, 1.0]
        lo, hi = min(vals), max(vals)
        pad = 0.05 * (hi - lo or 1.0)
        lo, hi = lo - pad, hi + pad
        px = lambda h: int(x0 + ml + (fx(h) - lx0) / (lx1 - lx0) * (W - ml - mr))  # noqa: E731
        py = lambda v: int(y_off + mt + (hi - v) / (hi - lo) * (H - mt - mb))  # noqa: E731
        cv2.rectangle(canvas, (x0 + ml, y_off + mt), (x0 + W - mr, y_off + H - mb), (0, 0, 0), 1)
        cv2.putText(canvas, label, (x0 + ml, y_off + mt - 10), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        for v in _ticks(lo, hi):
            cv2.line(canvas, (x0 + ml, py(v)), (x0 + W - mr, py(v)), (225, 225, 225), 1)
            cv2.putText(canvas, f"{v:g}", (x0 + 4, py(v) + 4), font, 0.35, (60, 60, 60), 1, cv2.LINE_AA)
        for h in hticks:
            cv2.line(canvas, (px(h), y_off + mt), (px(h), y_off + H - mb), (225, 225, 225), 1)
            cv2.putText(canvas, f"{h:g}", (px(h) - 8, y_off + H - mb + 14), font, 0.35, (60, 60, 60), 1,
                        cv2.LINE_AA)
        cv2.putText(canvas, "core-hours" + (" (log)" if log else ""), (x0 + W // 2 - 50, y_off + H - 10), font,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)
        if key == "relight_psnr":  # relighting figures of another forward renderer are not comparable
            rows0 = next(iter(series.values()), [])
            for a, b in zip(rows0, rows0[1:]):
                if a.get("renderer") and b.get("renderer") and a["renderer"] != b["renderer"] \
                        and b.get("core_hours", 0) >= min_hours:
                    x = px(b["core_hours"])
                    for y in range(y_off + mt, y_off + H - mb, 6):
                        cv2.line(canvas, (x, y), (x, y + 3), (120, 120, 120), 1)
                    cv2.putText(canvas, "forward renderer changed", (x - 150, y_off + H - mb - 8), font, 0.33,
                                (90, 90, 90), 1, cv2.LINE_AA)
        for (name, rows), col in zip(series.items(), COLOURS):
            pts = [(px(r["core_hours"]), py(r["video"][key]), bool(r.get("promoted"))) for r in rows
                   if r.get("core_hours", 0) >= min_hours and np.isfinite(r["video"].get(key, float("nan")))]
            for a, b in zip(pts, pts[1:]):
                cv2.line(canvas, a[:2], b[:2], col, 1, cv2.LINE_AA)
            for x, y, promoted in pts:
                cv2.circle(canvas, (x, y), 3, col, -1 if promoted else 1, cv2.LINE_AA)
    for i, (name, col) in enumerate(zip(series, COLOURS)):  # the legend, in the first panel
        y = y_off + mt + 14 + 14 * i
        cv2.circle(canvas, (W - 150, y - 4), 3, col, -1, cv2.LINE_AA)
        cv2.putText(canvas, name, (W - 142, y), font, 0.38, col, 1, cv2.LINE_AA)
    cv2.putText(canvas, "filled: promoted", (W - 150, y_off + mt + 14 + 14 * len(series)), font, 0.35,
                (90, 90, 90), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", canvas)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    atomic_write_bytes(Path(path), buf.tobytes())
    return Path(path)
